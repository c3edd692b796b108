"""Shared by the Cycles agreement tests: build a small .blend with a bpy script,
render it with both engines through the CLI, compare with the tolerances of the
first agreement test (per-channel image means within 2 %, 8x8-pixel block means
within 5 % wherever the block mean exceeds 0.02)."""
import textwrap

import numpy as np
from conftest import read_exr, render_cli, run_python, summary

# Prepended to every scene script: an empty scene with Nimbus registered, plus helpers.
PRELUDE = '''
import math, bpy, numpy as np, nimbus
from nimbus import core
bpy.ops.wm.read_factory_settings(use_empty=True)
nimbus.register()
scene = bpy.context.scene

def blob(n, radius=0.8, soft=0.25):
    x = np.linspace(-1, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    r = np.sqrt(X ** 2 + Y ** 2 + Z ** 2)
    return np.clip((radius - r) / soft, 0, 1).astype(np.float32)

def write_vdb(path, grids, voxel):
    n = np.array(next(iter(grids.values())).shape, float)
    m = np.eye(4); m[:3, :3] *= voxel; m[:3, 3] = -0.5 * (n - 1) * voxel
    core.native.write_vdb(path, grids, m.tolist())

def volume_object(name, path, mat):
    vol = bpy.data.volumes.new(name)
    vol.filepath = path
    ob = bpy.data.objects.new(name, vol)
    scene.collection.objects.link(ob)
    vol.materials.append(mat)
    return ob

def material(name):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    return mat, tree, out

def principled(name, **inputs):
    """A material with one Principled Volume; inputs by socket name with _ for spaces
    (colours as RGB tuples)."""
    mat, tree, out = material(name)
    pv = tree.nodes.new("ShaderNodeVolumePrincipled")
    tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    for key, value in inputs.items():
        sock = pv.inputs[key.replace("_", " ")]
        sock.default_value = (*value, 1.0) if isinstance(value, tuple) and len(value) == 3 else value
    return mat

def camera(location=(0, -4, 0), rotation=(math.radians(90), 0, 0), **data):
    cd = bpy.data.cameras.new("Camera")
    for k, v in data.items():
        setattr(cd, k, v)
    cam = bpy.data.objects.new("Camera", cd)
    cam.location, cam.rotation_euler = location, rotation
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam

def light(kind, location=(0, 0, 0), rotation=(0, 0, 0), **data):
    ld = bpy.data.lights.new(kind.title(), kind)
    for k, v in data.items():
        setattr(ld, k, v)
    ob = bpy.data.objects.new(kind.title(), ld)
    ob.location, ob.rotation_euler = location, rotation
    scene.collection.objects.link(ob)
    return ob

def world(color=(0, 0, 0), strength=1.0):
    w = bpy.data.worlds.new("World")
    bg = w.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = strength
    scene.world = w
    return w

def save(path, res=(32, 32), bounces=4):
    scene.render.resolution_x, scene.render.resolution_y = res
    scene.render.resolution_percentage = 100
    scene.render.engine = "NIMBUS"
    scene.nimbus.max_bounces = bounces
    scene.cycles.volume_bounces = scene.cycles.max_bounces = bounces
    bpy.ops.wm.save_as_mainfile(filepath=path)
'''


def make_blend(tmp_path, body, name="scene"):
    """Run `body` (which builds the scene in a fresh empty file, in tmp_path) and save it."""
    blend = tmp_path / f"{name}.blend"
    script = (PRELUDE + f"\nimport os\nos.chdir({str(tmp_path)!r})\nSAVE = {{}}\n" + textwrap.dedent(body)
              + f"\nsave({str(blend)!r}, **SAVE)\n")
    run_python(script)
    return blend


def render(blend, engine, spp, tmp_path, *extra, bounces=4):
    out = tmp_path / f"{blend.stem}_{engine}.exr"
    proc = render_cli(blend, "--engine", engine, "--spp", spp, "--max-bounces", bounces, "--out", out, *extra)
    s = summary(proc)
    assert int(s["spp"]) == spp
    return read_exr(out), proc


def block_means(img, b=8):
    h, w = (img.shape[0] // b) * b, (img.shape[1] // b) * b
    return img[:h, :w].reshape(h // b, b, w // b, b, 3).mean(axis=(1, 3))


BLOCK_TOLERANCE = 0.05  # what compare() allows per 8x8 block


def compare(nimbus, cycles, min_blocks=10):
    assert nimbus.shape == cycles.shape
    assert np.isfinite(nimbus).all()
    mn, mc = nimbus.mean(axis=(0, 1)), cycles.mean(axis=(0, 1))
    np.testing.assert_allclose(mn, mc, rtol=0.02, err_msg="per-channel image means")
    bn, bc = block_means(nimbus), block_means(cycles)
    mask = bc > 0.02
    assert mask.sum() >= min_blocks, f"only {mask.sum()} blocks above 0.02"
    rel = np.abs(bn[mask] / bc[mask] - 1)
    assert rel.max() <= BLOCK_TOLERANCE, f"worst 8x8 block differs by {rel.max():.3%}"
