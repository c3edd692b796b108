"""The Nimbus render engine: export, run the native session, stream tiles."""
import contextlib
import sys
import threading
import time

import bpy
import numpy as np

from . import core
from . import cryptomatte
from .export import ExportError, export_scene, render_resolution

# Light passes under Cycles' names (so compositor set-ups carry over), with the core's pass keys.
LIGHT_PASSES = (("VolumeDir", "volume_direct"), ("VolumeInd", "volume_indirect"), ("Emit", "emission"))
# Cycles' denoising data (Denoising Data on; the compositor's Denoise node reads them).
DENOISING_PASSES = (("Denoising Albedo", "denoising_albedo"), ("Denoising Normal", "denoising_normal"))


def wants_denoising_passes(s):
    """The core keeps the denoising features: they are stored, or the denoiser reads them."""
    return s.denoising_store_passes or (s.use_denoising and s.denoising_input_passes != "RGB")

# Set by the command line's Ctrl-C (SIGINT) handler: the render in progress stops as if cancelled.
INTERRUPT = threading.Event()

# Whole-frame results are written in strips of at most this many pixels.
STRIP_PIXELS = 1 << 20

# What the last final render did, for the command line and tests (one render at a time in a process).
LAST_RENDER = {}


def volume_material_name(object_name):
    """The name of the material a volume object renders with (Cryptomatte's material mattes)."""
    from .export.materials import _material
    from .export.meshes import volume_material
    ob = bpy.data.objects.get(object_name)
    if ob is None:
        return ""
    mat = _material(ob) if ob.type == "VOLUME" else volume_material(ob)
    return mat.name if mat is not None else ""


def mist_settings(scene, view_layer):
    """The Mist pass (View Layer > Passes > Mist) with the World's Mist Pass settings."""
    if not getattr(view_layer, "use_pass_mist", False):
        return {}
    mist = scene.world.mist_settings if scene.world is not None else None
    if mist is None:
        return {"mist_pass": True}
    return {"mist_pass": True, "mist_start": max(float(mist.start), 0.0), "mist_depth": max(float(mist.depth), 1e-6),
            "mist_falloff": mist.falloff}


