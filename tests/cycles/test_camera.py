"""Depth of field against Cycles: a perspective camera focused on a near blob
(by focus object) with a far blob out of focus, and a polygonal aperture."""
import numpy as np
import pytest
from helpers import compare, make_blend, render

SPP = 1024


@pytest.mark.parametrize("blades", [0, 5])
def test_depth_of_field_matches_cycles(tmp_path, blades):
    body = """
        write_vdb("blob.vdb", {"density": blob(24, radius=0.7, soft=0.1)}, 0.03)
        mat = principled("Grey", Density=30.0, Color=(0.9, 0.9, 0.9))
        near = volume_object("Near", "//blob.vdb", mat)
        near.location = (-0.25, -1.0, 0.0)
        far = volume_object("Far", "//blob.vdb", mat)
        far.location = (0.35, 1.5, 0.1)
        cam = camera(location=(0, -4, 0), lens=50.0)
        cam.data.dof.use_dof = USE_DOF
        cam.data.dof.focus_object = near
        cam.data.dof.aperture_fstop = 0.1
        cam.data.dof.aperture_blades = BLADES
        cam.data.dof.aperture_rotation = 0.3
        light("SUN", rotation=(0.6, 0.2, 0.8), energy=3.0)
        world((0.2, 0.3, 0.5), 0.5)
        SAVE["res"] = (48, 32)
    """
    blend = make_blend(tmp_path, body.replace("USE_DOF", "True").replace("BLADES", str(blades)))
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, _ = render(blend, "nimbus", SPP, tmp_path)
    compare(nim, cyc)
    # The aperture matters: at the same sample count, the image without depth of field
    # is much further from Cycles' than the one with it (noise alone sets the latter).
    sharp_blend = make_blend(tmp_path, body.replace("USE_DOF", "False").replace("BLADES", str(blades)),
                             name="sharp")
    sharp, _ = render(sharp_blend, "nimbus", SPP, tmp_path)
    assert np.mean((sharp - cyc) ** 2) > 4 * np.mean((nim - cyc) ** 2)
