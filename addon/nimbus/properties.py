"""Render settings stored on the scene (scene.nimbus)."""
import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from .core import LIMITS

METHOD_ITEMS = [
    ("auto", "Automatic", "The simplest exact tracker the scene needs: decomposition (or delta) tracking for "
     "grey media, spectral decomposition tracking for chromatic media"),
    ("delta", "Delta Tracking", "Woodcock tracking; one colour channel per path on chromatic media"),
    ("decomposition", "Decomposition Tracking", "Control (node minimum) sampled in closed form, residual tracked"),
    ("spectral", "Spectral Tracking", "One path for all channels with per-channel weights"),
    ("spectral-decomposition", "Spectral Decomposition", "Spectral tracking with a chromatic control"),
    ("weighted-delta", "Weighted Delta Tracking", "Delta tracking with weights; unbiased with non-bounding "
     "majorants"),
    ("ray-marching", "Ray Marching (biased)", "Fixed-step baseline, biased; step in voxels"),
]
SCHEME_ITEMS = [
    ("history", "History-Aware", "Probabilities from the average of weight x coefficient"),
    ("average", "Average", "Probabilities from the channel average"),
    ("max", "Maximum", "Probabilities from the channel maximum"),
    ("mis", "Spectral MIS", "A hero channel per free path, tracked with its own majorant; every channel weighted "
     "by the balance heuristic over the channels (fewer lookups on strongly coloured media; spectral method only)"),
]
SHADOW_ITEMS = [
    ("auto", "Automatic", "Residual ratio tracking with decomposition methods, ratio tracking otherwise"),
    ("track-length", "Track Length", "Delta tracking to the light (0 or 1)"),
    ("ratio", "Ratio Tracking", "Product of null-collision probabilities"),
    ("residual-ratio", "Residual Ratio Tracking", "Control in closed form, ratio tracking of the residual"),
    ("unbiased-ray-marching", "Unbiased Ray Marching", "Control in closed form, the residual by equidistant "
     "combs of lookups in a power series cut by roulette (no variance where the medium equals its control)"),
    ("telescoping", "Telescoping Ray Marching", "Control in closed form, the residual ray-marched with about one "
     "lookup per unit of its majorant's optical depth, and a random debiasing term (Cycles' shadow estimator, "
     "without its truncation)"),
]


SCATTER_ITEMS = [
    ("auto", "Auto", "Reservoir under method Auto where it pays (emitters, chromatic media, homogeneous "
     "media, optically thin media), else Free Path"),
    ("free-path", "Free Path", "Scatter where the sampled free path collides"),
    ("reservoir", "Reservoir", "One scatter vertex per segment, picked from its ratio-tracked tentative collisions"),
]
VOLUME_SAMPLING_ITEMS = [
    ("multiple-importance", "Multiple Importance", "Single scattering from point, spot and area lights also "
     "at an equiangular point per segment, weighted against the free path's vertices (as Cycles' default)"),
    ("distance", "Distance", "Single scattering from local lights at the free path's vertices only"),
]
SAMPLER_ITEMS = [
    ("random", "Random", "Independent random numbers per sample"),
    ("sobol", "Sobol", "Each pixel's Owen-scrambled Sobol sequence: its samples cover these decisions evenly"),
]


