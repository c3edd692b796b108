"""Several volumes against Cycles: two overlapping transformed volumes (rotation,
non-uniform scale, different materials; coefficients add where they overlap),
a volume instanced twice by collection-instance empties, and a volume instanced
twice by geometry nodes (Instance on Points of an Object Info, plain and with a
Transform Geometry in between, whose transform lives in the grids rather than in
the instance matrix).

Frame 1 is the scene compared at 1024 spp. Later frames hide one volume or instance
(keyframed); one cheap Cycles render of them checks that the scene shows what it
claims: both volumes/instances appear, at different places, and each changes the
image where it is."""
import re

import numpy as np
import pytest
from conftest import read_exr, render_cli
from helpers import compare, make_blend, render

SPP = 1024
CHECK_SPP = 64  # the Cycles render of the check frames

# Principled Volume material; color, anisotropy and density vary per volume.
PRINCIPLED = '''
def principled(name, density, color, anisotropy):
    mat, tree, out = material(name)
    pv = tree.nodes.new("ShaderNodeVolumePrincipled")
    tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    pv.inputs["Density"].default_value = density
    pv.inputs["Color"].default_value = (*color, 1)
    pv.inputs["Anisotropy"].default_value = anisotropy
    return mat

def keyed(owner, prop, values):
    """owner.prop takes values[i] at frame i + 1 (constant interpolation)."""
    for frame, v in enumerate(values, 1):
        setattr(owner, prop, v)
        owner.keyframe_insert(prop, frame=frame)
    setattr(owner, prop, values[0])

scene.frame_start = scene.frame_current = 1
'''


def luminance(img):
    return img @ np.array([0.2126, 0.7152, 0.0722])


def nimbus_volumes(proc):
    """The volumes of the Nimbus render, from its 'Nimbus: <volume model>' lines."""
    return [line for line in proc.stdout.splitlines() if re.match(r"Nimbus: .*; shadow rays:", line)]


def render_pair(blend, tmp_path):
    """Frame 1 with both engines at SPP."""
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, proc = render(blend, "nimbus", SPP, tmp_path)
    # No export warning or error (e.g. an instance the exporter could not resolve).
    assert not re.search(r"^Nimbus (warning|error):|nimbus: error", proc.stdout + proc.stderr, re.M), \
        proc.stdout + proc.stderr
    return cyc, nim, proc


def check_frames(blend, tmp_path, last):
    """Frames 2..last in Cycles at CHECK_SPP, one Blender run."""
    out = tmp_path / "check.exr"
    render_cli(blend, "--engine", "cycles", "--spp", CHECK_SPP, "--max-bounces", 4, "--frames", f"2-{last}",
               "--out", out)
    return [read_exr(tmp_path / f"check_{f:04d}.exr") for f in range(2, last + 1)]


# --- two overlapping transformed volumes ---------------------------------------

OVERLAP = PRINCIPLED + '''
write_vdb("a.vdb", {"density": blob(32)}, 0.07)
write_vdb("b.vdb", {"density": blob(24, radius=0.7, soft=0.3)}, 0.075)
# Object space (Cycles' default): density x 1/|M (1,1,1)/sqrt 3| = x 1.45 for this scale.
a = volume_object("Grey", "//a.vdb", principled("Grey", 2.0, (0.8, 0.8, 0.8), 0.4))
a.location, a.rotation_euler, a.scale = (-0.24, 0.0, 0.0), (0.4, 0.3, 0.6), (0.9, 0.5, 0.6)
# World space: the density as given (Object space would make it x 1.25).
b = volume_object("Orange", "//b.vdb", principled("Orange", 3.0, (0.95, 0.5, 0.15), -0.3))
b.location, b.rotation_euler, b.scale = (0.3, 0.1, 0.05), (-0.3, 0.5, -0.2), (0.7, 0.8, 0.9)
b.data.render.space = "WORLD"
keyed(a, "hide_render", [False, False, True])   # frame 2: Grey only, frame 3: Orange only
keyed(b, "hide_render", [False, True, False])
camera(location=(0, -4, 0), type="ORTHO", ortho_scale=2.1)
light("SUN", rotation=(0.5, 0.5, 0.3), energy=1.5)
world((0.5, 0.6, 0.8))
SAVE["res"] = (48, 32)
'''


