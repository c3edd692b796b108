"""Rendered viewport shading, headless: the progressive session (nimbus.viewport) with
the real core and with a stand-in, the viewport camera, and the engine's
view_update / view_draw driven with a real depsgraph and a stand-in 3D view."""
import copy
import gc
import json
import textwrap
import weakref

import numpy as np
import pytest
from conftest import SCENES, bpy_script, run_bpy_json, run_python

from nimbus import viewport


# ---------------------------------------------------------------------------- statistics
def fixed_render(core, desc, spp, seed):
    d = copy.deepcopy(desc)
    d["settings"] = dict(d["settings"], spp=spp, seed=seed, time_limit=0.0, threads=2)
    img, _ = core.render(d)
    return img[..., :3].astype(np.float64)


def blocks(image, b):
    """Means over b x b pixel blocks: noise shrinks by b^2, a systematic difference does not."""
    h, w = image.shape[:2]
    return image[:h // b * b, :w // b * b].reshape(h // b, b, w // b, b, -1).mean(axis=(1, 3))


class Reference:
    """Two independent fixed-sample renders: their mean is the reference, their
    difference measures the per-sample variance (averaged over pixels)."""

    def __init__(self, core, desc, n=512):
        self.a, self.b = fixed_render(core, desc, n, 1001), fixed_render(core, desc, n, 2002)
        self.n = n

    def ratio(self, image, samples, block=1):
        """Mean squared error against the reference over what an unbiased image with
        `samples` samples per pixel should have: 1 on average for the scene rendered,
        far more for another one (most clearly with block > 1)."""
        a, b = blocks(self.a, block), blocks(self.b, block)
        variance = float(np.mean((a - b) ** 2)) * self.n / 2.0
        assert variance > 0
        image = blocks(np.asarray(image, np.float64)[..., :3], block)
        mse = float(np.mean((image - 0.5 * (a + b)) ** 2))
        return mse / (variance * (1.0 / samples + 1.0 / (2 * self.n)))

    def mse(self, image):
        return float(np.mean((np.asarray(image, np.float64)[..., :3] - 0.5 * (self.a + self.b)) ** 2))


@pytest.fixture(scope="module")
def grey_desc(tmp_path_factory):
    """grey_small.blend (48x36, a VDB cloud, a sun, a world colour) exported for the core."""
    path = tmp_path_factory.mktemp("viewport") / "grey.json"
    run_bpy_json(bpy_script(f"""
        from nimbus.export import export_scene
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        dg = bpy.context.evaluated_depsgraph_get()
        desc, messages = export_scene(dg, nimbus_engine.render_settings(bpy.context.scene))
        json.dump(desc, open({str(path)!r}, "w"))
        result(messages=messages)
    """))
    desc = json.load(open(path))
    desc["settings"]["threads"] = 2
    return desc


def with_settings(desc, **settings):
    d = copy.deepcopy(desc)
    d["settings"].update(settings)
    return d


def converge(ps, snapshots=None):
    """Drive a ProgressiveSession as view_draw does until it converged; keep
    (image, samples) whenever the samples grew."""
    last = 0
    for _ in range(1_000_000):  # a guard only: each call waits at most 0.05 s for a tile
        if ps.converged:
            return
        if ps.update(0.05) and snapshots is not None:
            img, n = ps.image()
            if n > last:
                snapshots.append((np.array(img), n))
                last = n
    raise AssertionError("the progressive render never converged")


# ---------------------------------------------------------------------------- real core
def test_progressive_image_converges_like_one_over_sqrt_n(core, grey_desc):
    ps = viewport.ProgressiveSession()
    assert ps.start(with_settings(grey_desc, spp=256)), ps.error
    assert ps.running and ps.needs_redraw and ps.target == 256
    snapshots = []
    converge(ps, snapshots)
    assert not ps.running and not ps.needs_redraw and ps.native is None  # released at the target
    img, n = ps.image()
    assert img.shape == (36, 48, 4) and img.dtype == np.float32 and n >= 256 and ps.samples == n
    assert snapshots[-1][1] == n and np.array_equal(snapshots[-1][0], img)
    assert np.all(img[..., 3] == 1.0)
    assert not img.flags.writeable  # image() hands out a read-only view

    ref = Reference(core, grey_desc)
    ratios = [(s, ref.ratio(im, s)) for im, s in snapshots]
    # The error against the reference falls like 1/sqrt(samples) for every image shown
    # on the way (measured ratios 0.8-1.1; small counts are too noisy to bound tightly).
    for s, r in ratios:
        if s >= 8:
            assert 0.5 < r < 2.0, (s, r, ratios)
    assert 0.5 < ratios[-1][1] < 2.0
    first_image, first_samples = snapshots[0]
    if first_samples * 16 <= n:  # and the image shown first is visibly noisier than the last
        assert ref.mse(first_image) > 4 * ref.mse(img)


def test_edit_restarts_releases_old_session_and_shows_edit(core, grey_desc):
    ps = viewport.ProgressiveSession()
    ps.start(with_settings(grey_desc, spp=10 ** 6))  # would run for minutes
    while ps.samples < 4:
        ps.update(0.05)
    old = weakref.ref(ps.native)
    before, _ = ps.image()
    before = np.array(before)

    thin = with_settings(grey_desc, spp=128)
    thin["volumes"][0]["density_scale"] *= 0.1  # a much thinner cloud
    assert ps.restart(thin)
    gc.collect()
    assert old() is None, "the old native session must be freed on restart"
    shown, samples = ps.image()
    assert samples == 0 and np.array_equal(shown, before)  # the old image stays until new tiles come
    assert ps.starts == 2 and ps.running and not ps.converged
    converge(ps)
    img, n = ps.image()
    ref = Reference(core, thin)
    assert 0.5 < ref.ratio(img, n) < 2.0, "the new image must be the edited scene's"
    assert Reference(core, grey_desc, n=128).ratio(img, n, block=4) > 5, "and not the old one's"

    # A camera edit: move the camera sideways; the image is the new view's.
    moved = with_settings(grey_desc, spp=128)
    m = np.array(moved["camera"]["matrix"], float)
    m[:3, 3] += 0.6 * m[:3, 0]  # along the camera's X
    moved["camera"]["matrix"] = m.tolist()
    assert ps.restart(moved) and ps.starts == 3
    converge(ps)
    img, n = ps.image()
    assert 0.5 < Reference(core, moved).ratio(img, n) < 2.0
    assert Reference(core, grey_desc, n=128).ratio(img, n, block=4) > 5

    ps.stop()
    assert ps.image() == (None, 0) and not ps.running


def test_view_changes_render_the_built_scene_without_loading(core, grey_desc):
    """An orbit and a resize restart the render from the scene already built (no grid read,
    no structure built, no loader), and the image is the one a full build of that view gives.
    A material edit builds again but reads no grid that stayed; stop() frees the scene."""
    grids_before = core.native.grid_cache()["grids"]
    ps = viewport.ProgressiveSession()
    desc = with_settings(grey_desc, spp=6)
    assert ps.start(desc) and ps.loads == 1
    converge(ps)
    loads = core.native.grid_cache()["loads"]
    moved = copy.deepcopy(desc)
    m = np.array(moved["camera"]["matrix"], float)
    m[:3, 3] += 0.4 * m[:3, 0]
    moved["camera"]["matrix"] = m.tolist()
    for view in (moved, dict(moved, resolution=(40, 30))):
        builds = core.native.majorant_builds()
        assert ps.restart_view(view)
        assert not ps.loading and ps.running  # rendering at once: nothing to load
        converge(ps)
        assert core.native.majorant_builds() == builds
        img, n = ps.image()
        full = viewport.ProgressiveSession()  # the same view built from scratch
        assert full.start(view)
        converge(full)
        np.testing.assert_array_equal(img, full.image()[0])
        full.stop()
    assert ps.loads == 1 and ps.starts == 3
    assert core.native.grid_cache()["loads"] == loads  # (the full builds found the grid held)

    # A setting the structures were built for: built again (the grid is still held: not read).
    assert ps.restart_view(with_settings(moved, method="decomposition", spp=2)) and ps.loads == 2
    converge(ps)
    edited = with_settings(moved, spp=2)
    edited["volumes"][0]["density_scale"] *= 0.5  # a material edit: update_scene builds again
    assert ps.restart(edited) and ps.loads == 3
    converge(ps)
    assert core.native.grid_cache()["loads"] == loads
    ps.stop()
    gc.collect()
    assert core.native.grid_cache()["grids"] == grids_before


def test_stop_and_restarts_free_native_memory():
    """In a fresh process: a large viewport's session (accumulation buffers of
    64 MB) is freed by stop(), and restarts do not accumulate sessions."""
    r = json.loads(run_python(textwrap.dedent("""
        import gc, json, weakref, numpy as np
        from nimbus import viewport

        def rss():
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * 4096

        d = np.zeros((8, 8, 8), np.float32); d[2:6, 2:6, 2:6] = 1.0
        desc = {"resolution": (2048, 2048),
                "camera": {"type": "ORTHO", "matrix": [[1, 0, 0, 0], [0, 0, -1, -5], [0, 1, 0, 0], [0, 0, 0, 1]],
                           "frame": [(1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1)],
                           "clip_start": 0.01, "clip_end": 100.0},
                "volumes": [{"name": "v", "density_array": d, "index_to_world": np.diag([0.2, 0.2, 0.2, 1.0]),
                             "material": {"density": 2.0, "color": (1, 1, 1), "absorption_color": (0, 0, 0)}}],
                "world": {"color": (1, 1, 1)}, "suns": [],
                "settings": {"spp": 1000, "threads": 2, "seed": 0}}
        gc.collect()
        base = rss()
        ps = viewport.ProgressiveSession()
        ps.start(desc)
        while ps.loading:  # the scene loads on the core's thread
            ps.update(0.05)
        ref = weakref.ref(ps.native)
        ps.update()
        running = rss()
        for _ in range(6):
            ps.restart(desc)
            ps.update()
        restarted = rss()
        ps.stop()
        gc.collect()
        print(json.dumps(dict(base=base, running=running, restarted=restarted, stopped=rss(),
                              dead=ref() is None, native=ps.native is None, image=ps.image()[0] is None)))
    """)).stdout.strip().splitlines()[-1])
    assert r["dead"] and r["native"] and r["image"]
    session = r["running"] - r["base"]
    assert session > 48 << 20, r  # the session's buffers (at least 4M pixels x 12 bytes) while it runs
    assert r["restarted"] - r["running"] < session / 2, r  # one session at a time, not seven
    assert r["stopped"] - r["base"] < session / 4, r  # and (allocator slack aside) nothing after stop()


# ---------------------------------------------------------------------------- stand-in session
class StandIn:
    """A scripted native session: the test says which tiles finish and how many
    samples every pixel has; pixels read as the scene's 'level'."""
    made = []

    def __init__(self, desc):
        if desc.get("fail"):
            raise ValueError("bad scene")
        self.desc = desc
        self.w, self.h = desc["resolution"]
        self.level = desc["level"]
        self.finished, self.samples, self.done = [], 0, False
        self.started = self.cancelled = self.waited = False
        StandIn.made.append(self)

    def start(self):
        self.started = True

    def poll(self, timeout):
        out, self.finished = self.finished, []
        return out

    def read(self, x, y, w, h):
        return np.full((h, w, 4), self.level, np.float32)

    def image(self):
        return self.read(0, 0, self.w, self.h)

    def cancel(self):
        self.cancelled = True

    def wait(self):
        self.waited = True


def test_progressive_session_logic_with_a_stand_in():
    StandIn.made.clear()
    ps = viewport.ProgressiveSession(factory=StandIn)
    desc = {"resolution": (32, 16), "level": 1.0, "settings": {"spp": 8, "threads": 2}}
    assert ps.image() == (None, 0) and not ps.update()
    assert ps.start(desc)
    a = StandIn.made[-1]
    s = a.desc["settings"]
    assert a.started and s["time_limit"] == viewport.MAX_TIME_LIMIT and s["spp"] == 8  # progressive mode
    assert s["tile_size"] == 8  # 4x2 tiles of 8 px for 2 threads
    img, n = ps.image()
    assert n == 0 and img.shape == (16, 32, 4) and not img.any()  # transparent until tiles come
    assert not ps.update()  # nothing new
    a.finished = [(0, 0, 8, 8)]
    v = ps.version
    assert ps.update() and ps.version > v
    img2, _ = ps.image()
    assert img2[:8, :8].min() == 1.0 and img2[8:].max() == 0.0 and not img.any()  # copy on write
    a.samples = 3
    a.finished = [(8, 0, 8, 8)]
    assert ps.update() and ps.samples == 3 and not ps.converged
    assert "3/8" in ps.status()

    # restart: the old session is cancelled and waited for; its image stays until new tiles come
    b_desc = dict(desc, level=2.0)
    assert ps.restart(b_desc)
    b = StandIn.made[-1]
    assert a.cancelled and a.waited and ps.native is b and ps.samples == 0
    assert ps.image()[0][:8, :16].min() == 1.0
    b.finished = [(0, 0, 8, 8)]
    ps.update()
    img, _ = ps.image()
    assert img[:8, :8].min() == 2.0 and img[:8, 8:16].min() == 1.0
    assert not a.finished and ps.update() is False  # the old session is never polled again

    # the target reached: cancelled, final image taken, session released
    b.samples = 8
    assert ps.update() and ps.converged and not ps.running and not ps.needs_redraw
    assert b.cancelled and b.waited and ps.native is None
    img, n = ps.image()
    assert n == 8 and img.min() == 2.0 and "Done" in ps.status()
    assert not ps.update()

    # a time limit that ran out ends the render too
    assert ps.restart(dict(desc, level=3.0, settings={"spp": 1000, "time_limit": 2.0}))
    c = StandIn.made[-1]
    assert c.desc["settings"]["time_limit"] == 2.0
    c.samples, c.done = 5, True
    assert ps.update() and ps.converged and ps.samples == 5

    # a new size starts from a transparent image; a rejected scene reports why
    assert not ps.restart(dict(desc, resolution=(8, 8), fail=True))
    assert ps.error == "bad scene" and "bad scene" in ps.status() and not ps.running
    img, _ = ps.image()
    assert img.shape == (8, 8, 4) and not img.any()
    assert ps.restart(dict(desc, resolution=(8, 8))) and ps.error is None

    ps.stop()
    assert StandIn.made[-1].cancelled and ps.image() == (None, 0) and ps.native is None


def test_tile_size_and_texture_rows():
    assert viewport.viewport_tile_size(1920, 1080, 16) == 64
    assert viewport.viewport_tile_size(48, 36, 2) == 16
    assert viewport.viewport_tile_size(20, 20, 64) == 8
    img = np.arange(2 * 3 * 4, dtype=np.float64).reshape(2, 3, 4)
    data = viewport.texture_data(img)
    assert data.dtype == np.float32 and data.shape == (24,) and data.flags.c_contiguous
    np.testing.assert_array_equal(data[:12], img[1].ravel())  # GPU textures start at the bottom row


def test_texture_drawer_with_stand_in_gpu_modules(monkeypatch):
    """The GPU calls view_draw makes (no GPU here: stand-in modules record them)."""
    import sys
    import types
    calls = []
    gpu = types.ModuleType("gpu")
    gpu.types = types.SimpleNamespace(
        Buffer=lambda fmt, n, data: calls.append(("buffer", fmt, n, np.array(data))) or ("buf", n),
        GPUTexture=lambda size, format, data: calls.append(("texture", size, format, data)) or ("tex", size))
    gpu.state = types.SimpleNamespace(blend_set=lambda mode: calls.append(("blend", mode)))
    presets = types.ModuleType("gpu_extras.presets")
    presets.draw_texture_2d = lambda tex, pos, w, h: calls.append(("draw", tex, pos, w, h))
    extras = types.ModuleType("gpu_extras")
    extras.presets = presets
    for name, mod in (("gpu", gpu), ("gpu_extras", extras), ("gpu_extras.presets", presets)):
        monkeypatch.setitem(sys.modules, name, mod)
    engine = types.SimpleNamespace(bind_display_space_shader=lambda scene: calls.append(("bind", scene)),
                                   unbind_display_space_shader=lambda: calls.append(("unbind",)))
    image = np.random.default_rng(1).random((3, 5, 4)).astype(np.float32)
    image[1, 2, :3] = (7.5, 0.25, 40.0)  # scene-referred radiance above 1: uploaded as is, linear
    drawer = viewport.TextureDrawer()
    drawer.draw(engine, "scene", image, 7, 5, 3)
    kinds = [c[0] for c in calls]
    assert kinds == ["buffer", "texture", "blend", "bind", "draw", "unbind", "blend"], kinds
    _, fmt, n, data = calls[0]
    assert fmt == "FLOAT" and n == 60 and data.dtype == np.float32
    # Bottom row first, linear and unclamped: colour management (view transform, look, exposure)
    # is the display-space shader's, bound around the draw (order checked above).
    np.testing.assert_array_equal(data.reshape(3, 5, 4), image[::-1])
    assert data.max() == 40.0
    assert calls[1][1:] == ((5, 3), "RGBA16F", ("buf", 60))
    assert calls[4][1:] == (("tex", (5, 3)), (0, 0), 5, 3)
    assert calls[2] == ("blend", "ALPHA_PREMULT") and calls[-1] == ("blend", "NONE")
    calls.clear()
    drawer.draw(engine, "scene", image, 7, 5, 3)  # same version: drawn again, not uploaded again
    assert [c[0] for c in calls] == ["blend", "bind", "draw", "unbind", "blend"]
    drawer.draw(engine, "scene", image, 8, 5, 3)
    assert calls[5][0] == "buffer"
    drawer.free()
    assert drawer.texture is None


# ---------------------------------------------------------------------------- camera
def perspective(l, r, b, t, n, f):
    return [[2 * n / (r - l), 0, (r + l) / (r - l), 0], [0, 2 * n / (t - b), (t + b) / (t - b), 0],
            [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)], [0, 0, -1, 0]]


