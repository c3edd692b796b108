"""Denoising (issue 14, item 2): Cycles' Denoising Albedo and Denoising Normal passes, the
Denoise setting (Open Image Denoise from the bpy wheel), and Blender's compositor Denoise
node on a Nimbus render."""
import numpy as np
from conftest import bpy_script, render_cli, run_bpy_json

from nimbus.farm import layers

RES = "96x54"


def rel_mse(img, ref):
    return float((((img[..., :3] - ref[..., :3]) ** 2) / (ref[..., :3] ** 2 + 1e-2)).mean())


def render(tmp_path, name, *flags):
    render_cli("cloud", "--multilayer", "--res", RES, "--out", tmp_path / f"{name}.exr", *flags)
    return layers.read_layers(tmp_path / f"{name}.exr")[0]


def test_denoising_lowers_the_error_at_16_spp(tmp_path):
    ref = render(tmp_path, "ref", "--spp", 512, "--seed", 11, "--no-denoise")["Combined"][0]
    p = render(tmp_path, "den", "--spp", 16, "--denoise")
    noisy, denoised = p["Noisy Image"][0], p["Combined"][0]
    assert rel_mse(denoised, ref) < 0.5 * rel_mse(noisy, ref), (rel_mse(denoised, ref), rel_mse(noisy, ref))
    # What Cycles writes for a camera ray's volume segment: an albedo in [0, 1], and the view
    # direction (0, 0, -1) as normal where it scattered (0 where it passed through).
    albedo, normal = p["Denoising Albedo"][0], p["Denoising Normal"][0]
    assert albedo.min() >= 0 and albedo.max() <= 1 and albedo.max() > 0.5
    assert np.all(normal[..., :2] == 0) and normal[..., 2].min() >= -1 and normal[..., 2].max() <= 0
    assert (normal[..., 2] < -0.5).any()


def test_the_compositor_denoise_node_works_on_a_nimbus_render(tmp_path):
    code = bpy_script(f"""
        import numpy as np, OpenEXR
        bpy.ops.wm.open_mainfile(filepath="blender_scenes/generated/cloud.blend")
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 96, 54, 100
        scene.nimbus.denoising_store_passes = True
        scene.nimbus.use_denoising = False  # (the shipped cloud denoises by default: here the compositor does)
        im = scene.render.image_settings
        im.file_format, im.color_depth = "OPEN_EXR", "32"
        scene.render.use_file_extension = False
        def shot(path, spp, seed, compositing):
            scene.nimbus.samples, scene.nimbus.seed = spp, seed
            scene.render.use_compositing = compositing
            scene.render.filepath = path
            bpy.ops.render.render(write_still=True)
            with OpenEXR.File(path) as f:
                return np.array(f.parts[0].channels["RGBA"].pixels, np.float64)
        ref = shot({str(tmp_path / 'ref.exr')!r}, 256, 11, False)
        tree = bpy.data.node_groups.new("Denoise", "CompositorNodeTree")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        rl, dn, out = (tree.nodes.new(t) for t in ("CompositorNodeRLayers", "CompositorNodeDenoise", "NodeGroupOutput"))
        for a, b in (("Image", "Image"), ("Denoising Albedo", "Albedo"), ("Denoising Normal", "Normal")):
            tree.links.new(rl.outputs[a], dn.inputs[b])
        tree.links.new(dn.outputs["Image"], out.inputs["Image"])
        scene.compositing_node_group = tree
        raw = shot({str(tmp_path / 'raw.exr')!r}, 16, 0, False)
        comp = shot({str(tmp_path / 'comp.exr')!r}, 16, 0, True)
        err = lambda a: float((((a[..., :3] - ref[..., :3]) ** 2) / (ref[..., :3] ** 2 + 1e-2)).mean())
        result(raw=err(raw), comp=err(comp), same=bool(np.array_equal(raw, comp)),
               outputs=[o.name for o in rl.outputs if o.enabled])
    """)
    r = run_bpy_json(code, timeout=600)
    assert {"Denoising Albedo", "Denoising Normal"} <= set(r["outputs"])
    assert not r["same"] and r["comp"] < 0.5 * r["raw"], r


def test_the_shipped_default_scene_denoises(tmp_path):
    """The first render a user makes (`build.py render`: the shipped cloud) is denoised; the
    benchmark's First render section times it against its 12 s target."""
    import json
    render_cli("cloud", "--res", "64x36", "--spp", 4, "--out", tmp_path / "a.exr", "--stats", tmp_path / "a.json")
    assert json.loads((tmp_path / "a.json").read_text())["denoised"] is True
    render_cli("grey_small", "--spp", 4, "--out", tmp_path / "b.exr", "--stats", tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text())["denoised"] is False  # the test scenes are not
