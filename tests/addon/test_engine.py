"""The add-on under the bpy module, each test in its own Blender process."""
import json
import textwrap

import numpy as np
import pytest
from conftest import ROOT, SCENES, bpy_script, read_exr, render_cli, run_bpy_json, run_python, summary


def render_script(setup, result_expr, out, samples=2, blend="grey_small.blend"):
    """A bpy script: open a shipped scene, run `setup`, render it with Nimbus
    to an EXR at `out` (an operator error after the render is kept, not
    raised), then print RESULT `result_expr` (a dict expression)."""
    return bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / blend)!r})
        scene = bpy.context.scene
    """) + textwrap.dedent(setup) + textwrap.dedent(f"""
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = {samples}
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.filepath = {str(out)!r}
        raised = None
        try:
            bpy.ops.render.render(write_still=True)
        except RuntimeError as e:  # an ERROR report makes the operator raise, after the render
            raised = str(e)
        print("RESULT " + json.dumps({result_expr}), flush=True)
    """)


def test_engine_registered_and_selectable():
    r = run_bpy_json(bpy_script("""
        scene = bpy.context.scene
        engines = [getattr(c, "bl_idname", None) for c in bpy.types.RenderEngine.__subclasses__()]
        scene.render.engine = "NIMBUS"
        from bl_ui.properties_data_camera import DATA_PT_lens
        from bl_ui.properties_world import WORLD_PT_context_world
        result(engines=engines, selected=scene.render.engine,
               label=nimbus_engine.NimbusRenderEngine.bl_label,
               custom_nodes=nimbus_engine.NimbusRenderEngine.bl_use_shading_nodes_custom,
               samples=scene.nimbus.samples,
               camera_panel="NIMBUS" in DATA_PT_lens.COMPAT_ENGINES,
               world_panel="NIMBUS" in WORLD_PT_context_world.COMPAT_ENGINES,
               has_panel=hasattr(bpy.types, "NIMBUS_PT_sampling"))
        nimbus.unregister()
    """))
    assert "NIMBUS" in r["engines"]
    assert r["selected"] == "NIMBUS" and r["label"] == "Nimbus"
    assert r["custom_nodes"] is False
    assert r["samples"] == 64
    assert r["camera_panel"] and r["world_panel"] and r["has_panel"]


def test_tiles_streamed_during_render(tmp_path):
    out = tmp_path / "t.exr"
    r = run_bpy_json(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        calls = []
        E = nimbus_engine.NimbusRenderEngine
        orig = E._write_rect  # the engine's only begin_result/end_result pair
        def counting(self, x, y, pixels, *args):
            calls.append((x, y) + pixels.shape[:2])
            return orig(self, x, y, pixels, *args)
        E._write_rect = counting
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 4
        scene.nimbus.tile_size = 16
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.filepath = {str(out)!r}
        bpy.ops.render.render(write_still=True)
        result(end_results=len(calls), rects=calls, info={{k: v for k, v in nimbus_engine.LAST_RENDER.items() if k != 'stats'}})
    """))
    # 48x36 in 16-pixel tiles: 3 x 3 tiles, each streamed as it finished.
    assert r["end_results"] == 9
    assert len(set(map(tuple, r["rects"]))) == 9
    assert sum(h * w for (_, _, h, w) in r["rects"]) == 48 * 36
    assert r["info"]["tiles_streamed"] == 9
    img = read_exr(out)
    assert img.shape == (36, 48, 3) and np.isfinite(img).all() and img.mean() > 0.05


