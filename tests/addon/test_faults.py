"""Faults in the engine and the export (issue 9), at the level of scene -> image and messages:
nothing takes Blender down, one bad volume does not blank the frame, messages name the thing
and the reason once. Each test runs Blender in its own process."""
import json
import os
import resource
import subprocess
import sys
import textwrap

import numpy as np
from conftest import ADDON, ROOT, SCENES, bpy_script, read_exr, run_bpy_json

MEMORY_CAP = 8 << 30  # see test_cli_faults: a regression fails with MemoryError, not by filling the machine

SETUP = """
    import os
    import numpy as np
    from nimbus import core
    E = nimbus_engine.NimbusRenderEngine
    bpy.ops.wm.open_mainfile(filepath={blend!r})
    scene = bpy.context.scene
    scene.render.engine = "NIMBUS"
    scene.nimbus.samples = {samples}
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = {out!r}
    reports, stats, progress = [], [], []
    orig_report = E._report
    def report(self, severity, msg):
        reports.append((severity, msg))
        return orig_report(self, severity, msg)
    E._report = report
    def render():
        try:
            bpy.ops.render.render(write_still=True)
            return None
        except RuntimeError as e:  # an ERROR report makes the operator raise
            return str(e)
    def write_vdb(path, grids):
        m = np.eye(4) * 0.1
        m[3, 3] = 1
        core.native.write_vdb(path, grids, m.tolist())
"""


def script(tmp_path, body, samples=2, blend="grey_small.blend"):
    out = str(tmp_path / "f.exr")
    return bpy_script(SETUP.format(blend=str(SCENES / blend), out=out, samples=samples)) + textwrap.dedent(body)


def errors_of(r):
    return [m for k, m in r["reports"] if k == "ERROR"]


def test_keyboard_interrupt_in_render_cancels_and_keeps_blender_running(tmp_path):
    """Ctrl-C in a script's render (no handler turns it into a cancel): KeyboardInterrupt arrives in
    the render loop. Blender crashed when it escaped engine.render; now the session is cancelled and
    the image so far is written."""
    r = run_bpy_json(script(tmp_path, """
        polls = []
        def user_cancelled(self):
            polls.append(1)
            if len(polls) == 3:
                raise KeyboardInterrupt
            return False
        E._user_cancelled = user_cancelled
        scene.nimbus.samples = 1 << 22
        raised = render()
        result(raised=raised, reports=reports, info={k: v for k, v in nimbus_engine.LAST_RENDER.items()
                                                     if k in ("interrupted", "cancelled")})
    """))
    assert r["raised"] is None and r["info"] == {"interrupted": True, "cancelled": True}, r
    assert any("interrupted" in m for k, m in r["reports"] if k == "WARNING"), r
    img = read_exr(tmp_path / "f.exr")
    assert img.shape == (36, 48, 3) and np.isfinite(img).all()


