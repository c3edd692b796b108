"""Farm rendering on Ray (issue 13): `python3 build.py farm`, see driver.py.

Ray is imported by the driver and the tasks only, never inside Blender: the add-on's farm
operator runs the driver as a subprocess of a Python that has Ray."""
