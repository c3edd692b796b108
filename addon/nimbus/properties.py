"""Render settings stored on the scene (scene.nimbus)."""
import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, PointerProperty

METHOD_ITEMS = [
    ("auto", "Automatic", "Pick the simplest exact tracker for each volume"),
    ("delta", "Delta Tracking", "Woodcock tracking; one colour channel per path on chromatic media"),
]


class NimbusRenderSettings(bpy.types.PropertyGroup):
    samples: IntProperty(name="Samples", description="Samples per pixel", default=64, min=1, max=1 << 24)
    time_limit: FloatProperty(name="Time Limit", description="Render for this many seconds instead of a "
                              "fixed sample count (0 = use Samples)", default=0.0, min=0.0, max=7 * 24 * 3600.0,
                              unit='TIME_ABSOLUTE')
    max_bounces: IntProperty(name="Max Bounces", description="Volume scattering bounces, as Cycles' Volume "
                             "Bounces (0 = single scattering)", default=8, min=0, max=100000)
    seed: IntProperty(name="Seed", description="Random seed", default=0, min=0)
    method: EnumProperty(name="Method", description="Free-path sampling method", items=METHOD_ITEMS,
                         default="auto")
    tile_size: IntProperty(name="Tile Size", description="Tile edge in pixels", default=64, min=8, max=4096)


def register():
    bpy.utils.register_class(NimbusRenderSettings)
    bpy.types.Scene.nimbus = PointerProperty(type=NimbusRenderSettings)


def unregister():
    del bpy.types.Scene.nimbus
    bpy.utils.unregister_class(NimbusRenderSettings)
