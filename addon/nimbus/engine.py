"""The Nimbus render engine: export, run the native session, stream tiles."""
import time

import bpy
import numpy as np

from . import core
from .export import ExportError, export_scene, render_resolution

# Light passes under Cycles' names (so compositor set-ups carry over), with the core's pass keys.
LIGHT_PASSES = (("VolumeDir", "volume_direct"), ("VolumeInd", "volume_indirect"), ("Emit", "emission"))

# What the last final render did, for the command line and tests (one render at a time in a process).
LAST_RENDER = {}


def render_settings(scene):
    s = scene.nimbus
    r = scene.render
    threads = r.threads if r.threads_mode == "FIXED" else 0
    return {
        "spp": s.samples,
        "time_limit": s.time_limit,
        "max_bounces": s.max_bounces,
        "seed": s.seed,
        "method": s.method,
        "spectral_scheme": s.spectral_scheme,
        "shadow": s.shadow,
        "octree_depth": s.octree_depth,
        "octree_visit_cost": s.octree_visit_cost,
        "majorant_scale": s.majorant_scale,
        "step": s.step,
        "threads": threads,
        "tile_size": s.tile_size,
    }


class NimbusRenderEngine(bpy.types.RenderEngine):
    bl_idname = "NIMBUS"
    bl_label = "Nimbus"
    bl_use_preview = False
    bl_use_shading_nodes_custom = False  # keep Blender's shader nodes, which we read
    bl_use_postprocess = True

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.session = None

    def __del__(self):
        session = getattr(self, "session", None)
        if session is not None:
            session.cancel()
        viewport = getattr(self, "_viewport", None)
        if viewport is not None:  # leaving Rendered shading: stop the render, free its memory
            viewport.free()

    # ------------------------------------------------------------------ helpers
    def _write_rect(self, x, y, pixels, height, lookups=None, light=None):
        """pixels: h x w x 4 rows top-down at (x, y) from the top; Blender counts rows bottom-up.
        lookups: h x w density lookups per pixel for the Lookups pass; light: {pass name: h x w x 4}."""
        h, w = pixels.shape[:2]
        result = self.begin_result(x, height - y - h, w, h)
        passes = result.layers[0].passes
        rect = np.ascontiguousarray(pixels[::-1], dtype=np.float32)
        passes["Combined"].rect.foreach_set(rect.ravel())
        if lookups is not None and "Lookups" in passes:
            passes["Lookups"].rect.foreach_set(np.ascontiguousarray(lookups[::-1], dtype=np.float32).ravel())
        for name, px in (light or {}).items():
            if name in passes:
                passes[name].rect.foreach_set(np.ascontiguousarray(px[::-1, :, :3], dtype=np.float32).ravel())
        self.end_result(result)
        self._wrote_result = True

    def _report(self, severity, msg):
        """The one place messages reach the user: Blender's report (status bar,
        Info editor) and the console, for headless renders."""
        if severity == "ERROR":
            # An ERROR report makes Blender drop the image (write_still saves nothing);
            # error_set shows the error in the render window and keeps the image.
            self.error_set(f"Nimbus: {msg}")
            self.report({"WARNING"}, f"Nimbus error: {msg}")
        else:
            self.report({severity}, f"Nimbus: {msg}")
        print(f"Nimbus {severity.lower()}: {msg}", flush=True)
        LAST_RENDER.setdefault("errors" if severity == "ERROR" else "warnings", []).append(msg)

    def _user_cancelled(self):
        """Blender's test_break (Esc in the UI, or the job being stopped); a
        separate method so headless tests can stand in for the user."""
        return self.test_break()

    def _fail(self, msg, width, height):
        """Report an error and still write a result (Blender 5.0.1 crashes writing an EXR without one)."""
        self._report("ERROR", msg)
        LAST_RENDER.update(error=msg)
        if not getattr(self, "_wrote_result", False):
            self._write_rect(0, 0, np.zeros((height, width, 4), np.float32), height)

    # ------------------------------------------------------------------ render
    def render(self, depsgraph):
        self._wrote_result = False
        try:
            self._render(depsgraph)
        except Exception as e:  # never leave Blender without a result: it crashes writing the file
            import traceback
            traceback.print_exc()
            if self.session is not None:
                self.session.cancel()
                self.session = None
            width, height = render_resolution(depsgraph.scene)
            self._fail(f"internal error: {type(e).__name__}: {e}", width, height)

    def _render(self, depsgraph):
        scene = depsgraph.scene
        width, height = render_resolution(scene)
        LAST_RENDER.clear()
        LAST_RENDER.update(method=scene.nimbus.method, error=None, warnings=[], errors=[])
        if self.is_preview:
            self._write_rect(0, 0, np.zeros((height, width, 4), np.float32), height)
            return
        try:
            desc, messages = export_scene(depsgraph, render_settings(scene))
        except ExportError as e:
            self._fail(str(e), width, height)
            return
        for severity, msg in messages:
            self._report(severity, msg)

        self.update_stats("Nimbus", "Loading volumes")
        self.add_pass("Lookups", 1, "X")
        for name, _ in LIGHT_PASSES:
            self.add_pass(name, 3, "RGB")
        try:
            session = core.Session(desc)
        except (RuntimeError, ValueError, TypeError) as e:
            self._fail(str(e), width, height)
            return
        for msg in session.warnings:
            self._report("WARNING", msg)
        plan = session.plan
        for model in plan["volumes"]:
            print(f"Nimbus: {model}; shadow rays: {plan['shadow']}", flush=True)

        self.session = session
        t0 = time.perf_counter()
        session.start()
        streamed = 0
        while True:
            done = session.done  # read first: every tile finished before `done` is then drained below
            tiles = session.poll(0.0 if done else 0.1)
            if tiles:
                lookups = session.lookups_image()
            for (x, y, w, h) in tiles:
                self._write_rect(x, y, session.read(x, y, w, h), height, lookups[y:y + h, x:x + w],
                                 {name: session.read(x, y, w, h, key) for name, key in LIGHT_PASSES})
                streamed += 1
            if tiles or done:
                st = session.stats()
                self.update_progress(session.progress)
                self.update_stats("Nimbus", f"{session.method} ({plan['shadow']} shadows) | "
                                  f"Samples {session.samples} | Tiles {streamed} | Lookups {st['lookups']:,}")
            if done:
                break
            if self._user_cancelled():
                session.cancel()
                break
        session.wait()
        seconds = time.perf_counter() - t0
        # A progressive render may have refined tiles after they were streamed, and a cancelled
        # one must still hand Blender a result (Blender 5.0.1 crashes writing an EXR without one).
        if scene.nimbus.time_limit > 0 or streamed == 0:
            self._write_rect(0, 0, session.image(), height, session.lookups_image(),
                             {name: session.image(key) for name, key in LIGHT_PASSES})
        st = session.stats()
        st["render_seconds"] = seconds
        st["build_seconds"] = plan["build_seconds"]
        LAST_RENDER.update(seconds=seconds, spp=session.samples, lookups=st["lookups"], method=session.method,
                           stats=st, plan=plan, cancelled=session.cancelled, tiles_streamed=streamed,
                           threads=session.threads)
        self.session = None

    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        self.register_pass(scene, renderlayer, "Lookups", 1, "X", "VALUE")
        for name, _ in LIGHT_PASSES:
            self.register_pass(scene, renderlayer, name, 3, "RGB", "COLOR")

    # ------------------------------------------------------------------ viewport
    def view_update(self, context, depsgraph):
        """Rendered viewport shading: re-export after an edit and restart the progressive
        render if the export changed (view_draw follows the view and the region size)."""
        from . import viewport
        if getattr(self, "_viewport", None) is None:
            self._viewport = viewport.ViewportRender()
        scene = depsgraph.scene
        settings = render_settings(scene)
        settings["spp"] = viewport.viewport_samples(scene.nimbus)
        self._viewport.update_scene(depsgraph, settings)

    def view_draw(self, context, depsgraph):
        """Draw the latest progressive image into the 3D view; redraw until it converged."""
        vp = getattr(self, "_viewport", None)
        if vp is None:
            return
        try:
            vp.draw(self, context, depsgraph)
        except Exception as e:  # stop, rather than fail again on every redraw
            import traceback
            traceback.print_exc()
            vp.free()
            self.update_stats("Nimbus", f"Error: {type(e).__name__}: {e}")


def register():
    bpy.utils.register_class(NimbusRenderEngine)


def unregister():
    bpy.utils.unregister_class(NimbusRenderEngine)