def test_overlapping_transformed_volumes(tmp_path):
    blend = make_blend(tmp_path, OVERLAP)
    cyc, nim, proc = render_pair(blend, tmp_path)
    assert len(nimbus_volumes(proc)) == 2, proc.stdout
    only_a, only_b = check_frames(blend, tmp_path, 3)
    sky = luminance(cyc)[0, -1]  # a corner: the world only
    la, lb, lab = luminance(only_a), luminance(only_b), luminance(cyc)
    in_a, in_b = np.abs(la - sky) > 0.1 * sky, np.abs(lb - sky) > 0.1 * sky
    overlap = in_a & in_b
    assert (in_a & ~in_b).sum() >= 40 and (in_b & ~in_a).sum() >= 40 and overlap.sum() >= 40, \
        ((in_a & ~in_b).sum(), (in_b & ~in_a).sum(), overlap.sum())
    # Where both are, the coefficients add: more extinction of the bright sky than either alone.
    assert lab[overlap].mean() < 0.9 * min(la[overlap].mean(), lb[overlap].mean()), \
        (lab[overlap].mean(), la[overlap].mean(), lb[overlap].mean())
    # The orange volume tints the image where it is; the grey one does not.
    ca, cb = cyc[in_a & ~in_b].mean(axis=0), cyc[in_b & ~in_a].mean(axis=0)
    assert cb[0] / cb[2] > 1.3 * ca[0] / ca[2], (ca, cb)
    compare(nim, cyc)
    # The overlap alone (8x8 blocks mix it with the rest). Not tighter: with a chromatic and a
    # grey medium of different anisotropy overlapping, Cycles picks the phase function with one
    # weight for all channels (its volume_shader_phase_pick: "we don't weight anisotropy properly
    # depending on color channels"); here that puts its blue about 2 % above, its red about 1 %
    # below the per-channel mixture, which Nimbus renders (checked against Cycles renders of
    # grey versions of this scene, one per channel: Nimbus within 0.1 % of them).
    np.testing.assert_allclose(nim[overlap].mean(axis=0), cyc[overlap].mean(axis=0), rtol=0.04,
                               err_msg="the overlap")


# --- instances --------------------------------------------------------------------

LIGHTING = '''
camera(location=(0, -4, 0), type="ORTHO", ortho_scale=2.7)
light("SUN", rotation=(0.7, -0.3, 0.5), energy=5.0)
world((0.02, 0.025, 0.03))
SAVE["res"] = (48, 32)
'''


