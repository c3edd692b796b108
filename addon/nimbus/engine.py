"""The Nimbus render engine: export, run the native session, stream tiles."""
import time

import bpy
import numpy as np

from . import core
from .export import ExportError, export_scene, render_resolution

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

    # ------------------------------------------------------------------ helpers
    def _write_rect(self, x, y, pixels, height):
        """pixels: h x w x 4 rows top-down at (x, y) from the top; Blender counts rows bottom-up."""
        h, w = pixels.shape[:2]
        result = self.begin_result(x, height - y - h, w, h)
        rect = np.ascontiguousarray(pixels[::-1], dtype=np.float32)
        result.layers[0].passes["Combined"].rect.foreach_set(rect.ravel())
        self.end_result(result)

    def _fail(self, msg, width, height):
        """Report an error and still write a result (Blender 5.0.1 crashes writing an EXR without one)."""
        self.report({"ERROR"}, f"Nimbus: {msg}")
        print(f"Nimbus error: {msg}", flush=True)
        LAST_RENDER.update(error=msg)
        self._write_rect(0, 0, np.zeros((height, width, 4), np.float32), height)

    # ------------------------------------------------------------------ render
    def render(self, depsgraph):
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
            self.report({severity}, f"Nimbus: {msg}")
            print(f"Nimbus {severity.lower()}: {msg}", flush=True)
            LAST_RENDER["errors" if severity == "ERROR" else "warnings"].append(msg)

        self.update_stats("Nimbus", "Loading volumes")
        try:
            session = core.Session(desc)
        except (RuntimeError, ValueError, TypeError) as e:
            self._fail(str(e), width, height)
            return
        for msg in session.warnings:
            self.report({"WARNING"}, f"Nimbus: {msg}")
            LAST_RENDER["warnings"].append(msg)

        self.session = session
        t0 = time.perf_counter()
        session.start()
        streamed = 0
        while True:
            tiles = session.poll(0.1)
            for (x, y, w, h) in tiles:
                self._write_rect(x, y, session.read(x, y, w, h), height)
                streamed += 1
            done = session.done
            if tiles or done:
                st = session.stats()
                self.update_progress(session.progress)
                self.update_stats("Nimbus", f"Method {session.method} | Samples {session.samples} | "
                                  f"Tiles {streamed} | Lookups {st['lookups']:,}")
            if done:
                break
            if self.test_break():
                session.cancel()
                break
        session.wait()
        seconds = time.perf_counter() - t0
        # A progressive render may have refined tiles after they were streamed: write the final image.
        if scene.nimbus.time_limit > 0 and not session.cancelled:
            self._write_rect(0, 0, session.image(), height)
        st = session.stats()
        LAST_RENDER.update(seconds=seconds, spp=session.samples, lookups=st["lookups"], method=session.method,
                           stats=st, cancelled=session.cancelled, tiles_streamed=streamed,
                           threads=session.threads)
        self.session = None


def register():
    bpy.utils.register_class(NimbusRenderEngine)


def unregister():
    bpy.utils.unregister_class(NimbusRenderEngine)
