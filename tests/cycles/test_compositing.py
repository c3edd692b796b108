"""Surfaces without a volume material are holdouts in Nimbus (it does not shade them): they end
rays, block light and are transparent where a camera ray sees them, which is what Cycles renders
with a Holdout material on them. With Film > Transparent, RGBA must agree (the same statistical
test as test_sources, the alpha channel on its own)."""
import numpy as np
from test_sources import assert_agree, make_blend, render_pair


def split(pair):
    """(mean, variance) of RGBA -> those of RGB, and of alpha as a grey image."""
    (m, v) = pair
    return (m[..., :3], v[..., :3]), (np.repeat(m[..., 3:], 3, axis=2), np.repeat(v[..., 3:], 3, axis=2))


def test_cloud_over_a_ground_plane_behind_a_box_matches_cycles(tmp_path):
    # A fog sphere standing in a ground plane (which hides its foot, ends rays and blocks the
    # light from below) and partly behind a box, lit by the sun. Film Transparent: the
    # background is alpha 0 in both engines, and so are the holdouts.
    blend = make_blend(tmp_path, """
        camera_sun_sky(scene, distance=3.2)
        scene.render.film_transparent = True
        scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.5  # lights the shade
        holdout = bpy.data.materials.new("Holdout")
        tree = holdout.node_tree
        tree.nodes.clear()
        out = tree.nodes.new("ShaderNodeOutputMaterial")
        tree.links.new(tree.nodes.new("ShaderNodeHoldout").outputs[0], out.inputs["Surface"])
        bpy.ops.mesh.primitive_ico_sphere_add(radius=0.9, subdivisions=3, location=(0.1, 0.6, 0.15))
        bpy.context.object.data.materials.append(principled("Cloud", 2.5, color=(0.9, 0.9, 0.9), anisotropy=0.3))
        bpy.ops.mesh.primitive_plane_add(size=8.0, location=(0.0, 0.0, -0.55))  # cuts the cloud's foot
        bpy.context.object.data.materials.append(holdout)
        bpy.ops.mesh.primitive_cube_add(size=0.6, location=(-0.5, -0.8, 0.5), rotation=(0.0, 0.0, 0.5))
        bpy.context.object.data.materials.append(holdout)
    """)
    # (Four times the usual samples: the cloud's foot, in the shade, is dim.)
    cycles = split(render_pair(blend, "cycles", tmp_path, spp=2048, alpha=True)[None])
    nimbus = split(render_pair(blend, "nimbus", tmp_path, spp=2048, alpha=True)[None])
    assert_agree(nimbus[0], cycles[0], "holdouts: RGB")
    assert_agree(nimbus[1], cycles[1], "holdouts: alpha")
    # Both parts are there: transparent background and holdouts (alpha 0), and the cloud.
    alpha = cycles[1][0][..., 0]
    assert (alpha < 0.01).mean() > 0.2 and (alpha > 0.5).mean() > 0.1, alpha
