"""Loads the compiled tracker core with a message that says how to build it."""
try:
    from . import _nimbus_core as native
except ImportError as e:  # pragma: no cover - only when the build is missing
    raise ImportError(
        "Nimbus' native core is not built for this Python "
        f"({e}); run `python3 build.py setup` in the Nimbus repository") from e

Session = native.Session
METHODS = tuple(native.methods)

# The core's limits on the render settings and the resolution (parse_settings and the camera
# in native/src/bindings.cpp): the add-on's properties and the command line check the same
# ranges, so a value is refused with a message rather than clamped by Blender.
LIMITS = {
    "spp": (1, 1 << 24),
    "time_limit": (0.0, 7 * 24 * 3600.0),
    "max_bounces": (0, 100000),
    "tile_size": (8, 4096),
    "octree_depth": (1, 16),
    "octree_visit_cost": (0.01, 1000.0),
    "majorant_scale": (0.01, 100.0),
    "step": (0.01, 1000.0),
}
MAX_SIDE = 65536
MAX_PIXELS = 400_000_000


def resolution_error(width, height):
    """Why the core refuses a width x height image, or None when it renders it."""
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        return f"resolution {width}x{height} is out of range (1 to {MAX_SIDE} pixels per side)"
    if width * height > MAX_PIXELS:
        return (f"resolution {width}x{height} has {width * height:,} pixels; Nimbus renders at most "
                f"{MAX_PIXELS:,} (20000x20000)")
    return None


class Cancelled(RuntimeError):
    """Loading was cancelled (the core's own Cancelled after the merge of issue 9)."""


class _SynchronousLoader:
    """Stands in for the core's SceneLoader until it is merged: the same interface, but the
    scene is built in scene() (by Session itself), so loading can be neither followed nor
    cancelled part-way."""

    def __init__(self, desc):
        self._desc = desc
        self._cancelled = False
        self.done = True
        self.progress = 1.0
        self.stage = "loading volumes"

    def cancel(self):
        self._cancelled = True

    def wait(self, timeout_s):
        return True

    def scene(self):
        if self._cancelled:
            raise Cancelled("cancelled")
        return self._desc


SceneLoader = _SynchronousLoader


def load_scene(desc, on_progress=None, should_cancel=None, poll_s=0.1):
    """A Session for scene description `desc`, loaded on the core's thread while this one
    reports progress: on_progress(fraction 0..1, stage text) about every poll_s seconds, and
    cancels the load once should_cancel() is true (checked as often). Raises ValueError,
    TypeError or RuntimeError (the message is for the user) on a bad description, and
    Cancelled (a RuntimeError) when cancelled. Also cancels the load when this thread is
    interrupted (KeyboardInterrupt), so no loader keeps running behind a failure."""
    loader = SceneLoader(desc)
    try:
        while not loader.wait(poll_s):
            if should_cancel is not None and should_cancel():
                loader.cancel()
            if on_progress is not None:
                on_progress(float(loader.progress), str(loader.stage))
        scene = loader.scene()
    except BaseException:
        loader.cancel()
        raise
    if should_cancel is not None and should_cancel():
        raise Cancelled("cancelled")
    if on_progress is not None:
        on_progress(1.0, "starting")
    return Session(scene)


def render(scene):
    """Render a scene description to completion; returns (image HxWx4 top-down, session)."""
    session = Session(scene)
    session.start()
    session.wait()
    return session.image(), session