def orthographic(l, r, b, t, n, f):
    return [[2 / (r - l), 0, 0, -(r + l) / (r - l)], [0, 2 / (t - b), 0, -(t + b) / (t - b)],
            [0, 0, -2 / (f - n), -(f + n) / (f - n)], [0, 0, 0, 1]]


def test_view_camera_from_matrices():
    view = np.eye(4)
    view[:3, 3] = (0, 0, -10)  # the eye at z = +10 looking down -z
    cam = viewport.view_camera(view, perspective(-0.2, 0.4, -0.3, 0.3, 0.5, 200.0))
    assert cam["type"] == "PERSP"
    np.testing.assert_allclose(cam["frame"], [(0.8, 0.6, -1), (0.8, -0.6, -1), (-0.4, -0.6, -1), (-0.4, 0.6, -1)],
                               atol=1e-9)
    assert cam["clip_start"] == pytest.approx(0.5) and cam["clip_end"] == pytest.approx(200.0)
    np.testing.assert_allclose(np.array(cam["matrix"])[:3, 3], (0, 0, 10))
    # Blender's orthographic views clip from -clip_end/2: the rays start at the near plane instead
    cam = viewport.view_camera(view, orthographic(-3, 3, -2, 2, -50.0, 50.0))
    assert cam["type"] == "ORTHO"
    np.testing.assert_allclose(cam["frame"], [(3, 2, -1), (3, -2, -1), (-3, -2, -1), (-3, 2, -1)], atol=1e-9)
    assert cam["clip_start"] == 0.0 and cam["clip_end"] == pytest.approx(100.0)
    np.testing.assert_allclose(np.array(cam["matrix"])[:3, 3], (0, 0, 60))


