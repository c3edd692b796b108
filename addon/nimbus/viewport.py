"""Rendered viewport shading: a progressive render, restarted on edits.

Three layers, so that the session logic is tested without a GPU or Blender:

- `view_camera`: the 3D view's view and projection (window) matrices -> the core's
  camera description (the same dict `export.camera.export_camera` makes);
- `ProgressiveSession`: owns at most one native `core.Session`, renders it
  progressively (whole one-sample passes over the image, so the image converges
  steadily and the first pass is quick), stops it at its sample target and
  releases it, so a finished or closed viewport holds no native memory;
- `ViewportRender`: the glue the engine's `view_update` / `view_draw` call:
  export, change detection, the status line, and drawing with `gpu` (imported
  lazily: `gpu` cannot draw in background mode, and this module must import
  without Blender).

Everything here runs on Blender's main thread (view_update and view_draw are
called there); the native session renders on its own threads, and a lock keeps
the Python state consistent should a caller use another thread.
"""
import os
import threading

import numpy as np

from . import core

# The core's largest time limit: a viewport render stops at its sample target, not its time limit.
MAX_TIME_LIMIT = 7 * 24 * 3600.0


# ---------------------------------------------------------------------------- camera
def inverse4(m):
    """The inverse of a 4x4 matrix by Gauss-Jordan elimination with partial pivoting, in
    Python: numpy.linalg runs OpenBLAS' thread pool, whose fork handler shuts the pool
    down under a thread using it when anything in the process forks, and the draw hangs;
    a 4x4 inverse needs no BLAS."""
    a = [list(map(float, row)) + [1.0 if i == j else 0.0 for j in range(4)] for i, row in enumerate(m)]
    for col in range(4):
        pivot = max(range(col, 4), key=lambda r: abs(a[r][col]))
        if a[pivot][col] == 0.0:
            raise ValueError("the view matrix is singular")
        a[col], a[pivot] = a[pivot], a[col]
        inv = 1.0 / a[col][col]
        a[col] = [v * inv for v in a[col]]
        for r in range(4):
            if r != col and a[r][col] != 0.0:
                f = a[r][col]
                a[r] = [x - f * y for x, y in zip(a[r], a[col])]
    return np.array([row[4:] for row in a])


def view_camera(view_matrix, window_matrix):
    """The core camera for a view: `view_matrix` (world -> view, RegionView3D.view_matrix)
    and `window_matrix` (view -> clip, OpenGL conventions, RegionView3D.window_matrix).

    The window matrix is what Blender draws the view with, so lens, sensor fit, view
    zoom, camera shift and the camera view's zoom/pan are all in it; the image covers
    the whole region, as Blender's own viewport engines do. Perspective corners are
    returned at depth 1 (z = -1); an orthographic view whose near plane lies behind
    the eye (Blender's ortho views clip from -clip_end/2) gets its origin moved to
    the near plane, as the core needs clip_start >= 0."""
    V = np.array([list(r) for r in view_matrix], dtype=float)
    P = np.array([list(r) for r in window_matrix], dtype=float)
    if V.shape != (4, 4) or P.shape != (4, 4):
        raise ValueError("view and window matrices must be 4x4")
    to_world = inverse4(V)
    unproject_m = inverse4(P)

    def unproject(x, y, z):
        p = unproject_m @ np.array([x, y, z, 1.0])
        return p[:3] / p[3]

    ortho = abs(P[3][2]) < 1e-9  # perspective: the last row is (0, 0, -1, 0)
    near = -float(unproject(0.0, 0.0, -1.0)[2])
    far = -float(unproject(0.0, 0.0, 1.0)[2])
    if not (np.isfinite(far) and far > near):  # float32 matrices of a huge clip range: far is lost
        far = max(near, 0.0) + 1e9
    corners = [unproject(x, y, -1.0) for (x, y) in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    if ortho:
        frame = [(float(c[0]), float(c[1]), -1.0) for c in corners]
        if near < 0.0:  # start the rays on the near plane instead
            to_world = to_world @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -near], [0, 0, 0, 1]], float)
            far, near = far - near, 0.0
    else:
        frame = [tuple(float(v) for v in c / -c[2]) for c in corners]
    return {
        "type": "ORTHO" if ortho else "PERSP",
        "matrix": tuple(tuple(float(v) for v in row) for row in to_world),
        "frame": frame,  # top-right, bottom-right, bottom-left, top-left (camera space)
        "clip_start": max(0.0, near),
        "clip_end": far,
    }