def test_oversized_resolution_in_a_blend_is_an_error_not_a_crash(tmp_path):
    """65536 x 65536 set in the file: the core refuses it, and the error path allocated a full-size
    black image (MemoryError) and Blender crashed. Now: one clear error, and no image."""
    code = script(tmp_path, """
        scene.render.resolution_x = scene.render.resolution_y = 65536
        scene.render.resolution_percentage = 100
        raised = render()
        result(raised=raised, errors=nimbus_engine.LAST_RENDER.get("errors"),
               exists=os.path.exists(scene.render.filepath))
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ADDON), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env=env, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP,) * 2))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    r = json.loads(lines[-1][7:])
    assert r["errors"] and all("65536x65536" in e and "400,000,000" in e for e in r["errors"]), r
    assert len(r["errors"]) == 1 and r["raised"] and "65536x65536" in r["raised"]
    assert not r["exists"]  # Blender dropped the image rather than allocate one that size
    assert "MemoryError" not in proc.stdout + proc.stderr


def test_vector_grid_as_density_is_one_error_and_the_world_renders(tmp_path):
    vdb = tmp_path / "vec.vdb"
    r = run_bpy_json(script(tmp_path, f"""
        write_vdb({str(vdb)!r}, {{"density": np.ones((8, 8, 8, 3), np.float32)}})
        bpy.data.volumes["Cloud"].filepath = {str(vdb)!r}
        raised = render()
        result(raised=raised, reports=reports)
    """))
    msgs = [m for _, m in r["reports"]]
    errors = errors_of(r)
    assert len(errors) == 1 and "'Cloud'" in errors[0] and "'density'" in errors[0] and "vec3s" in errors[0], r
    assert not any("reads as 1" in m or "no visible volume" in m for m in msgs), msgs
    img = read_exr(tmp_path / "f.exr")  # the world, as with a missing file
    assert np.isfinite(img).all() and img.mean() > 0


def test_a_directory_named_like_a_vdb_is_called_a_directory(tmp_path):
    d = tmp_path / "x.vdb"
    d.mkdir()
    r = run_bpy_json(script(tmp_path, f"""
        bpy.data.volumes["Cloud"].filepath = {str(d)!r}
        raised = render()
        result(raised=raised, reports=reports)
    """))
    errors = errors_of(r)
    assert len(errors) == 1 and "is a directory" in errors[0] and "not found" not in errors[0], r
    assert read_exr(tmp_path / "f.exr").mean() > 0


def test_messages_name_only_the_grids_the_material_reads(tmp_path):
    """The Principled Volume requests 'temperature' (its Temperature Attribute) but reads it only
    with blackbody emission on; a file without 'density' must not be reported as missing it."""
    vdb = tmp_path / "heat.vdb"
    r = run_bpy_json(script(tmp_path, f"""
        write_vdb({str(vdb)!r}, {{"heat": np.ones((8, 8, 8), np.float32)}})
        bpy.data.volumes["Cloud"].filepath = {str(vdb)!r}
        node = bpy.data.materials["CloudMaterial"].node_tree.nodes["Principled Volume"]
        assert node.inputs["Temperature Attribute"].default_value == "temperature"
        assert node.inputs["Blackbody Intensity"].default_value == 0.0
        raised = render()
        first = list(reports)
        reports.clear()
        node.inputs["Blackbody Intensity"].default_value = 1.0
        render()
        result(first=first, blackbody=reports)
    """))
    errors = [m for k, m in r["first"] if k == "ERROR"]
    assert len(errors) == 1 and "'density'" in errors[0] and "heat" in errors[0], r
    assert "temperature" not in errors[0], errors
    with_blackbody = [m for k, m in r["blackbody"] if k == "ERROR"]
    assert len(with_blackbody) == 1 and "'temperature'" in with_blackbody[0], r  # now the material reads it


def test_volume_errors_of_the_core_are_reported_once_without_blanking(tmp_path):
    """The core reports a dropped volume in `errors` (and renders the rest); the engine reports
    each one as an error, keeps the image and still renders the frame."""
    r = run_bpy_json(script(tmp_path, """
        real = core.load_scene
        class WithErrors:
            def __init__(self, session):
                self._s = session
                self.errors = ["volume 'Other': dropped for the test"]
            def __getattr__(self, name):
                return getattr(self._s, name)
        nimbus_engine.core.load_scene = lambda *a, **k: WithErrors(real(*a, **k))
        raised = render()
        result(raised=raised, reports=reports, errors=nimbus_engine.LAST_RENDER["errors"])
    """))
    assert r["raised"] is None and r["errors"] == ["volume 'Other': dropped for the test"], r
    assert errors_of(r) == r["errors"]
    img = read_exr(tmp_path / "f.exr")
    assert np.isfinite(img).all() and img.mean() > 0.05  # the cloud rendered (not an empty, alpha-0 frame)


FAKE_LOADER = """
    class FakeLoader:  # the core's SceneLoader: loads in steps, cancellable
        made = []
        def __init__(self, desc):
            self.desc, self.steps, self.cancelled, self.waits = desc, 0, False, 0
            FakeLoader.made.append(self)
        @property
        def done(self):
            return self.cancelled or self.steps >= FINISH
        @property
        def progress(self):
            return self.steps / FINISH
        @property
        def stage(self):
            return f"loading 'density' ({self.steps})"
        def cancel(self):
            self.cancelled = True
        def wait(self, timeout_s):
            self.waits += 1
            ON_WAIT(self)
            if not self.done:
                self.steps += 1
            return self.done
        def scene(self):
            if self.cancelled:
                raise core.Cancelled("cancelled")
            return self.desc
    core.SceneLoader = FakeLoader
    orig_show_loading = E._show_loading  # update_stats and update_progress, which Python cannot wrap
    def show_loading(self, fraction, stage):
        stats.append(f"Loading | {stage}")
        progress.append(fraction)
        return orig_show_loading(self, fraction, stage)
    E._show_loading = show_loading
"""


def test_loading_shows_its_stage_and_progress(tmp_path):
    r = run_bpy_json(script(tmp_path, textwrap.dedent(FAKE_LOADER) + textwrap.dedent("""
        FINISH = 4
        ON_WAIT = lambda loader: None
        raised = render()
        result(raised=raised, stats=stats, progress=progress, spp=nimbus_engine.LAST_RENDER.get("spp"))
    """)))
    loading = [s for s in r["stats"] if s.startswith("Loading")]
    for k in (1, 2, 3):
        assert f"Loading | loading 'density' ({k})" in loading, r["stats"]
    assert r["progress"][:3] == [0.25, 0.5, 0.75], r["progress"]
    assert r["raised"] is None and r["spp"] == 2


def test_cancel_and_ctrl_c_stop_the_loading(tmp_path):
    """A load that would never finish: Esc (test_break) and Ctrl-C on the command line (the
    INTERRUPT flag its handler sets) both cancel it at the next poll, and a result is written."""
    r = run_bpy_json(script(tmp_path, textwrap.dedent(FAKE_LOADER) + textwrap.dedent("""
        FINISH = 1000  # a guard: the render would end after 1000 polls
        out = {}
        for how in ("esc", "ctrl-c"):
            FakeLoader.made.clear()
            nimbus_engine.INTERRUPT.clear()
            esc = []
            def on_wait(loader, how=how):
                if loader.waits == 3:
                    if how == "esc":
                        esc.append(1)
                    else:
                        nimbus_engine.INTERRUPT.set()
            ON_WAIT = on_wait
            E._user_cancelled = lambda self: bool(esc) or nimbus_engine.INTERRUPT.is_set()
            raised = render()
            loader = FakeLoader.made[-1]
            out[how] = dict(raised=raised, cancelled=loader.cancelled, waits=loader.waits,
                            info={k: nimbus_engine.LAST_RENDER.get(k) for k in ("cancelled", "interrupted")},
                            exists=os.path.exists(scene.render.filepath))
            os.remove(scene.render.filepath)
        nimbus_engine.INTERRUPT.clear()
        result(**out)
    """)))
    for how in ("esc", "ctrl-c"):
        o = r[how]
        assert o["raised"] is None and o["cancelled"] and o["exists"], (how, o)
        assert o["waits"] <= 5, (how, o)  # cancelled at the poll after the request, not at the end
        assert o["info"] == {"cancelled": True, "interrupted": how == "ctrl-c"}, (how, o)


def test_viewport_callbacks_never_raise_into_blender(tmp_path):
    """view_update and view_draw: an exception, Ctrl-C's KeyboardInterrupt included, stops the
    viewport render with a message in the status text instead of escaping into Blender."""
    r = run_bpy_json(script(tmp_path, """
        import types
        from nimbus import viewport
        out = {}
        for exc in (KeyboardInterrupt, ValueError):
            for where in ("update", "draw"):
                # The engine's own methods on a plain object (Blender makes RenderEngines itself).
                Eng = type("Eng", (), {k: v for k, v in E.__dict__.items() if callable(v) and k[:2] != "__"})
                eng = Eng()
                eng.stats, eng.freed = [], []
                eng.update_stats = lambda a, b, eng=eng: eng.stats.append(b)
                vp = viewport.ViewportRender()
                def boom(*a, exc=exc, **k):
                    raise exc("simulated")
                vp.free = lambda eng=eng: eng.freed.append(1)
                if where == "update":
                    vp.update_scene = boom
                else:
                    vp.draw = boom
                eng._viewport = vp
                dg = bpy.context.evaluated_depsgraph_get()
                try:
                    (eng.view_update if where == "update" else eng.view_draw)(bpy.context, dg)
                    raised = None
                except BaseException as e:
                    raised = type(e).__name__
                out[f"{exc.__name__} {where}"] = dict(raised=raised, stats=eng.stats, freed=bool(eng.freed))
        result(**out)
    """))
    for key, o in r.items():
        assert o["raised"] is None and o["freed"], (key, o)
        word = "interrupted" if key.startswith("KeyboardInterrupt") else "ValueError: simulated"
        assert any(word in s for s in o["stats"]), (key, o)


def test_viewport_loads_in_the_background_and_cancels_a_superseded_load():
    """The viewport's session starts once the core's loader is done; until then the status shows
    the stage, and an edit (restart) or stop cancels the load in flight. Plain Python, stand-ins."""
    from nimbus import viewport

    class Loader:
        made = []

        def __init__(self, desc):
            if desc.get("fail"):
                raise ValueError("bad scene")
            self.desc, self.done, self.cancelled = desc, False, False
            self.progress, self.stage = 0.5, "loading 'density'"
            Loader.made.append(self)

        def cancel(self):
            self.cancelled = self.done = True

        def wait(self, timeout_s):
            return self.done

        def scene(self):
            return self.desc

    class Session:
        def __init__(self, desc):
            self.desc, self.started, self.samples, self.done = desc, False, 0, False

        def start(self):
            self.started = True

        def poll(self, timeout):
            return []

        def cancel(self):
            pass

        def wait(self):
            pass

    ps = viewport.ProgressiveSession(factory=Session, loader=Loader)
    desc = {"resolution": (16, 8), "settings": {"spp": 4}}
    assert ps.start(desc) and ps.running and ps.native is None and ps.needs_redraw
    assert "Loading | loading 'density' (50%)" == ps.status()
    assert not ps.update() and ps.native is None  # still loading
    first = Loader.made[-1]
    assert ps.restart(dict(desc, level=2)) and first.cancelled  # the superseded load is cancelled
    second = Loader.made[-1]
    second.done = True
    ps.update()
    assert ps.native is not None and ps.native.started and ps.native.desc["level"] == 2
    assert ps.starts == 2 and "Sample 0/4" in ps.status()
    assert not ps.restart(dict(desc, fail=True)) and ps.error == "bad scene" and not ps.running
    assert ps.start(desc)
    third = Loader.made[-1]
    ps.stop()
    assert third.cancelled and not ps.running


def test_mesh_domains_in_the_engine(tmp_path):
    """A cube with a volume material renders (and says that its surface shader is not rendered);
    a plain surface mesh is not a volume; an empty mesh with a volume material says so."""
    r = run_bpy_json(script(tmp_path, """
        for ob in list(bpy.data.objects):
            if ob.type == "VOLUME":
                bpy.data.objects.remove(ob)
        bpy.ops.mesh.primitive_cube_add(size=1.0)
        fog = bpy.context.object
        fog.name = "Fog"
        mat = bpy.data.materials.new("FogMat")
        tree = mat.node_tree
        out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        pv = tree.nodes.new("ShaderNodeVolumePrincipled")
        pv.inputs["Density"].default_value = 2.0
        tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])  # the surface (Principled BSDF) stays
        fog.data.materials.append(mat)
        bpy.ops.mesh.primitive_plane_add(size=4.0, location=(0, 0, -1))  # a surface mesh only
        empty = bpy.data.objects.new("Hollow", bpy.data.meshes.new("Hollow"))
        bpy.context.scene.collection.objects.link(empty)
        empty.data.materials.append(mat)
        raised = render()
        result(raised=raised, reports=reports)
    """))
    msgs = [m for _, m in r["reports"]]
    assert not r["raised"] and not errors_of(r), r
    assert any("'FogMat'" in m and "'Fog'" in m and "surface shader" in m for m in msgs), msgs
    assert any("'Hollow'" in m and "no faces" in m for m in msgs), msgs
    assert not any("no visible volume" in m or "'Plane'" in m for m in msgs), msgs
    img = read_exr(tmp_path / "f.exr")
    assert np.isfinite(img).all()
    # The fog cube stands out against the world (the centre differs from the corner).
    h, w = img.shape[:2]
    assert np.abs(img[h // 2, w // 2, :3] - img[0, 0, :3]).max() > 0.02, (img[h // 2, w // 2], img[0, 0])


def test_procedural_density_in_the_engine(tmp_path):
    """A Noise Texture into Density is sampled with Blender's nodes, and the engine reports the
    lattice and its error; a texture Nimbus cannot sample (White Noise: no two neighbours
    agree) is named, and the input keeps its unconnected value."""
    body = """
        from nimbus.export import procedural
        procedural.DISK_CACHE = {cache!r}
        if {again}:  # a second process asking the same: served from the disk cache, no sampler runs
            import subprocess
            def refuse(*args, **kwargs):
                raise AssertionError("the field was sampled again")
            subprocess.run = refuse
        for ob in list(bpy.data.objects):
            if ob.type == "VOLUME":
                bpy.data.objects.remove(ob)
        for name, tex, x in (("Noisy", "ShaderNodeTexNoise", -0.7), ("Speckled", "ShaderNodeTexWhiteNoise", 0.7)):
            bpy.ops.mesh.primitive_cube_add(size=1.0, location=(x, 0, 0))
            ob = bpy.context.object
            ob.name = name
            mat = bpy.data.materials.new(name + "Mat")
            tree = mat.node_tree
            tree.nodes.clear()
            out = tree.nodes.new("ShaderNodeOutputMaterial")
            pv = tree.nodes.new("ShaderNodeVolumePrincipled")
            tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
            t = tree.nodes.new(tex)
            tree.links.new(t.outputs[0], pv.inputs["Density"])
            ob.data.materials.append(mat)
        raised = render()
        result(raised=raised, reports=reports)
    """
    cache = str(tmp_path / "field_cache")
    images = []
    for again in (False, True):
        r = run_bpy_json(script(tmp_path, body.format(cache=cache, again=again)))
        assert not r["raised"] and not errors_of(r), r
        infos = [m for sev, m in r["reports"] if sev == "INFO"]
        warns = [m for sev, m in r["reports"] if sev == "WARNING"]
        assert any("'Noisy'" in m and "sampled with Blender's nodes at" in m and "interpolation error" in m
                   for m in infos), r["reports"]
        assert any("'SpeckledMat'" in m and "White Noise Texture" in m and "unconnected value" in m
                   for m in warns), warns
        images.append(read_exr(tmp_path / "f.exr"))
        assert np.isfinite(images[-1]).all()
    np.testing.assert_array_equal(images[0], images[1])  # the same field, the same seed: the same image


def test_world_volume_in_the_engine(tmp_path):
    """A World Volume alone is a volume (no 'no visible volume' message), and a point light in
    it renders."""
    r = run_bpy_json(script(tmp_path, """
        for ob in list(bpy.data.objects):
            if ob.type == "VOLUME":
                bpy.data.objects.remove(ob)
        world = bpy.context.scene.world
        tree = world.node_tree
        out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputWorld")
        pv = tree.nodes.new("ShaderNodeVolumePrincipled")
        pv.inputs["Density"].default_value = 0.2
        tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
        lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
        lamp.data.energy = 200.0
        bpy.context.scene.collection.objects.link(lamp)
        raised = render()
        result(raised=raised, reports=reports)
    """))
    msgs = [m for _, m in r["reports"]]
    assert not r["raised"] and not errors_of(r), r
    assert not any("no visible volume" in m for m in msgs), msgs
    img = read_exr(tmp_path / "f.exr")
    assert np.isfinite(img).all() and img[..., :3].max() > 0.01