def test_view_camera_matches_the_scene_camera(core, tmp_path):
    """In camera view Blender draws with the camera's own projection: the camera built
    from it must frame the image exactly as the final render's camera export does."""
    r = run_bpy_json(bpy_script(f"""
        from nimbus import viewport
        from nimbus.export.camera import export_camera
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        scene = bpy.context.scene
        cam = scene.camera
        out = []
        for kind, fit, shift_y, lens, res in (("PERSP", "VERTICAL", 0.0, None, (48, 36)),
                                              ("PERSP", "HORIZONTAL", -0.1, 70.0, (40, 50)),
                                              ("ORTHO", "AUTO", 0.05, None, (48, 36))):
            cam.data.type, cam.data.sensor_fit, cam.data.shift_y = kind, fit, shift_y
            cam.data.ortho_scale = 2.5
            if lens:
                cam.data.lens = lens
            scene.render.resolution_x, scene.render.resolution_y = res
            dg = bpy.context.evaluated_depsgraph_get()
            ob = cam.evaluated_get(dg)
            window = ob.calc_matrix_camera(dg, x=res[0], y=res[1])
            view = ob.matrix_world.normalized().inverted()
            out.append(dict(res=res, scene=export_camera(scene, dg), view=viewport.view_camera(view, window)))
        result(cameras=out)
    """))
    for c in r["cameras"]:
        s, v = c["scene"], c["view"]
        assert s["type"] == v["type"]
        np.testing.assert_allclose(v["matrix"], s["matrix"], atol=1e-5)
        sf, vf = np.array(s["frame"]), np.array(v["frame"])
        if s["type"] == "PERSP":
            sf = sf / -sf[:, 2:3]
            np.testing.assert_allclose(vf, sf, rtol=1e-4, atol=1e-5)
        else:
            np.testing.assert_allclose(vf[:, :2], sf[:, :2], rtol=1e-4, atol=1e-5)
        assert v["clip_start"] == pytest.approx(s["clip_start"], rel=1e-3)
        assert v["clip_end"] == pytest.approx(s["clip_end"], rel=1e-2)  # float32 matrices: far is approximate
        # the same rays, so the same image (same seed, same samples)
        d = {"resolution": c["res"], "volumes": [{"name": "v", "density_array": np.ones((4, 4, 4), np.float32),
                                                  "index_to_world": np.diag([0.3, 0.3, 0.3, 1.0]),
                                                  "material": {"density": 5.0, "color": (0.8, 0.8, 0.8)}}],
             "world": {"color": (0.2, 0.3, 0.5)}, "suns": [],
             "settings": {"spp": 2, "threads": 2, "max_bounces": 2}}
        a, _ = core.render(dict(d, camera=s))
        b, _ = core.render(dict(d, camera=v))
        assert a[..., 0].std() > 0.01  # the volume is in view
        assert np.mean(np.abs(a - b)) < 1e-3 * max(1e-3, np.mean(np.abs(a)))