def test_cancel_is_honoured(tmp_path):
    out = tmp_path / "c.exr"
    r = run_bpy_json(bpy_script(f"""
        import time
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        E = nimbus_engine.NimbusRenderEngine
        polls = []
        def user_cancelled(self):  # the user presses Esc after the first few polls
            polls.append(time.perf_counter())
            return len(polls) > 3
        E._user_cancelled = user_cancelled
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 1 << 22  # hours of work
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.filepath = {str(out)!r}
        t0 = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        after_cancel = time.perf_counter() - polls[-1]
        result(after_cancel=after_cancel, total=time.perf_counter() - t0,
               cancelled=nimbus_engine.LAST_RENDER.get("cancelled"))
    """))
    assert r["cancelled"] is True
    assert r["after_cancel"] < 5.0  # "within about a second"; generous for a loaded CI machine


def test_missing_vdb_is_reported_not_fatal(tmp_path):
    out = tmp_path / "m.exr"
    r = run_bpy_json(render_script("""
        bpy.data.volumes["Cloud"].filepath = "//does_not_exist.vdb"
        reports = []
        E = nimbus_engine.NimbusRenderEngine
        orig = E._report  # the engine's only caller of RenderEngine.report
        def report(self, severity, msg):
            reports.append((severity, msg))
            return orig(self, severity, msg)
        E._report = report
    """, "dict(reports=reports)", out))
    errors = [m for k, m in r["reports"] if k == "ERROR"]
    assert any("does_not_exist.vdb" in m and "not found" in m for m in errors), r
    img = read_exr(out)  # an image is still written: the world background
    assert np.isfinite(img).all() and img.mean() > 0


def test_wrong_grid_name_is_reported(tmp_path):
    out = tmp_path / "g.exr"
    r = run_bpy_json(render_script("""
        mat = bpy.data.materials["CloudMaterial"]
        mat.node_tree.nodes["Principled Volume"].inputs["Density Attribute"].default_value = "smoke"
    """, 'dict(errors=nimbus_engine.LAST_RENDER["errors"])', out))
    assert any("'smoke'" in e and "density" in e for e in r["errors"]), r
    assert out.is_file()


