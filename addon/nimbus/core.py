"""Loads the compiled tracker core with a message that says how to build it."""
try:
    from . import _nimbus_core as native  # beside the package: a repository checkout
except ImportError as here:
    try:  # an installed extension: the native wheel its manifest lists (build.py package)
        from nimbus_core import _nimbus_core as native
    except ImportError as e:  # pragma: no cover - only when the build is missing
        raise ImportError(
            "Nimbus' native core is not built for this Python "
            f"({here}; {e}); run `python3 build.py setup` in the Nimbus repository") from e

Session = native.Session
METHODS = tuple(native.methods)

# The core's limits on the render settings, read from its scene-description schema: the add-on's
# properties and the command line check the same ranges, so a value is refused with a message
# rather than clamped by Blender.
_INT_SETTINGS = ("spp", "max_bounces", "tile_size", "octree_depth", "sample_offset", "adaptive_min_samples")
LIMITS = {e["key"]: tuple(int(v) if e["key"] in _INT_SETTINGS else float(v) for v in e["range"])
          for e in native.schema()
          if e["kind"] == "settings" and e["key"] in _INT_SETTINGS + (
              "time_limit", "octree_visit_cost", "majorant_scale", "step", "adaptive_threshold", "adjoint_window")}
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


Cancelled = native.Cancelled  # a RuntimeError: loading was cancelled
SceneLoader = native.SceneLoader


def load_scene(desc, on_progress=None, should_cancel=None, poll_s=0.1, on_scene=None):
    """A Session for scene description `desc`, loaded on the core's thread while this one
    reports progress: on_progress(fraction 0..1, stage text) about every poll_s seconds, and
    cancels the load once should_cancel() is true (checked as often). on_scene(scene) gets the
    built Scene (to hold it for the next frame, say). Raises ValueError,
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
    if on_scene is not None:
        on_scene(scene)
    return Session(scene)


def render(scene):
    """Render a scene description to completion; returns (image HxWx4 top-down, session)."""
    session = Session(scene)
    session.start()
    session.wait()
    return session.image(), session

