"""Render properties panel, and Blender's own panels enabled for Nimbus."""
import bpy

ENGINE = "NIMBUS"


class NIMBUS_PT_sampling(bpy.types.Panel):
    bl_label = "Nimbus"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        settings = context.scene.nimbus
        col = layout.column()
        col.prop(settings, "samples")
        row = col.row(heading="Noise Threshold")
        row.prop(settings, "use_adaptive_sampling", text="")
        sub = row.row()
        sub.active = settings.use_adaptive_sampling
        sub.prop(settings, "adaptive_threshold", text="")
        sub = col.column()
        sub.active = settings.use_adaptive_sampling
        sub.prop(settings, "adaptive_min_samples")
        col.prop(settings, "preview_samples")
        col.prop(settings, "time_limit")
        col.prop(settings, "max_bounces")
        col.prop(settings, "use_denoising")
        sub = col.column()
        sub.active = settings.use_denoising
        sub.prop(settings, "denoising_input_passes")
        sub.prop(settings, "denoising_prefilter")
        col.prop(settings, "denoising_store_passes")
        col.prop(settings, "seed")
        col.prop(settings, "sample_offset")
        col.prop(settings, "sampler")
        col.prop(settings, "scatter")
        col.prop(settings, "volume_sampling")
        col.prop(settings, "method")
        if settings.method in ("spectral", "spectral-decomposition"):
            col.prop(settings, "spectral_scheme")
        if settings.method == "ray-marching":
            col.prop(settings, "step")
        col.prop(settings, "shadow")
        col.prop(settings, "octree_depth")
        col.prop(settings, "octree_visit_cost")
        col.prop(settings, "majorant_thinning")
        col.prop(settings, "majorant_scale")
        col.prop(settings, "adjoint_splitting")
        if settings.adjoint_splitting:
            col.prop(settings, "adjoint_window")
        col.prop(settings, "tile_size")


class NIMBUS_PT_farm(bpy.types.Panel):
    bl_label = "Farm"
    bl_parent_id = "NIMBUS_PT_sampling"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    bl_options = {"DEFAULT_CLOSED"}
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        from .farm_ops import draw_farm
        self.layout.use_property_split = True
        draw_farm(self.layout, context)


# Built-in panels for the data Nimbus reads: camera, lights, world, volumes,
# materials and output/format settings. Cycles' own settings panels are not.
_CONTEXTS = {"data", "world", "material", "object", "output", "render", "view_layer", "scene"}


def _compatible_panels():
    for panel in bpy.types.Panel.__subclasses__():
        engines = getattr(panel, "COMPAT_ENGINES", None)
        if engines is None or ENGINE in engines:
            continue
        name = panel.__name__
        if name.startswith(("CYCLES_RENDER", "RENDER_PT_eevee", "RENDER_PT_simplify")) or \
                name.endswith("_PT_preview"):  # Nimbus renders no preview thumbnails: no empty boxes
            continue
        if "BLENDER_RENDER" in engines or ("CYCLES" in engines and getattr(panel, "bl_context", "") in _CONTEXTS):
            yield panel


_added = []


class NIMBUS_PT_film(bpy.types.Panel):
    """Blender's Film > Transparent (Cycles' panel is not shown for Nimbus): the background seen
    straight through the volumes becomes alpha 0, as surfaces without a volume material always are."""
    bl_label = "Film"
    bl_parent_id = "NIMBUS_PT_sampling"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    bl_options = {"DEFAULT_CLOSED"}
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        self.layout.use_property_split = True
        self.layout.prop(context.scene.render, "film_transparent", text="Transparent")


def register():
    bpy.utils.register_class(NIMBUS_PT_sampling)
    bpy.utils.register_class(NIMBUS_PT_farm)
    bpy.utils.register_class(NIMBUS_PT_film)
    for panel in _compatible_panels():
        panel.COMPAT_ENGINES.add(ENGINE)
        _added.append(panel)


def unregister():
    for panel in _added:
        panel.COMPAT_ENGINES.discard(ENGINE)
    _added.clear()
    bpy.utils.unregister_class(NIMBUS_PT_film)
    bpy.utils.unregister_class(NIMBUS_PT_farm)
    bpy.utils.unregister_class(NIMBUS_PT_sampling)