class NimbusRenderSettings(bpy.types.PropertyGroup):
    samples: IntProperty(name="Samples", description="Samples per pixel", default=64, min=LIMITS["spp"][0],
                          max=LIMITS["spp"][1])
    preview_samples: IntProperty(name="Viewport Samples", description="Samples per pixel in the Rendered "
                                 "viewport (0 = as Samples)", default=32, min=0, max=LIMITS["spp"][1])
    time_limit: FloatProperty(name="Time Limit", description="Render for this many seconds instead of a "
                              "fixed sample count (0 = use Samples)", default=0.0, min=LIMITS["time_limit"][0],
                              max=LIMITS["time_limit"][1], unit='TIME_ABSOLUTE')
    max_bounces: IntProperty(name="Max Bounces", description="Volume scattering bounces, as Cycles' Volume "
                             "Bounces (0 = single scattering)", default=8, min=LIMITS["max_bounces"][0],
                             max=LIMITS["max_bounces"][1])
    seed: IntProperty(name="Seed", description="Random seed", default=0, min=0, max=2 ** 31 - 1)
    use_adaptive_sampling: BoolProperty(name="Noise Threshold", default=False,
                                        description="Adaptive sampling (as Cycles'): each pixel stops once its "
                                        "noise estimate is below the threshold; the render ends when all have")
    adaptive_threshold: FloatProperty(name="Noise Threshold", default=0.01, min=0.0001,
                                      max=LIMITS["adaptive_threshold"][1], precision=4,
                                      description="Noise level at which a pixel stops sampling (Cycles' default 0.01)")
    adaptive_min_samples: IntProperty(name="Min Samples", default=0, min=LIMITS["adaptive_min_samples"][0],
                                      max=LIMITS["adaptive_min_samples"][1],
                                      description="Samples before a pixel may stop (0 = automatic, as Cycles: "
                                      "64 at threshold 0.01)")
    use_denoising: BoolProperty(name="Denoise", default=False,
                                description="Denoise the final render with Open Image Denoise (the one Blender "
                                "ships), guided by the denoising data")
    denoising_input_passes: EnumProperty(
        name="Passes", default="RGB_ALBEDO_NORMAL", description="The passes the denoiser reads (as Cycles')",
        items=[("RGB", "None", "The image alone"), ("RGB_ALBEDO", "Albedo", "The image and Denoising Albedo"),
               ("RGB_ALBEDO_NORMAL", "Albedo and Normal", "The image, Denoising Albedo and Denoising Normal")])
    denoising_prefilter: EnumProperty(
        name="Prefilter", default="ACCURATE", description="How the noisy denoising data is treated (as Cycles')",
        items=[("NONE", "None", "Use the data as it is"),
               ("ACCURATE", "Accurate", "Denoise the albedo and normal first, then trust them")])
    denoising_store_passes: BoolProperty(name="Denoising Data", default=False,
                                         description="Write Denoising Albedo and Denoising Normal (Cycles' names, "
                                         "for the compositor's Denoise node) and, when denoising, the Noisy Image")
    sample_offset: IntProperty(name="Sample Offset", description="Render samples from this index on (as "
                               "Cycles' Sample Offset): renders of one seed over adjoining ranges merge into "
                               "the render of their union, as the farm does", default=0,
                               min=LIMITS["sample_offset"][0], max=LIMITS["sample_offset"][1])
    method: EnumProperty(name="Method", description="Free-path sampling method", items=METHOD_ITEMS,
                         default="auto")
    tile_size: IntProperty(name="Tile Size", description="Tile edge in pixels", default=64,
                          min=LIMITS["tile_size"][0], max=LIMITS["tile_size"][1])
    scatter: EnumProperty(name="Scatter Sampling", items=SCATTER_ITEMS, default="auto",
                          description="Where paths scatter: where the free path collides, or one vertex per "
                          "segment chosen from its tentative collisions (direct light on every segment)")
    volume_sampling: EnumProperty(name="Volume Sampling", items=VOLUME_SAMPLING_ITEMS,
                                  default="multiple-importance",
                                  description="How light from point, spot and area lights scattered in the "
                                  "volume is sampled (no effect without such lights)")
    sampler: EnumProperty(name="Sampler", items=SAMPLER_ITEMS, default="sobol",
                          description="Numbers for the pixel, lens, light, phase, free-path and shadow-ray "
                          "distances and roulette decisions of each path")
    spectral_scheme: EnumProperty(name="Spectral Scheme", items=SCHEME_ITEMS, default="history",
                                  description="How spectral tracking picks event probabilities")
    shadow: EnumProperty(name="Shadow Rays", items=SHADOW_ITEMS, default="auto",
                         description="Transmittance estimator for shadow rays")
    octree_depth: IntProperty(name="Octree Depth", description="How fine majorant cells may get: at least the "
                              "grid's extent / 2^(depth - 1) voxels (1 = one cell per volume)", default=12, min=LIMITS["octree_depth"][0],
                              max=LIMITS["octree_depth"][1])
    octree_visit_cost: FloatProperty(name="Octree Visit Cost", description="Cost of a majorant cell step in "
                                     "grid lookups, for the choice of cell size (smaller: finer cells)",
                                     default=0.25, min=LIMITS["octree_visit_cost"][0],
                                     max=LIMITS["octree_visit_cost"][1])
    majorant_thinning: BoolProperty(name="Majorant Thinning", default=True,
                                    description="Also keep finer majorant cells where they pay: free paths' tentative "
                                    "collisions drawn with the walked cells are thinned by the finer bounds at their points (fewer grid "
                                    "lookups, the same estimators)")
    majorant_scale: FloatProperty(name="Majorant Scale", description="Multiplies every majorant; below 1 they "
                                  "no longer bound the medium (for stability studies)", default=1.0,
                                  min=LIMITS["majorant_scale"][0], max=LIMITS["majorant_scale"][1])
    farm_address: StringProperty(name="Farm Address", default="",
                                 description="The Ray cluster of Render on Farm ('auto': the one `ray start` runs on "
                                 "this machine; HOST:PORT); empty: a cluster on this machine for this job")
    farm_chunks: IntProperty(name="Sample Ranges", default=4, min=1, max=1 << 16,
                             description="Sample ranges per frame on the farm (each a task)")
    farm_output: StringProperty(name="Farm Output", default="//farm/frame_####.exr", subtype="FILE_PATH",
                                description="Where the farm writes merged frames (multilayer EXR and PNG); the "
                                "'#'s are the frame number")
    step: FloatProperty(name="Step", description="Ray marching step in voxels", default=1.0, min=LIMITS["step"][0],
                         max=LIMITS["step"][1])
    adjoint_splitting: BoolProperty(name="Adjoint Splitting", default=False,
                                    description="Adjoint-driven Russian roulette and splitting: a short pre-pass "
                                    "guesses the light paths carry back and the image, and a weight window at every "
                                    "path vertex splits paths worth more than their share and ends those worth less "
                                    "(unbiased)")
    adjoint_window: FloatProperty(name="Adjoint Window", default=5.0, min=LIMITS["adjoint_window"][0],
                                  max=LIMITS["adjoint_window"][1],
                                  description="Width of the adjoint weight window (its upper over its lower bound); "
                                  "narrower splits and ends more paths")


def register():
    bpy.utils.register_class(NimbusRenderSettings)
    bpy.types.Scene.nimbus = PointerProperty(type=NimbusRenderSettings)


def unregister():
    del bpy.types.Scene.nimbus
    bpy.utils.unregister_class(NimbusRenderSettings)
