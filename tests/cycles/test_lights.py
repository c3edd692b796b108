"""Point, spot and area lights against Cycles, on a grey blob under a black sky
(the light is outside the camera's view: only its light in the volume counts)."""
import pytest
from helpers import compare, make_blend, render

SPP = 1024

LIGHTS = {
    "point": 'light("POINT", location=(1.2, -0.8, 0.9), energy=60.0, shadow_soft_size=0.15)',
    "point_sphere": 'light("POINT", location=(1.2, -0.8, 0.9), energy=150.0, shadow_soft_size=0.3, '
                    'use_soft_falloff=False, color=(1.0, 0.7, 0.4))',
    "spot": 'light("SPOT", location=(0.0, -1.0, 1.6), rotation=(0.55, 0.0, 0.0), energy=150.0, '
            'spot_size=0.6, spot_blend=0.4, shadow_soft_size=0.05, use_temperature=True, temperature=4000.0)',
    "area_rect": 'light("AREA", location=(1.3, 0.0, 0.6), rotation=(0.0, 1.2, 0.0), energy=40.0, '
                 'shape="RECTANGLE", size=0.8, size_y=0.3, exposure=0.5)',
    "area_disk": 'light("AREA", location=(-0.6, -0.5, 1.4), rotation=(0.35, -0.3, 0.0), energy=30.0, '
                 'shape="DISK", size=0.6)',
    "area_ellipse_unnormalized": 'light("AREA", location=(-0.6, -0.5, 1.4), rotation=(0.35, -0.3, 0.0), '
                                 'energy=100.0, shape="ELLIPSE", size=0.8, size_y=0.4, normalize=False)',
}
# Two lights per render, lighting the blob from different sides (right, left; top, right),
# so that each one's light dominates its own blocks: half the renders of one light each.
PAIRS = [("point", "area_disk"), ("point_sphere", "area_ellipse_unnormalized"), ("spot", "area_rect")]
assert sorted(sum(PAIRS, ())) == sorted(LIGHTS)


@pytest.mark.parametrize("pair", PAIRS, ids="+".join)
def test_light_matches_cycles(tmp_path, pair):
    blend = make_blend(tmp_path, f"""
        write_vdb("blob.vdb", {{"density": blob(32)}}, 0.05)
        mat = principled("Grey", Density=4.0, Color=(0.8, 0.8, 0.8), Anisotropy=0.2)
        volume_object("Blob", "//blob.vdb", mat)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=1.8)
        world((0, 0, 0))
        {LIGHTS[pair[0]]}
        {LIGHTS[pair[1]]}
    """)
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    # Nimbus at 4x the samples (cheap here): its equiangular points multiply two shadow-ray
    # estimates, which makes a few blocks of this dense blob noisier at equal samples, and
    # the comparison should measure Cycles' noise and any bias, not that.
    nim, proc = render(blend, "nimbus", 4 * SPP, tmp_path)
    assert "ignored" not in proc.stdout, proc.stdout
    assert cyc.mean() > 0.02  # the light reaches the volume
    compare(nim, cyc)


def test_environment_texture_matches_cycles(tmp_path):
    # An HDRI with a bright sun-like patch and a sky gradient, importance-sampled by Nimbus.
    blend = make_blend(tmp_path, """
        write_vdb("blob.vdb", {"density": blob(32)}, 0.05)
        mat = principled("Grey", Density=5.0, Color=(0.85, 0.85, 0.85), Anisotropy=0.3)
        volume_object("Blob", "//blob.vdb", mat)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=1.8)
        h, w = 32, 64
        img = bpy.data.images.new("sky", w, h, float_buffer=True)
        px = np.zeros((h, w, 4), np.float32)
        v = (np.arange(h)[:, None] + 0.5) / h
        px[..., 0], px[..., 1], px[..., 2], px[..., 3] = 0.1 + 0.2 * v, 0.15 + 0.3 * v, 0.3 + 0.5 * v, 1
        px[24:27, 10:13, :3] = (300.0, 250.0, 200.0)   # a small, bright sun high in the sky
        img.pixels.foreach_set(px.ravel())
        img.pack()
        w_ = world()
        env = w_.node_tree.nodes.new("ShaderNodeTexEnvironment")
        env.image = img
        w_.node_tree.links.new(env.outputs["Color"], w_.node_tree.nodes["Background"].inputs["Color"])
        w_.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.8
    """)
    # The small, very bright patch makes this image noisy: more samples keep the blocks within tolerance.
    cyc, _ = render(blend, "cycles", 4 * SPP, tmp_path)
    nim, proc = render(blend, "nimbus", 4 * SPP, tmp_path)
    assert "not evaluate" not in proc.stdout and "black" not in proc.stdout, proc.stdout
    # The patch lights the blob from one side: left and right halves differ.
    assert abs(cyc[:, :16].mean() / cyc[:, 16:].mean() - 1) > 0.1
    compare(nim, cyc)


def test_lights_in_view_match_cycles(tmp_path):
    # Lights the camera sees (Cycles shows them): an area light behind the blob facing the
    # camera, half covered by it, and a spherical point light in front of it.
    blend = make_blend(tmp_path, """
        write_vdb("blob.vdb", {"density": blob(32)}, 0.05)
        mat = principled("Grey", Density=2.0)
        volume_object("Blob", "//blob.vdb", mat)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=1.8)
        world((0, 0, 0))
        area = light("AREA", location=(0.35, 1.5, 0.2), rotation=(-math.pi / 2, 0, 0), energy=8.0,
                     shape="RECTANGLE", size=0.9, size_y=0.5)
        point = light("POINT", location=(-0.5, -1.2, -0.4), energy=4.0, shadow_soft_size=0.12,
                      use_soft_falloff=False)
        for ob in (area, point):
            ob.visible_camera = True  # off by default for lights in Blender 5.0
    """)
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, _ = render(blend, "nimbus", SPP, tmp_path)
    assert cyc.max() > 2.0  # the lights themselves are in the image
    compare(nim, cyc, min_blocks=4)