def render_settings(scene):
    s = scene.nimbus
    r = scene.render
    threads = r.threads if r.threads_mode == "FIXED" else 0
    return {
        "spp": s.samples,
        "time_limit": s.time_limit,
        "max_bounces": s.max_bounces,
        "seed": s.seed,
        "sample_offset": s.sample_offset,
        "denoising_passes": wants_denoising_passes(s),
        "film_transparent": bool(r.film_transparent),
        "adaptive_threshold": s.adaptive_threshold if s.use_adaptive_sampling else 0.0,
        "adaptive_min_samples": s.adaptive_min_samples,
        "method": s.method,
        "spectral_scheme": s.spectral_scheme,
        "sampler": s.sampler,
        "scatter": s.scatter,
        "volume_sampling": s.volume_sampling,
        "shadow": s.shadow,
        "octree_depth": s.octree_depth,
        "octree_visit_cost": s.octree_visit_cost,
        "majorant_thinning": s.majorant_thinning,
        "majorant_scale": s.majorant_scale,
        "step": s.step,
        "adjoint_splitting": s.adjoint_splitting,
        "adjoint_window": s.adjoint_window,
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
        self._mattes = None  # cryptomatte.Mattes of the final render, when the view layer asks for them

    def __del__(self):
        session = getattr(self, "session", None)
        if session is not None:
            session.cancel()
        viewport = getattr(self, "_viewport", None)
        if viewport is not None:  # leaving Rendered shading: stop the render, free its memory
            viewport.free()

    # ------------------------------------------------------------------ helpers
    def _write_rect(self, x, y, pixels, height, lookups=None, light=None, samples=None):
        """pixels: h x w x 4 rows top-down at (x, y) from the top; Blender counts rows bottom-up.
        lookups: h x w density lookups per pixel for the Lookups pass; light: {pass name: h x w x 4};
        samples: h x w finite samples per pixel for the Sample Count pass."""
        h, w = pixels.shape[:2]
        result = self.begin_result(x, height - y - h, w, h)
        passes = result.layers[0].passes
        rect = np.ascontiguousarray(pixels[::-1], dtype=np.float32)
        passes["Combined"].rect.foreach_set(rect.ravel())
        if lookups is not None and "Lookups" in passes:
            passes["Lookups"].rect.foreach_set(np.ascontiguousarray(lookups[::-1], dtype=np.float32).ravel())
        if samples is not None and "Sample Count" in passes:
            passes["Sample Count"].rect.foreach_set(np.ascontiguousarray(samples[::-1], dtype=np.float32).ravel())
        for name, px in (light or {}).items():
            if name in passes:
                n = passes[name].channels
                passes[name].rect.foreach_set(np.ascontiguousarray(px[::-1, :, :n], dtype=np.float32).ravel())
        self.end_result(result)
        self._wrote_result = True

    def _write_strips(self, width, height, read):
        """Write a whole-frame result in strips of at most STRIP_PIXELS pixels, so that no
        full-frame array is made here (a frame too large for memory fails in Blender, not in
        one numpy allocation). read(y, h) -> (pixels, lookups, light, samples) of rows y..y+h."""
        rows = max(1, min(height, STRIP_PIXELS // max(1, width)))
        for y in range(0, height, rows):
            h = min(rows, height - y)
            pixels, lookups, light, samples = read(y, h)
            self._write_rect(0, y, pixels, height, lookups, light, samples)

    def _write_empty(self, width, height):
        """A transparent result (Blender 5.0.1 crashes writing an EXR without one)."""
        rows = max(1, min(height, STRIP_PIXELS // max(1, width)))
        zeros = np.zeros((rows, width, 4), np.float32)
        self._write_strips(width, height, lambda y, h: (zeros[:h], None, None, None))

    def _passes(self, session, x, y, w, h):
        """{Blender pass name: pixels} of the light passes, the denoising data and the mattes the
        session keeps."""
        extra = (DENOISING_PASSES if session.has_denoising_passes else ()) + \
            ((("Mist", "mist"),) if session.has_mist_pass else ())
        out = {name: session.read(x, y, w, h, key) for name, key in LIGHT_PASSES + extra}
        if self._mattes is not None and session.has_cryptomatte:
            out.update(self._mattes.images(session.cryptomatte(x, y, w, h)))
        return out

    def _write_session(self, session, width, height, denoised=None):
        """Everything the session rendered so far, every pass; with `denoised` (H x W x 4) that is
        Combined and the session's own Combined the Noisy Image."""
        lookups, samples = session.lookups_image(), session.samples_image()

        def strip(y, h):
            combined = session.read(0, y, width, h)
            passes = self._passes(session, 0, y, width, h)
            if denoised is not None:
                passes["Noisy Image"], combined = combined, denoised[y:y + h]
            return combined, lookups[y:y + h], passes, samples[y:y + h]
        self._write_strips(width, height, strip)

    def _report(self, severity, msg):
        """The one place messages reach the user: Blender's report (status bar,
        Info editor) and the console, once each (errors on stderr)."""
        if severity == "ERROR":
            # An ERROR report makes Blender drop the image (write_still saves nothing);
            # error_set shows the error in the render window and keeps the image.
            self.error_set(f"Nimbus: {msg}")
        if not bpy.app.background:  # in the background Blender prints every report: it would come twice
            self.report({"WARNING" if severity == "ERROR" else severity},
                        f"Nimbus error: {msg}" if severity == "ERROR" else f"Nimbus: {msg}")
        print(f"Nimbus {severity.lower()}: {msg}", file=sys.stderr if severity == "ERROR" else sys.stdout,
              flush=True)
        LAST_RENDER.setdefault("errors" if severity == "ERROR" else "warnings", []).append(msg)

    def _user_cancelled(self):
        """Blender's test_break (Esc in the UI, or the job being stopped) or Ctrl-C on the
        command line; a separate method so headless tests can stand in for the user."""
        return self.test_break() or INTERRUPT.is_set()

    def _show_loading(self, fraction, stage):
        """While the scene loads: its stage in the status line, the fraction loaded as progress."""
        self.update_progress(fraction)
        self.update_stats("Nimbus", f"Loading | {stage}")

    def _fail(self, msg, width, height):
        """Report an error and still write a result (Blender 5.0.1 crashes writing an EXR without one),
        except for a frame the core cannot render at all: there an ERROR report makes Blender
        drop the image, so it never allocates one that size."""
        LAST_RENDER.update(error=msg)
        if core.resolution_error(width, height) is None and not getattr(self, "_wrote_result", False):
            try:
                self._write_empty(width, height)
            except MemoryError:
                self._wrote_result = False
        if getattr(self, "_wrote_result", False):
            self._report("ERROR", msg)
        else:
            self.report({"ERROR"}, f"Nimbus: {msg}")
            if not bpy.app.background:  # Blender prints it there
                print(f"Nimbus error: {msg}", file=sys.stderr, flush=True)
            LAST_RENDER.setdefault("errors", []).append(msg)

    # ------------------------------------------------------------------ render
    def render(self, depsgraph):
        """Never lets an exception (Ctrl-C's KeyboardInterrupt included) reach Blender: one
        escaping a render callback leaves the job without a result and Blender crashes."""
        self._wrote_result = self._wrote_full = False
        try:
            self._render(depsgraph)
        except KeyboardInterrupt:  # Ctrl-C where no handler turns it into a cancel (a script's render)
            self._stop_after(depsgraph, None)
        except Exception as e:
            import traceback
            traceback.print_exc()
            self._stop_after(depsgraph, f"internal error: {type(e).__name__}: {e}")

    def _stop_after(self, depsgraph, error):
        """After an interrupt (error None) or an internal error: cancel the session, keep what it
        rendered, say what happened. A second Ctrl-C here only skips the image."""
        session, self.session = self.session, None
        try:
            width, height = render_resolution(depsgraph.scene)
            if session is not None:
                session.cancel()
                session.wait()
                LAST_RENDER.update(spp=session.samples, cancelled=True)
                if error is None and not self._wrote_full:
                    try:
                        self._write_session(session, width, height)
                    except Exception:
                        pass  # a broken tile write: the fallback below still writes a result
            if error is None:
                LAST_RENDER.update(interrupted=True, cancelled=True)
                samples = f" after {session.samples} samples per pixel" if session is not None else ""
                self._report("WARNING", f"render interrupted (Ctrl-C){samples}; the image holds what was "
                             "rendered so far")
                if not self._wrote_result:
                    self._write_empty(width, height)
            else:
                self._fail(error, width, height)
        except BaseException as e:  # the last line of defence: Blender must keep running
            print(f"Nimbus error: could not finish the render after a failure ({type(e).__name__}: {e})",
                  file=sys.stderr, flush=True)

    def _render(self, depsgraph):
        scene = depsgraph.scene
        width, height = render_resolution(scene)
        LAST_RENDER.clear()
        LAST_RENDER.update(method=scene.nimbus.method, error=None, warnings=[], errors=[])
        too_large = core.resolution_error(width, height)
        if too_large:
            self._fail(too_large, width, height)
            return
        if self.is_preview:
            self._write_empty(width, height)
            return
        try:
            mattes = cryptomatte.wanted(depsgraph.view_layer)
            desc, messages = export_scene(depsgraph, {**render_settings(scene),
                                                      **mist_settings(scene, depsgraph.view_layer),
                                                      **({"cryptomatte": True} if any(mattes.values()) else {})})
        except ExportError as e:
            self._fail(str(e), width, height)
            return
        for severity, msg in messages:
            self._report(severity, msg)

        self.update_stats("Nimbus", "Loading volumes")
        self.add_pass("Lookups", 1, "X")
        self.add_pass("Sample Count", 1, "X")
        if desc["settings"].get("mist_pass"):
            self.add_pass("Mist", 1, "Z")
        self._mattes = None
        if desc["settings"].get("cryptomatte"):
            self._mattes = cryptomatte.Mattes(desc, depsgraph.view_layer, volume_material_name)
            for name in self._mattes.passes():
                self.add_pass(name, 4, "RGBA")
            # The manifest goes with the frame's result (as Cycles stamps it), not with a tile's.
            frame = self.get_result()
            for field, value in self._mattes.metadata() if frame is not None else ():
                frame.stamp_data_add_field(field, value)
        for name, _ in LIGHT_PASSES:
            self.add_pass(name, 3, "RGB")
        ns = scene.nimbus
        if ns.denoising_store_passes:
            self.add_pass("Denoising Albedo", 3, "RGB")
            self.add_pass("Denoising Normal", 3, "XYZ")
            if ns.use_denoising:
                self.add_pass("Noisy Image", 4, "RGBA")
        try:
            session = core.load_scene(desc, self._show_loading, lambda: self._user_cancelled(),
                                      on_scene=FRAME_HOLD.hold)
        except core.Cancelled:
            LAST_RENDER.update(cancelled=True, interrupted=INTERRUPT.is_set(), spp=0)
            self._report("WARNING", "render cancelled while loading the scene")
            self._write_empty(width, height)
            return
        except (RuntimeError, ValueError, TypeError) as e:
            self._fail(str(e), width, height)
            return
        for msg in session.warnings:
            self._report("WARNING", msg)
        # A volume the core dropped (with its reason): an error, but the rest of the frame renders.
        for msg in session.errors:
            self._report("ERROR", msg)
        plan = session.plan
        for model in plan["volumes"]:
            print(f"Nimbus: {model}; shadow rays: {plan['shadow']}", flush=True)

        self.session = session
        t0 = time.perf_counter()
        session.start()
        print(f"Nimbus: rendering {width}x{height}", flush=True)
        streamed = 0
        while True:
            done = session.done  # read first: every tile finished before `done` is then drained below
            tiles = session.poll(0.0 if done else 0.1)
            if tiles:
                lookups, samples = session.lookups_image(), session.samples_image()
            for (x, y, w, h) in tiles:
                self._write_rect(x, y, session.read(x, y, w, h), height, lookups[y:y + h, x:x + w],
                                 self._passes(session, x, y, w, h), samples[y:y + h, x:x + w])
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
        denoised = self._denoise(session, scene.nimbus) if scene.nimbus.use_denoising and not session.cancelled \
            else None
        if scene.nimbus.time_limit > 0 or streamed == 0 or denoised is not None:
            self._write_session(session, width, height, denoised)
        self._wrote_full = True
        st = session.stats()
        st["render_seconds"] = seconds
        st["build_seconds"] = plan["build_seconds"]
        LAST_RENDER.update(seconds=seconds, spp=session.samples, lookups=st["lookups"], method=session.method,
                           stats=st, plan=plan, cancelled=session.cancelled, tiles_streamed=streamed,
                           threads=session.threads, interrupted=session.cancelled and INTERRUPT.is_set())
        if session.cancelled and INTERRUPT.is_set():
            self._report("WARNING", f"render interrupted (Ctrl-C) after {session.samples} samples per pixel; "
                         "the image holds what was rendered so far")
        self.session = None

    def _denoise(self, session, ns):
        """The denoised Combined (H x W x 4), or None after reporting why it could not be."""
        from . import denoise
        self.update_stats("Nimbus", "Denoising")
        color = session.image()
        albedo = normal = None
        if ns.denoising_input_passes != "RGB" and session.has_denoising_passes:
            albedo = session.image("denoising_albedo")
            if ns.denoising_input_passes == "RGB_ALBEDO_NORMAL":
                normal = session.image("denoising_normal")
        try:
            out = denoise.denoise_image(color, albedo, normal, prefilter=ns.denoising_prefilter == "ACCURATE")
        except denoise.DenoiseError as e:
            self._report("ERROR", f"denoising failed, the image is not denoised: {e}")
            return None
        LAST_RENDER["denoised"] = True
        return out

    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        self.register_pass(scene, renderlayer, "Lookups", 1, "X", "VALUE")
        self.register_pass(scene, renderlayer, "Sample Count", 1, "X", "VALUE")
        if getattr(renderlayer, "use_pass_mist", False):
            self.register_pass(scene, renderlayer, "Mist", 1, "Z", "VALUE")
        depth = int(getattr(renderlayer, "pass_cryptomatte_depth", cryptomatte.DEFAULT_DEPTH))
        for kind, on in cryptomatte.wanted(renderlayer).items():
            for name in cryptomatte.pass_names(kind, depth) if on else ():
                self.register_pass(scene, renderlayer, name, 4, "RGBA", "COLOR")
        ns = scene.nimbus
        if ns.denoising_store_passes:  # Cycles' names and types: the compositor's Denoise node takes them
            self.register_pass(scene, renderlayer, "Denoising Albedo", 3, "RGB", "COLOR")
            self.register_pass(scene, renderlayer, "Denoising Normal", 3, "XYZ", "VECTOR")
            if ns.use_denoising:
                self.register_pass(scene, renderlayer, "Noisy Image", 4, "RGBA", "COLOR")
        for name, _ in LIGHT_PASSES:
            self.register_pass(scene, renderlayer, name, 3, "RGB", "COLOR")

    # ------------------------------------------------------------------ viewport
    def view_update(self, context, depsgraph):
        """Rendered viewport shading: re-export after an edit and restart the progressive
        render if the export changed (view_draw follows the view and the region size)."""
        try:
            from . import viewport
            if getattr(self, "_viewport", None) is None:
                self._viewport = viewport.ViewportRender()
            scene = depsgraph.scene
            settings = render_settings(scene)
            settings["spp"] = viewport.viewport_samples(scene.nimbus)
            self._viewport.update_scene(depsgraph, settings)
        except BaseException as e:  # Ctrl-C included: nothing may escape into Blender's draw loop
            self._viewport_failed(e)

    def view_draw(self, context, depsgraph):
        """Draw the latest progressive image into the 3D view; redraw until it converged."""
        vp = getattr(self, "_viewport", None)
        if vp is None:
            return
        try:
            vp.draw(self, context, depsgraph)
        except BaseException as e:
            self._viewport_failed(e)

    def _viewport_failed(self, e):
        """Stop the viewport render (rather than fail again on every redraw) and say why."""
        if isinstance(e, KeyboardInterrupt):
            msg = "viewport render interrupted (Ctrl-C)"
        else:
            import traceback
            traceback.print_exc()
            msg = f"viewport error: {type(e).__name__}: {e}"
        print(f"Nimbus {msg}", file=sys.stderr, flush=True)
        try:
            vp = getattr(self, "_viewport", None)
            if vp is not None:
                vp.free()
            self.update_stats("Nimbus", msg[0].upper() + msg[1:])
        except BaseException:
            pass


class FrameHold:
    """The last frame's built scene, held until the render job ends, so that the next frame of
    an animation finds in the core's caches the grids and structures that stay (a static VDB
    is read once for the whole animation). Only the last one is held: it is replaced once the
    next frame's scene is built, so a VDB sequence holds at most two frames' grids. Released
    when the job completes or is cancelled (render_complete, render_cancel), unless pinned:
    the command line's --frames renders one job per frame and pins it across them."""

    def __init__(self):
        self.scene = None
        self.pins = 0

    def hold(self, scene):
        self.scene = scene

    def release(self):
        if self.pins == 0:
            self.scene = None

    @contextlib.contextmanager
    def pinned(self):
        self.pins += 1
        try:
            yield
        finally:
            self.pins -= 1
            self.release()


FRAME_HOLD = FrameHold()


@bpy.app.handlers.persistent  # (handlers that are not persistent are dropped when a file opens)
def _render_job_ended(*_):
    FRAME_HOLD.release()


def register():
    bpy.utils.register_class(NimbusRenderEngine)
    for handlers in (bpy.app.handlers.render_complete, bpy.app.handlers.render_cancel):
        if _render_job_ended not in handlers:
            handlers.append(_render_job_ended)


def unregister():
    for handlers in (bpy.app.handlers.render_complete, bpy.app.handlers.render_cancel):
        while _render_job_ended in handlers:
            handlers.remove(_render_job_ended)
    FRAME_HOLD.scene = None
    bpy.utils.unregister_class(NimbusRenderEngine)