def two_places(full, without_right):
    """Both halves show a volume; hiding the right instance removes the right one only."""
    sky = luminance(full)[0, 0]
    lf, lr = luminance(full) - sky, luminance(without_right) - sky
    w = full.shape[1]
    left, right = slice(0, w // 2 - 2), slice(w // 2 + 2, w)
    assert (lf[:, left] > 0.05).sum() >= 30 and (lf[:, right] > 0.05).sum() >= 30, \
        ((lf[:, left] > 0.05).sum(), (lf[:, right] > 0.05).sum())
    assert (lf[:, w // 2 - 1:w // 2 + 1] < 0.02).mean() > 0.5  # apart: a gap between them
    assert lr[:, right].mean() < 0.1 * lf[:, right].mean(), (lr[:, right].mean(), lf[:, right].mean())
    np.testing.assert_allclose(lr[:, left].mean(), lf[:, left].mean(), rtol=0.1)


COLLECTION = PRINCIPLED + '''
write_vdb("blob.vdb", {"density": blob(28, radius=0.75)}, 0.05)
ob = volume_object("Puff", "//blob.vdb", principled("Puff", 1.5, (0.85, 0.75, 0.6), 0.3))
scene.collection.objects.unlink(ob)           # only in the instanced collection
src = bpy.data.collections.new("Source")
src.objects.link(ob)
src.instance_offset = (0.05, 0.0, -0.05)
ob.location, ob.rotation_euler, ob.scale = (0.0, 0.0, 0.08), (0.0, 0.0, 0.5), (1.2, 0.8, 1.0)
for name, loc, rot, scale in (("Left", (-0.62, 0.0, -0.05), (0.3, 0.6, 0.0), (0.6, 0.6, 0.6)),
                              ("Right", (0.6, 0.2, -0.1), (0.0, -0.4, 0.8), (1.0, 0.55, 1.2))):
    e = bpy.data.objects.new(name, None)
    e.instance_type, e.instance_collection = "COLLECTION", src
    e.location, e.rotation_euler, e.scale = loc, rot, scale
    scene.collection.objects.link(e)
    keyed(e, "hide_render", [False, name == "Right"])   # frame 2: the left instance only
''' + LIGHTING


def test_collection_instances(tmp_path):
    blend = make_blend(tmp_path, COLLECTION)
    cyc, nim, proc = render_pair(blend, tmp_path)
    assert len(nimbus_volumes(proc)) == 2, proc.stdout   # two instances, no original
    two_places(cyc, *check_frames(blend, tmp_path, 2))
    compare(nim, cyc)


GEONODES = PRINCIPLED + '''
write_vdb("blob.vdb", {"density": blob(28, radius=0.75)}, 0.05)
src = volume_object("Puff", "//blob.vdb", principled("Puff", 1.5, (0.6, 0.8, 0.9), 0.3))
src.hide_render = True                          # only its instances render
me = bpy.data.meshes.new("Points")
me.from_pydata([(-0.6, 0.0, -0.1), (0.55, 0.1, 0.05)], [], [])
host = bpy.data.objects.new("Host", me)
host.rotation_euler, host.scale = (0.0, 0.3, 0.0), (1.1, 1.0, 0.9)
scene.collection.objects.link(host)
ng = bpy.data.node_groups.new("Scatter", "GeometryNodeTree")
ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
node, link = ng.nodes.new, ng.links.new
gin, gout = node("NodeGroupInput"), node("NodeGroupOutput")
info = node("GeometryNodeObjectInfo")
info.inputs["Object"].default_value = src
inst = node("GeometryNodeInstanceOnPoints")
link(gin.outputs[0], inst.inputs["Points"])
if MODE == "transformed":  # the grids carry this transform (a temporary VDB of the evaluated volume)
    xf = node("GeometryNodeTransform")
    link(info.outputs["Geometry"], xf.inputs["Geometry"])
    xf.inputs["Translation"].default_value = (0.0, 0.0, 0.1)
    xf.inputs["Rotation"].default_value = (0.0, 0.4, 0.3)
    xf.inputs["Scale"].default_value = (1.2, 0.9, 0.7)
    link(xf.outputs[0], inst.inputs["Instance"])
else:
    link(info.outputs["Geometry"], inst.inputs["Instance"])
link(node("GeometryNodeInputPosition").outputs[0], inst.inputs["Rotation"])  # differs per point
inst.inputs["Scale"].default_value = (0.6, 0.75, 0.9)   # with the host's: density x 1.28, x 1.37 (Object space)
# Selection: index < count; count is 2, then 1 at frame 2 (the left instance only).
count = node("ShaderNodeValue")
less = node("FunctionNodeCompare")
less.operation = "LESS_THAN"   # float: index 0, 1 against 2, then 1
link(node("GeometryNodeInputIndex").outputs[0], less.inputs["A"])
link(count.outputs[0], less.inputs["B"])
link(less.outputs[0], inst.inputs["Selection"])
keyed(count.outputs[0], "default_value", [2.0, 1.0])
link(inst.outputs["Instances"], gout.inputs[0])
host.modifiers.new("Scatter", "NODES").node_group = ng
''' + LIGHTING


@pytest.mark.parametrize("mode", ["plain", "transformed"])
def test_geometry_node_instances(tmp_path, mode):
    blend = make_blend(tmp_path, f"MODE = {mode!r}\n" + GEONODES)
    cyc, nim, proc = render_pair(blend, tmp_path)
    assert len(nimbus_volumes(proc)) == 2, proc.stdout   # two instances; the hidden source is not rendered
    two_places(cyc, *check_frames(blend, tmp_path, 2))
    compare(nim, cyc)