# ---------------------------------------------------------------------------- the engine
ENGINE_SCRIPT = """
    import gc, time, types, weakref
    import numpy as np
    from mathutils import Matrix
    from nimbus import viewport
    from nimbus.export import export_scene
    bpy.ops.wm.open_mainfile(filepath={blend!r})
    scene = bpy.context.scene
    scene.render.engine = "NIMBUS"
    scene.nimbus.samples = 48
    scene.nimbus.preview_samples = 0  # as Samples
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    cam = scene.camera
    E = nimbus_engine.NimbusRenderEngine
    W, H = 48, 36
    OUT = {out!r}

    class Drawer:  # stands in for the GPU texture drawer (no GPU in background mode)
        def __init__(self):
            self.uploads, self.version, self.freed = 0, None, False
        def draw(self, engine, scene, image, version, width, height):
            assert image.shape == (height, width, 4), (image.shape, width, height)
            if version != self.version:
                self.uploads, self.version, self.image = self.uploads + 1, version, np.array(image)
        def free(self):
            self.freed = True

    def make_engine():  # what view_update/view_draw use of the RenderEngine Blender makes
        eng = types.SimpleNamespace(redraws=0, stats=[])
        eng.tag_redraw = lambda: setattr(eng, "redraws", eng.redraws + 1)
        eng.update_stats = lambda stats, info: eng.stats.append(info)
        eng._viewport = viewport.ViewportRender(drawer=Drawer())
        return eng

    def camera_view(dg, offset=(0.0, 0.0, 0.0)):
        ob = cam.evaluated_get(dg)
        view = (ob.matrix_world @ Matrix.Translation(offset)).inverted()
        rv3d = types.SimpleNamespace(view_matrix=view, window_matrix=ob.calc_matrix_camera(dg, x=W, y=H),
                                     view_perspective="CAMERA")
        return types.SimpleNamespace(region=types.SimpleNamespace(width=W, height=H), region_data=rv3d)

    def draw_until_converged(eng, ctx, dg):
        for i in range(100000):  # a guard only
            before = eng.redraws
            E.view_draw(eng, ctx, dg)
            if eng.redraws == before:  # no redraw asked for: the image is final
                return i + 1
            time.sleep(0.002)
        raise RuntimeError("the viewport never converged")

    def save(eng, name):
        vp = eng._viewport
        assert vp.progressive.error is None and vp.export_error is None, (vp.progressive.error, vp.export_error)
        assert vp.progressive.converged and vp.drawer.version == vp.progressive.version, name
        np.save(OUT + "/" + name + ".npy", vp.drawer.image)
        return vp.progressive.samples

    res = {{}}
    dg = bpy.context.evaluated_depsgraph_get()
    eng = make_engine()
    ctx = camera_view(dg)
    E.view_update(eng, ctx, dg)
    vp = eng._viewport
    res["starts_before_draw"] = vp.progressive.starts  # the view comes with the first draw
    draw_until_converged(eng, ctx, dg)
    res["samples"] = save(eng, "camera_view")
    res["uploads"] = eng._viewport.drawer.uploads
    res["status"] = eng.stats[-1]
    res["starts_1"] = vp.progressive.starts
    res["released_at_target"] = vp.progressive.native is None

    E.view_update(eng, ctx, dg)  # an update that changed nothing the render uses
    E.view_draw(eng, ctx, dg)
    res["starts_no_change"] = vp.progressive.starts

    moved = camera_view(dg, offset=(0.6, 0.0, 0.0))  # 0.6 to the right
    E.view_draw(eng, moved, dg)
    res["starts_view"] = vp.progressive.starts
    E.view_draw(eng, moved, dg)
    res["starts_same_view"] = vp.progressive.starts
    draw_until_converged(eng, moved, dg)
    res["samples_moved"] = save(eng, "moved")
    draw_until_converged(eng, ctx, dg)  # back in camera view
    res["loads_views"] = vp.progressive.loads  # the view changes built nothing
    scene.nimbus.seed += 1  # a sampling setting: a view of the built scene too
    E.view_update(eng, ctx, dg)
    res["starts_seed"], res["loads_seed"] = vp.progressive.starts, vp.progressive.loads
    draw_until_converged(eng, ctx, dg)
    node = bpy.data.objects["Cloud"].active_material.node_tree.nodes["Principled Volume"]
    node.inputs["Density"].default_value = 0.5  # was 6
    dg = bpy.context.evaluated_depsgraph_get()
    E.view_update(eng, ctx, dg)
    res["starts_edit"] = vp.progressive.starts
    draw_until_converged(eng, ctx, dg)
    res["samples_edit"] = save(eng, "density")
    desc, _ = export_scene(dg, nimbus_engine.render_settings(scene))
    json.dump(desc, open(OUT + "/density.json", "w"))

    E.view_draw(eng, moved, dg)  # running again when the engine goes
    while vp.progressive.loading:  # the scene loads on the core's thread
        vp.progressive.update(0.05)
    native = weakref.ref(vp.progressive.native)
    E.__del__(eng)  # Blender frees the engine when the view leaves Rendered shading
    gc.collect()
    res["freed"] = native() is None and vp.progressive.image()[0] is None and vp.drawer.freed

    scene.camera = None  # the viewport needs no scene camera
    dg = bpy.context.evaluated_depsgraph_get()
    eng2 = make_engine()
    E.view_update(eng2, ctx, dg)
    res["no_camera_error"] = eng2._viewport.export_error
    draw_until_converged(eng2, ctx, dg)
    res["samples_no_camera"] = save(eng2, "no_camera")
    E.__del__(eng2)
    result(**res)
"""