def test_no_camera_is_reported_on_the_command_line(tmp_path):
    blend = tmp_path / "nocam.blend"
    run_python(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        bpy.data.objects.remove(bpy.data.objects["Camera"])
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """))
    proc = render_cli(blend, "--spp", "1", "--out", tmp_path / "x.exr", check=False)
    assert proc.returncode != 0
    assert "camera" in (proc.stdout + proc.stderr).lower()
    assert "Traceback" not in proc.stderr


def test_connected_input_warns_and_uses_default(tmp_path):
    out = tmp_path / "w.exr"
    r = run_bpy_json(render_script("""
        nt = bpy.data.materials["CloudMaterial"].node_tree
        tex = nt.nodes.new("ShaderNodeTexNoise")  # not evaluated by Nimbus
        nt.links.new(tex.outputs["Fac"], nt.nodes["Principled Volume"].inputs["Density"])
    """, 'dict(warnings=nimbus_engine.LAST_RENDER["warnings"])', out, samples=1))
    assert any("'Density'" in w and "CloudMaterial" in w for w in r["warnings"]), r


def test_cli_both_engines_print_summary(tmp_path):
    for engine in ("nimbus", "cycles"):
        out = tmp_path / f"{engine}.exr"
        proc = render_cli("cloud", "--engine", engine, "--spp", "2", "--res", "64x36", "--threads", "2",
                          "--max-bounces", "2", "--out", out, "--stats", tmp_path / f"{engine}.json")
        s = summary(proc)
        assert s["engine"] == engine
        assert float(s["seconds"]) > 0 and int(s["spp"]) == 2
        assert (int(s["lookups"]) > 0) if engine == "nimbus" else (s["lookups"] == "-1")
        assert s["method"]
        img = read_exr(out)
        assert img.shape == (36, 64, 3) and np.isfinite(img).all()
        assert out.with_suffix(".png").is_file()
        stats = json.loads((tmp_path / f"{engine}.json").read_text())
        assert stats["engine"] == engine


def test_cli_rejects_absurd_settings(tmp_path):
    for args in (["--spp", "0"], ["--res", "0x10"], ["--method", "teleport"], ["--time-limit", "-3"]):
        proc = render_cli("cloud", *args, "--out", tmp_path / "a.exr", check=False)
        assert proc.returncode != 0, args
        assert "Traceback" not in proc.stderr, proc.stderr


def test_readme_headless_script(tmp_path):
    readme = (ROOT / "README.md").read_text()
    start = readme.index("<!-- headless-script -->")
    block = readme[start:].split("```python", 1)[1].split("```", 1)[0]
    assert "import bpy" in block and "scene.render.engine = 'NIMBUS'" in block
    out = tmp_path / "readme.exr"
    code = block.replace("/tmp/nimbus_cloud.exr", str(out))
    run_python(code)
    img = read_exr(out)
    assert np.isfinite(img).all() and img.std() > 0


def test_lookups_pass_in_multilayer_exr(tmp_path):
    import OpenEXR
    out = tmp_path / "ml.exr"
    r = run_bpy_json(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 4
        im = scene.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.color_depth = "32"
        scene.render.filepath = {str(out)!r}
        scene.render.use_file_extension = False
        bpy.ops.render.render(write_still=True)
        result(lookups=nimbus_engine.LAST_RENDER["lookups"], plan=nimbus_engine.LAST_RENDER["plan"])
    """))
    with OpenEXR.File(str(out)) as f:
        chans = {k: c.pixels for p in f.parts for k, c in p.channels.items()}
    key = next(k for k in chans if "Lookups" in k)
    assert r["lookups"] > 0
    assert float(chans[key].sum()) == pytest.approx(r["lookups"], rel=1e-6)
    assert r["plan"]["method"] in ("delta", "decomposition")

    def rgb(name):
        px = np.asarray(chans[f"ViewLayer.{name}"], np.float64)  # the OpenEXR module groups RGB(A)
        return px[..., :3]
    combined = rgb("Combined")
    passes = {name: rgb(name) for name in ("VolumeDir", "VolumeInd", "Emit")}
    assert all(np.isfinite(p).all() for p in passes.values())
    assert passes["VolumeDir"].mean() > 0 and passes["VolumeInd"].mean() > 0
    assert passes["Emit"].max() == 0  # the scene does not emit
    # Combined = the light passes + the background seen directly (>= 0, and 0 where the volume is opaque).
    rest = combined - sum(passes.values())
    assert rest.min() > -1e-4 * combined.max()


def test_stats_json_and_tracker_flags(tmp_path):
    stats = tmp_path / "s.json"
    proc = render_cli("chromatic_small", "--spp", "2", "--method", "spectral", "--spectral-scheme", "max",
                      "--shadow", "track-length", "--octree-depth", "4", "--sampler", "sobol", "--scatter", "reservoir",
                      "--volume-sampling", "distance", "--out", tmp_path / "s.exr", "--stats", stats)
    s = summary(proc)
    assert s["method"] == "spectral"
    d = json.loads(stats.read_text())
    assert d["plan"]["scheme"] == "max" and d["plan"]["shadow"] == "track-length" and d["plan"]["spectral"]
    assert d["plan"]["sampler"] == "sobol" and d["plan"]["scatter"] == "reservoir"
    assert d["plan"]["volume_sampling"] == "distance"
    for key in ("lookups", "node_visits", "real_collisions", "null_collisions", "paths", "max_weight",
                "nonfinite", "build_seconds", "render_seconds"):
        assert key in d["stats"], key
    assert d["stats"]["lookups"] == int(s["lookups"]) and d["stats"]["nonfinite"] == 0


def test_biased_combination_is_warned(tmp_path):
    proc = render_cli("grey_small", "--spp", "1", "--method", "delta", "--majorant-scale", "0.5",
                      "--out", tmp_path / "b.exr")
    assert "biased" in proc.stdout


