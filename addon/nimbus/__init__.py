"""Nimbus: a Blender render engine for heterogeneous volumes.

The add-on side (engine, properties, UI, export) needs Blender; the native core
(`nimbus.core`) does not, so tests and pipelines can drive it with plain data.
Headless use:  import nimbus; nimbus.register()
"""

_modules = None


def _blender_modules():
    from . import engine, farm_ops, properties, ui
    return (properties, engine, farm_ops, ui)


def register():
    global _modules
    if _modules is not None:
        return
    _modules = _blender_modules()
    for m in _modules:
        m.register()


def unregister():
    global _modules
    if _modules is None:
        return
    for m in reversed(_modules):
        m.unregister()
    _modules = None