def test_engine_view_update_and_view_draw(core, tmp_path, grey_desc):
    r = run_bpy_json(bpy_script(ENGINE_SCRIPT.format(blend=str(SCENES / "grey_small.blend"), out=str(tmp_path))))
    assert r["starts_before_draw"] == 0 and r["starts_1"] == 1
    assert r["released_at_target"] and r["samples"] >= 48 and "48/48" in r["status"], r
    assert r["starts_no_change"] == 1, "an update that changes nothing must not restart"
    assert r["starts_view"] == 2 and r["starts_same_view"] == 2 and r["starts_edit"] == 5
    assert r["loads_views"] == 1 and r["starts_seed"] == 4 and r["loads_seed"] == 1, r
    assert r["freed"], "freeing the engine must free the native session"
    assert r["no_camera_error"] is None

    # In camera view the viewport shows what the final render shows.
    grey = Reference(core, grey_desc)
    assert 0.5 < grey.ratio(np.load(tmp_path / "camera_view.npy"), r["samples"]) < 2.0
    thin_desc = json.load(open(tmp_path / "density.json"))
    thin_desc["settings"]["threads"] = 2
    thin = Reference(core, thin_desc)
    density = np.load(tmp_path / "density.npy")
    assert 0.5 < thin.ratio(density, r["samples_edit"]) < 2.0
    assert grey.ratio(density, r["samples_edit"], block=4) > 5
    moved_desc = copy.deepcopy(grey_desc)
    m = np.array(moved_desc["camera"]["matrix"], float)
    m[:3, 3] += 0.6 * m[:3, 0]
    moved_desc["camera"]["matrix"] = m.tolist()
    moved = np.load(tmp_path / "moved.npy")
    assert 0.5 < Reference(core, moved_desc).ratio(moved, r["samples_moved"]) < 2.0
    assert grey.ratio(moved, r["samples_moved"], block=4) > 5
    assert 0.5 < thin.ratio(np.load(tmp_path / "no_camera.npy"), r["samples_no_camera"]) < 2.0


def test_material_previews_fall_back_cleanly():
    """Nimbus does not render preview thumbnails (bl_use_preview is False): Blender
    skips the preview render for it, so nothing is rendered and nothing fails."""
    r = run_bpy_json(bpy_script(f"""
        E = nimbus_engine.NimbusRenderEngine
        calls = []
        orig = E.render
        def render(self, depsgraph):
            calls.append(self.is_preview)
            return orig(self, depsgraph)
        E.render = render
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        bpy.context.scene.render.engine = "NIMBUS"
        mat = bpy.data.objects["Cloud"].active_material
        with bpy.context.temp_override(id=mat):
            op = bpy.ops.ed.lib_id_generate_preview()
        result(op=list(op), calls=calls, use_preview=E.bl_use_preview,
               pixels=float(sum(mat.preview.image_pixels_float[:])))
    """))
    assert r["op"] == ["FINISHED"] and r["use_preview"] is False
    assert r["calls"] == [] and r["pixels"] == 0.0
