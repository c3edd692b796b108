"""Loads the compiled tracker core with a message that says how to build it."""
try:
    from . import _nimbus_core as native
except ImportError as e:  # pragma: no cover - only when the build is missing
    raise ImportError(
        "Nimbus' native core is not built for this Python "
        f"({e}); run `python3 build.py setup` in the Nimbus repository") from e

Session = native.Session
METHODS = tuple(native.methods)


def render(scene):
    """Render a scene description to completion; returns (image HxWx4 top-down, session)."""
    session = Session(scene)
    session.start()
    session.wait()
    return session.image(), session