def test_decomposition_saves_lookups_on_the_cloud(tmp_path):
    # Shipped cloud, equal samples: decomposition makes fewer lookups than delta
    # over the same hierarchy, and both fewer than with one node per volume. The
    # hierarchy is the fine one the seed's table is about (cheap node visits).
    look = {}
    for method in ("delta", "decomposition"):
        for depth in (1, 12):
            proc = render_cli("cloud", "--res", "96x54", "--spp", "4", "--method", method, "--octree-depth", depth,
                              "--octree-visit-cost", "0.25", "--out", tmp_path / "l.exr")
            look[method, depth] = int(summary(proc)["lookups"])
    assert look["decomposition", 12] < look["delta", 12] < look["delta", 1], look
    assert look["decomposition", 12] < look["decomposition", 1], look


def test_internal_error_is_reported_and_image_written(tmp_path):
    out = tmp_path / "e.exr"
    r = run_bpy_json(render_script("""
        E = nimbus_engine.NimbusRenderEngine
        E._write_rect_orig = E._write_rect
        calls = []
        def write_once_then_fail(self, *a, **k):  # the first tile breaks, the fallback result must still come
            calls.append(1)
            if len(calls) == 1:
                raise ValueError("simulated failure")
            return E._write_rect_orig(self, *a, **k)
        E._write_rect = write_once_then_fail
    """, 'dict(errors=nimbus_engine.LAST_RENDER.get("errors"))', out))
    assert any("simulated failure" in e for e in r["errors"]), r
    assert out.is_file()


def test_volume_precision_is_exported_and_halves_the_grid(tmp_path):
    # Volume > Render > Precision reaches the core (Blender's default is Half, as Cycles
    # then holds the grid in 16 bits); a Full volume holds a float grid, with more bytes.
    r = run_bpy_json(bpy_script(f"""
        from nimbus import core
        from nimbus.export import export_scene
        from nimbus.engine import render_settings
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / "cloud.blend")!r})
        scene = bpy.context.scene
        vol = next(o for o in scene.objects if o.type == "VOLUME").data
        out = {{"default": vol.render.precision}}
        for p in ("HALF", "FULL"):
            vol.render.precision = p
            desc, _ = export_scene(bpy.context.evaluated_depsgraph_get(), render_settings(scene))
            s = core.Session(desc)
            out[p] = {{"key": desc["volumes"][0]["precision"], "bytes": s.plan["grid_bytes"], "errors": s.errors}}
        print("RESULT " + json.dumps(out), flush=True)
    """))
    assert r["default"] == "HALF"
    assert r["HALF"]["key"] == "half" and r["FULL"]["key"] == "full"
    assert not r["HALF"]["errors"] and not r["FULL"]["errors"]
    assert r["HALF"]["bytes"] < r["FULL"]["bytes"], r


def test_mist_pass_in_multilayer_exr(tmp_path):
    """View Layer > Passes > Mist with the World's Mist settings: a Mist pass in [0, 1], 1 where
    the background is seen, lower where the cloud is, nearer than the mist's end."""
    import OpenEXR
    out = tmp_path / "mist.exr"
    run_bpy_json(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 16
        scene.view_layers[0].use_pass_mist = True
        scene.world.mist_settings.start = 0.0
        scene.world.mist_settings.depth = 100.0
        scene.world.mist_settings.falloff = "LINEAR"
        im = scene.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.color_depth = "32"
        scene.render.filepath = {str(out)!r}
        scene.render.use_file_extension = False
        bpy.ops.render.render(write_still=True)
        result(done=True)
    """))
    with OpenEXR.File(str(out)) as f:
        chans = {k: c.pixels for p in f.parts for k, c in p.channels.items()}
    key = next(k for k in chans if "Mist" in k)
    mist = np.asarray(chans[key], np.float64)
    assert np.isfinite(mist).all() and mist.min() >= 0.0 and mist.max() <= 1.0
    assert mist.max() == 1.0 and mist.min() < 0.99  # the background, and the cloud in front of the mist
