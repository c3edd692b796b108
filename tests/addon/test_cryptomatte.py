"""Cryptomatte for volumes (issue 15, item 6): View Layer > Passes > Cryptomatte > Object and
Material give Cycles' CryptoObject00.. and CryptoMaterial00.. layers in a multilayer EXR, with
the manifest in its header, and a matte read from them selects the right object."""
import json

import numpy as np
from conftest import bpy_script, run_bpy_json

from nimbus.cryptomatte import layer_key, name_hash


def render_two_fogs(tmp_path):
    out = tmp_path / "crypto.exr"
    run_bpy_json(bpy_script(f"""
        import math
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        for name, x, mat_name in (("Left", -0.8, "Fog"), ("Right", 0.8, "Fog"), ("Top", 0.0, "Smoke")):
            bpy.ops.mesh.primitive_cube_add(size=0.9, location=(x, 0.0, 0.0 if name != "Top" else 1.0))
            ob = bpy.context.object
            ob.name = name
            mat = bpy.data.materials.get(mat_name) or bpy.data.materials.new(mat_name)
            if not mat.node_tree.nodes.get("PV"):
                tree = mat.node_tree
                tree.nodes.clear()
                out = tree.nodes.new("ShaderNodeOutputMaterial")
                pv = tree.nodes.new("ShaderNodeVolumePrincipled")
                pv.name = "PV"
                pv.inputs["Density"].default_value = 3.0
                tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
            ob.data.materials.append(mat)
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        cam.location = (0.0, -5.0, 0.3)
        cam.rotation_euler = (math.radians(90), 0.0, 0.0)
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.render.engine = "NIMBUS"
        scene.render.resolution_x, scene.render.resolution_y = 48, 32
        scene.nimbus.samples = 32
        vl = scene.view_layers[0]
        vl.use_pass_cryptomatte_object = True
        vl.use_pass_cryptomatte_material = True
        im = scene.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.color_depth = "32"
        scene.render.filepath = {str(out)!r}
        scene.render.use_file_extension = False
        bpy.ops.render.render(write_still=True)
        result(layer=vl.name)
    """))
    import OpenEXR
    with OpenEXR.File(str(out)) as f:
        chans = {k: np.asarray(c.pixels, np.float32) for p in f.parts for k, c in p.channels.items()}
        header = {k: v for p in f.parts for k, v in p.header.items()}
    return chans, header


def layers(chans, kind):
    """H x W x 4 per Crypto<kind>NN layer, in order (OpenEXR's module groups RGBA)."""
    return [chans[k] for k in sorted(k for k in chans if f".Crypto{kind}" in k)]


def matte(ranks, name):
    """The coverage of `name` per pixel: the sum over ranks where the id matches (the
    Cryptomatte node's rule)."""
    target = np.float32(name_hash(name)[0])
    cov = np.zeros(ranks[0].shape[:2], np.float64)
    for img in ranks:
        for r in (0, 2):
            cov += np.where(img[..., r] == target, img[..., r + 1], 0.0)
    return cov


def test_object_and_material_mattes_select_the_right_volumes(tmp_path):
    chans, header = render_two_fogs(tmp_path)
    obj, mat = layers(chans, "Object"), layers(chans, "Material")
    assert len(obj) == 3 and len(mat) == 3  # Levels 6 (Cycles' default): 3 layers of 2 ranks
    h, w = obj[0].shape[:2]
    # Rows top-down in the file: the cubes' centres (Left, Right at the middle row; Top above).
    left, right, top = matte(obj, "Left"), matte(obj, "Right"), matte(obj, "Top")
    mid = h // 2 + 2
    assert left[mid, w // 4] > 0.5 and right[mid, 3 * w // 4] > 0.5, (left[mid], right[mid])
    assert left[mid, 3 * w // 4] == 0 and right[mid, w // 4] == 0
    assert top[2, w // 2] > 0.3 and left[2, w // 2] == 0
    assert (left + right + top).max() <= 1.0 + 1e-5 and (left[0, 0] + right[0, 0] + top[0, 0]) == 0
    # Both side cubes share the material Fog: its matte covers both; Smoke only the top one.
    fog, smoke = matte(mat, "Fog"), matte(mat, "Smoke")
    np.testing.assert_allclose(fog, left + right, atol=1e-5)
    np.testing.assert_allclose(smoke, top, atol=1e-5)
    # The manifest in the header, under the layer's key, as the Cryptomatte node reads it.
    key = f"cryptomatte/{layer_key('ViewLayer.CryptoObject')}"
    assert header[f"{key}/name"] == "ViewLayer.CryptoObject" and header[f"{key}/hash"] == "MurmurHash3_32"
    manifest = json.loads(header[f"{key}/manifest"])
    assert manifest == {n: name_hash(n)[1] for n in ("Left", "Right", "Top")}, manifest