def context_view(context):
    """(camera, (width, height)) of the 3D view a viewport render draws into."""
    region = context.region
    rv3d = context.region_data
    return view_camera(rv3d.view_matrix, rv3d.window_matrix), (max(1, int(region.width)), max(1, int(region.height)))


def viewport_samples(nimbus_settings):
    """The viewport's sample target: scene.nimbus.preview_samples where the add-on has
    that property (0 = as many as the final render), else the final render's samples."""
    preview = int(getattr(nimbus_settings, "preview_samples", 0) or 0)
    return preview if preview > 0 else int(nimbus_settings.samples)


def viewport_tile_size(width, height, threads):
    """Tiles small enough that every thread has several (the progressive passes stay
    in step and the first pass fills the view evenly), but no smaller than needed."""
    threads = threads if threads and threads > 0 else (os.cpu_count() or 1)
    for ts in (64, 32, 16):
        if -(-width // ts) * -(-height // ts) >= 4 * threads:
            return ts
    return 8


# ---------------------------------------------------------------------------- session
class ProgressiveSession:
    """A progressive render of one scene description at a time.

    start(desc) / restart(desc) build a native session for `desc` (its
    settings' `spp` is the sample target; the session runs in the core's progressive
    mode: whole one-sample passes, capped at the target (settings.sample_cap), or the
    scene's time limit if it has one) and start it. restart_view(desc), for a change of
    camera, resolution or sampling settings only, renders the scene last built through
    the new view (Scene.with_view): no grid is read and no structure built. The last
    built scene is held until the next build has finished (grids that stay are then
    found in the grid cache) and released by stop(). update() collects what the render
    finished since the last call, without blocking unless asked to, and once the target is
    reached cancels the native session, keeps the final image and releases the session.
    image() is the latest image at any time; a restart keeps showing the previous
    image where the new render has not reached yet (no flashing to black on edits).
    stop() cancels and releases everything.

    The scene loads on the core's thread (core.SceneLoader): start() returns at once, and
    update() starts the render once the scene is loaded; status() shows the loading stage.

    `factory` makes the native session from the loaded scene (core.Session; tests pass a
    stand-in, which then gets the description itself); `loader` loads it (core.SceneLoader).
    """

    def __init__(self, factory=None, loader=None):
        self._factory = factory or core.Session
        self._loader_factory = loader or (_Ready if factory is not None else core.SceneLoader)
        self._lock = threading.RLock()
        self._loader = None    # the scene loader while the scene loads
        self._session = None   # the native session while it renders
        self._image = None     # H x W x 4 float32, rows top-down
        self._shared = False   # image() handed the array out: copy before writing to it
        self._samples = 0
        self._target = 0
        self._converged = False
        self.version = 0       # changes whenever image() would return something new
        self.starts = 0        # renders started (restarts included), counted once their scene is accepted
        self.loads = 0         # of those, the ones that built their scene (the others were views of it)
        self.error = None      # why the last start failed (the user's message), or None
        self.resolution = None
        # The last scene built (a native Scene) and its description without the view: a view
        # change renders it through the new view (Scene.with_view) instead of building again.
        # Held until the next build has finished, so that grids that stay are not read again.
        self._built = None
        self._built_desc = None
        self._pending_desc = None  # the description the loader builds

    # -- state
    @property
    def native(self):
        """The native session while it renders, else None."""
        return self._session

    @property
    def running(self):
        """Loading or rendering."""
        return self._session is not None or self._loader is not None

    @property
    def loading(self):
        return self._loader is not None

    @property
    def converged(self):
        """True once the render reached its target (or time limit): the image is final."""
        return self._converged

    @property
    def samples(self):
        """Samples every pixel of image() has (whole passes)."""
        return self._samples

    @property
    def target(self):
        return self._target

    @property
    def needs_redraw(self):
        """Whether the image may still change (the caller should keep redrawing)."""
        return self._session is not None or self._loader is not None

    # -- control
    def start(self, desc):
        """Start rendering `desc`, replacing what renders now: the scene is built again
        (grids still held by the last build are not read again). Returns False (and sets
        `error`) when the core rejects the scene."""
        return self._start(desc, view_only=False)

    def restart_view(self, desc):
        """Only the view (camera, resolution, sampling settings) of `desc` changed: render
        the last built scene through it, without building; build if that cannot be done."""
        return self._start(desc, view_only=True)

    def _start(self, desc, view_only):
        desc = dict(desc)
        settings = dict(desc.get("settings") or {})
        width, height = (int(v) for v in desc.get("resolution", (64, 64)))
        target = max(1, int(settings.get("spp", 16)))
        limit = float(settings.get("time_limit") or 0.0)
        settings["time_limit"] = limit if limit > 0.0 else MAX_TIME_LIMIT  # progressive mode
        settings["spp"] = settings["sample_cap"] = target  # the core stops at the target by itself
        settings["light_passes"] = False  # the viewport shows Combined only
        settings["reuse_structures"] = True  # an edit builds no structure its grids have
        settings["tile_size"] = viewport_tile_size(width, height, int(settings.get("threads", 0) or 0))
        desc["settings"] = settings
        with self._lock:
            self._release()
            previous = self._image
            if previous is None or previous.shape[:2] != (height, width):
                previous = np.zeros((height, width, 4), np.float32)  # transparent until the first tiles
            elif self._shared:
                previous = previous.copy()
            self._image, self._shared = previous, False
            self._samples, self._target, self._converged = 0, target, False
            self.resolution = (width, height)
            self.error = None
            self.version += 1
            scene_desc = _without_view(desc)
            view = None
            if view_only and self._built is not None and _same(scene_desc, self._built_desc):
                try:
                    view = self._built.with_view({"camera": desc["camera"], "resolution": [width, height],
                                                  "settings": settings})
                except RuntimeError:
                    view = None  # a setting the structures were built for changed: build again
            try:
                # (the loader checks the description at once)
                self._loader = _Ready(view) if view is not None else self._loader_factory(desc)
            except (RuntimeError, ValueError, TypeError) as e:
                self.error = str(e)
                return False
            self._pending_desc = None if view is not None else scene_desc
            self.starts += 1
            self.loads += view is None
            self._take_loaded()
            return self.error is None

    def _take_loaded(self):
        """Once the scene is loaded: make and start the native session (or keep why it failed)."""
        loader = self._loader
        if loader is None or not loader.done:
            return
        self._loader = None
        try:
            scene = loader.scene()
            session = self._factory(scene)
        except (RuntimeError, ValueError, TypeError) as e:
            self.error = str(e)
            self.version += 1
            return
        if self._pending_desc is not None and hasattr(scene, "with_view"):
            self._built, self._built_desc = scene, self._pending_desc  # the previous build is freed here
        self._pending_desc = None
        session.start()
        self._session = session

    def restart(self, desc):
        """The scene or the view changed: drop the current render, start `desc`."""
        return self.start(desc)

    def stop(self):
        """Cancel the render and release the native session, the built scene and the image."""
        with self._lock:
            self._release()
            self._built = self._built_desc = self._pending_desc = None
            self._image, self._shared = None, False
            self._samples, self._converged = 0, False
            self.version += 1

    def _release(self):
        loader, self._loader = self._loader, None
        if loader is not None:
            loader.cancel()
            loader.wait(5.0)  # the core stops loading within a second
        session, self._session = self._session, None
        if session is not None:
            session.cancel()
            session.wait()  # releases the GIL; the workers stop within a pixel
            del session     # the last reference: the native session and its scene are freed here

    # -- progress
    def update(self, timeout=0.0):
        """Take in the tiles finished since the last call (waiting up to `timeout`
        seconds for one); stop and release the native session at the sample target.
        Returns True when image() changed."""
        if self._loader is not None:
            with self._lock:
                self._take_loaded()
                if self._session is None:
                    return self.error is not None  # still loading, or it failed (status() says why)
        session = self._session
        if session is None:
            return False
        tiles = session.poll(timeout)  # releases the GIL; outside the lock so stop() is never kept waiting
        with self._lock:
            if session is not self._session:  # restarted or stopped meanwhile
                return False
            samples = session.samples
            finished = session.done or samples >= self._target
            if finished:
                session.cancel()
                session.wait()
                self._image, self._shared = session.image(), False
                self._samples = session.samples
                self._converged = True
                self._release()
                self.version += 1
                return True
            if not tiles:
                return False
            if self._shared:
                self._image, self._shared = self._image.copy(), False
            for (x, y, w, h) in tiles:
                self._image[y:y + h, x:x + w] = session.read(x, y, w, h)
            self._samples = samples
            self.version += 1
            return True

    def image(self):
        """(image H x W x 4 float32 rows top-down, read-only; samples per pixel), or
        (None, 0) before start and after stop."""
        with self._lock:
            if self._image is None:
                return None, 0
            self._shared = True
            view = self._image.view()
            view.flags.writeable = False
            return view, self._samples

    def status(self):
        """One line for the viewport's status text."""
        if self.error:
            return f"Error: {self.error}"
        if self._image is None:
            return ""
        if self._loader is not None:
            return f"Loading | {self._loader.stage} ({self._loader.progress:.0%})"
        if self._converged:  # the last passes in flight may add a sample or two past the target
            return f"Sample {min(self._samples, self._target)}/{self._target} | Done"
        if self._samples == 0:
            return f"Sample 0/{self._target} | Rendering"
        return f"Sample {self._samples}/{self._target}"


class _Ready:
    """A loader whose scene is already there: a view of the built scene, or, for stand-in
    sessions, the description itself."""

    def __init__(self, scene):
        self._scene = scene
        self.done, self.progress, self.stage = True, 1.0, ""

    def cancel(self):
        pass

    def wait(self, timeout_s):
        return True

    def scene(self):
        return self._scene


def _without_view(desc):
    """What a scene is built from: the description less its view (camera, resolution, settings)."""
    return {k: v for k, v in desc.items() if k not in ("camera", "resolution", "settings")}


# ---------------------------------------------------------------------------- export
def export_view_scene(depsgraph, settings):
    """The scene description without its camera and resolution (the view supplies
    them: the viewport needs no scene camera), and the messages for the user.
    Raises ExportError."""
    from .export import export_scene
    return export_scene(depsgraph, settings, camera=False)


def _same(a, b):
    """Equality of scene descriptions that may hold numpy arrays."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape and \
            bool(np.array_equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _volume_geometry_updated(depsgraph):
    """A procedural volume's grids changed (its exported file path stays the same)."""
    try:
        updates = depsgraph.updates
        return any(u.is_updated_geometry and getattr(u.id, "type", None) == "VOLUME" for u in updates)
    except (AttributeError, ReferenceError, RuntimeError):
        return False


# ---------------------------------------------------------------------------- drawing
def texture_data(image):
    """An image (rows top-down) as the flat float32 array a GPU texture takes (rows bottom-up)."""
    return np.ascontiguousarray(image[::-1], dtype=np.float32).reshape(-1)


class TextureDrawer:
    """Draws the image over the region with `gpu`; uploads it only when it changed."""

    def __init__(self):
        self.texture = None
        self.version = None

    def draw(self, engine, scene, image, version, width, height):
        import gpu
        from gpu_extras.presets import draw_texture_2d
        if self.texture is None or version != self.version:
            h, w = image.shape[:2]
            data = texture_data(image)
            buffer = gpu.types.Buffer("FLOAT", data.size, data)
            self.texture = gpu.types.GPUTexture((w, h), format="RGBA16F", data=buffer)
            self.version = version
        gpu.state.blend_set("ALPHA_PREMULT")
        engine.bind_display_space_shader(scene)
        draw_texture_2d(self.texture, (0, 0), width, height)
        engine.unbind_display_space_shader()
        gpu.state.blend_set("NONE")

    def free(self):
        self.texture = None
        self.version = None


# ---------------------------------------------------------------------------- glue
class ViewportRender:
    """What one viewport engine instance renders: the last exported scene, the
    view, and the progressive session. The engine calls update_scene from
    view_update, draw from view_draw and free when it is freed."""

    def __init__(self, drawer=None, progressive=None):
        self.progressive = progressive if progressive is not None else ProgressiveSession()
        self.drawer = drawer  # made on the first draw: TextureDrawer needs a GPU context
        self.scene = None     # scene description without camera/resolution
        self.view = None      # (camera, (width, height))
        self.messages = []
        self.export_error = None
        self._printed = set()

    def update_scene(self, depsgraph, settings):
        """After a depsgraph update: re-export, and restart when the export changed.
        Returns True when the render restarted."""
        from .export import ExportError
        try:
            desc, messages = export_view_scene(depsgraph, settings)
        except ExportError as e:
            if self.export_error != str(e):
                print(f"Nimbus viewport error: {e}", flush=True)
            self.export_error, self.scene = str(e), None
            self.progressive.stop()
            return False
        self.export_error, self.messages = None, messages
        for severity, msg in messages:  # once each: view_update runs on every edit
            if (severity, msg) not in self._printed:
                self._printed.add((severity, msg))
                print(f"Nimbus viewport {severity.lower()}: {msg}", flush=True)
        geometry = _volume_geometry_updated(depsgraph)
        if self.scene is not None and _same(desc, self.scene) and not geometry:
            return False
        self.scene = desc
        # restart_view renders the built scene through the new view where only the view or sampling
        # settings changed, and builds otherwise; changed grids behind the same files always build.
        return self._restart(view_only=not geometry)

    def update_view(self, camera, resolution):
        """Before drawing: restart when the view or the region size changed."""
        view = (camera, tuple(resolution))
        if self.view is not None and _same(view, self.view):
            return False
        self.view = view
        return self._restart(view_only=True)

    def _restart(self, view_only=False):
        if self.scene is None or self.view is None:
            return False
        camera, resolution = self.view
        desc = dict(self.scene, camera=camera, resolution=resolution)
        return self.progressive.restart_view(desc) if view_only else self.progressive.restart(desc)

    def status(self):
        if self.export_error:
            return f"Error: {self.export_error}"
        return self.progressive.status()

    def draw(self, engine, context, depsgraph):
        """view_draw: follow the view, take in new tiles, draw, and ask for another
        redraw while the render runs."""
        camera, resolution = context_view(context)
        self.update_view(camera, resolution)
        progressive = self.progressive
        progressive.update()
        engine.update_stats("Nimbus", self.status())
        image, _ = progressive.image()
        if image is not None:
            if self.drawer is None:
                self.drawer = TextureDrawer()
            self.drawer.draw(engine, depsgraph.scene, image, progressive.version, *resolution)
        if progressive.needs_redraw:
            engine.tag_redraw()

    def free(self):
        self.progressive.stop()
        if self.drawer is not None:
            self.drawer.free()
