"""Depsgraph -> plain scene description for the native core.

Everything Blender-specific is resolved here (file paths, node graphs, Cycles'
conventions), so the core receives dicts, lists and file paths only.
"""
from .camera import export_camera, render_resolution
from .common import ExportError, Warnings
from .lights import export_lights
from .meshes import MESH_TYPES, export_holdout, export_mesh_volume
from .smoke import export_smoke, fluid_domain
from .volumes import export_volumes
from .world import export_world

__all__ = ["ExportError", "export_scene", "render_resolution"]


def export_scene(depsgraph, settings, camera=True):
    """Returns (scene description, [(severity, message)]). Raises ExportError.
    camera=False leaves out the camera and resolution (the 3D viewport supplies its own)."""
    scene = depsgraph.scene
    warnings = Warnings()
    desc = {
        "volumes": [],
        "suns": [],
        "lights": [],
        "world": export_world(scene, warnings),
        "holdouts": [],
        "settings": settings,
    }
    if camera:
        desc["resolution"] = render_resolution(scene)
        desc["camera"] = export_camera(scene, depsgraph)
    volume_objects = 0
    for inst in depsgraph.object_instances:
        ob = inst.object
        if ob.type == "VOLUME":
            volume_objects += 1
            desc["volumes"].extend(export_volumes(inst, depsgraph, warnings))
        elif ob.type in MESH_TYPES:
            smoke_domain = fluid_domain(ob, depsgraph)
            if smoke_domain is not None:
                # A smoke domain is a volume with the cache's grids, with or without a volume material.
                volume_objects += 1
                smoke = export_smoke(inst, depsgraph, smoke_domain, warnings)
                if smoke:
                    desc["volumes"].append(smoke)
                continue
            mesh_volume = export_mesh_volume(inst, warnings)
            if mesh_volume is not False:
                volume_objects += 1
                if mesh_volume:
                    desc["volumes"].append(mesh_volume)
            else:
                holdout = export_holdout(inst)
                if holdout:
                    desc["holdouts"].append(holdout)
        elif ob.type == "LIGHT":
            for kind, light in export_lights(inst, warnings):
                desc[kind].append(light)
    if not volume_objects and "volume" not in desc["world"]:  # (volumes that render nothing have said why)
        warnings.add("the scene has no visible volume objects; Nimbus renders volumes only")
    return desc, list(warnings)  # [(severity, message)]
