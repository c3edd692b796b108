// Everything the renderer needs, built from the plain scene description that
// the add-on (or a test) hands over: dicts, arrays and file paths.
#pragma once
#include <memory>
#include <string>
#include <vector>
#include "camera.h"
#include "lights.h"
#include "world.h"
#include "tracking.h"
#include "volume.h"

namespace nimbus {

// Sun (Cycles' distant light): `irradiance` is strength x colour, the
// irradiance on a surface facing the sun; `angle` is the angular diameter.
struct SunLight {
    Vec3 to_light;  // unit vector pointing towards the sun
    RGB irradiance;
    float angle = 0.0f;
    bool normalize = true;  // off: the disk's radiance is the strength itself
    bool visible_camera = false, visible_volume = true;  // Cycles' ray visibility
    float volume_factor = 1.0f;  // scales what volumes receive
    // Derived: cone cosine and the disk's radiance.
    float cos_half = 1.0f;
    RGB radiance;
    void finalize() {
        float half = 0.5f * angle;
        cos_half = std::cos(half);
        float s = std::sin(half);
        radiance = (half > 0.0f && normalize) ? irradiance * (1.0f / (kPi * s * s)) : irradiance;
    }
};

enum class Method { Auto, Delta, Decomposition, Spectral, SpectralDecomposition, WeightedDelta, RayMarching };
enum class SpectralScheme { Max, Average, History, Mis };
enum class ShadowChoice { Auto, TrackLength, Ratio, ResidualRatio, UnbiasedRayMarching, Telescoping };
enum class ScatterChoice { Auto, FreePath, Reservoir };

struct Settings {
    int spp = 16;
    double time_limit = 0.0;  // seconds; > 0 renders progressively until the limit
    int sample_cap = 0;       // progressive: no pass past this many samples per pixel (0: none)
    int sample_offset = 0;    // the first sample index of every pixel (ranges merge exactly)
    double adaptive_threshold = 0.0;  // adaptive sampling's noise threshold (0: off; Cycles' test)
    int adaptive_min_samples = 0;     // samples before a pixel may stop (0: Cycles' automatic rule)
    bool light_passes = true; // keep the light passes (else Combined only)
    bool denoising_passes = false;  // also Denoising Albedo and Normal (one lookup more per camera path that scatters)
    bool reuse_structures = false;  // take alive structures tuned otherwise (finalize_volume)
    int max_bounces = 8;      // Cycles' meaning: up to max_bounces + 1 scattering vertices
    uint64_t seed = 0;
    int threads = 0;  // 0: all cores
    int tile_size = 32;
    int octree_depth = 12;  // caps how fine majorant cells get (1 = one cell per volume), at most 16
    float octree_visit_cost = 0.25f;  // majorant cell step cost in lookups, for the choice of cell size
    bool majorant_thinning = true;     // finer cells for thinning where they pay (MajorantParams::fine)
    Method method = Method::Auto;
    SpectralScheme scheme = SpectralScheme::History;
    ShadowChoice shadow = ShadowChoice::Auto;
    float majorant_scale = 1.0f;  // < 1 makes majorants non-bounding on purpose
    float step = 1.0f;            // ray marching step, voxels
    bool sobol = false;           // structured dimensions from Owen-scrambled Sobol (rng.h)
    ScatterChoice scatter = ScatterChoice::Auto;  // scatter vertices: free path, or reservoir per segment
    bool equiangular = true;      // local lights: also equiangular points, MIS with the free path (equiangular.h)
    bool adjoint_splitting = false;  // adjoint-driven roulette and splitting from a pre-pass (adjoint.h)
    float adjoint_window = 5.0f;     // its weight window's width (upper / lower bound)
    bool film_transparent = false;  // Cycles' Film > Transparent: the background seen straight through is alpha 0
    // The Mist pass (Blender's World > Mist Pass): mist(d) = clamp((d - start) / depth, 0, 1)^falloff
    // at the camera distance d of the camera ray's first real collision (Session, kMistPass).
    bool mist_pass = false;
    float mist_start = 5.0f, mist_depth = 25.0f, mist_falloff = 2.0f;
    // Cryptomatte: per pixel, the share of camera samples whose first real collision lies in
    // each volume description (Session::read_cryptomatte; the add-on names and hashes them).
    bool cryptomatte = false;
};

// What the renderer actually runs, resolved from the settings and the scene
// ("auto" picks the simplest exact model the scene needs).
struct Plan {
    Method method = Method::Delta;
    FreePathConfig free_path;
    ShadowEstimator shadow = ShadowEstimator::Ratio;
    bool spectral = false;  // one path for all channels (else one channel per path if chromatic)
    bool equiangular = false;  // settings.equiangular and a local light reaches the volumes
    bool reservoir = false;    // scatter vertices by reservoir over each segment (sample_segment)
    std::vector<float> equiangular_pick;  // per local light: the probability its equiangular point is drawn
    std::vector<std::string> volume_models;  // per volume, for stats: "grey, decomposition (...)"
};

struct Scene {
    Camera camera;
    std::vector<Volume> volumes;
    std::vector<SunLight> suns;
    std::vector<LocalLight> lights;  // point, spot, area
    RGB world{0.0f};             // constant background radiance
    std::shared_ptr<const EnvironmentMap> environment;  // replaces `world` when given (shared by views)
    Settings settings;
    Plan plan;
    std::vector<std::string> warnings;
    std::vector<std::string> errors;  // one per volume left out (it could not be built), naming it and why
    bool chromatic = false;  // any volume with channel-dependent coefficients
    bool emissive = false;   // any emitter
    bool world_volume = false;  // a medium fills all space: camera rays are tracked past the clip end
    // Surfaces without a volume material, as black holdouts: they end rays, block light and
    // make what a camera ray sees through to them transparent. One Embree scene per kind of
    // ray (Cycles' ray visibility: camera, shadow, volume scatter), shared where the same
    // holdouts take part (null: none).
    enum RayKind { CameraRay, ShadowRay, ScatterRay };
    std::shared_ptr<const MeshBoundary> occluders[3];
    double build_seconds = 0.0;  // majorant structures
    double load_seconds = 0.0;   // reading grids (files or arrays)
    // The scene as built, before its view (camera, settings) was applied: what
    // view_scene starts from (a view that sees nothing drops the volumes from its own copy).
    std::shared_ptr<const Scene> built;
};

std::string method_name(Method m);
Method parse_method(const std::string& name);
std::string scheme_name(SpectralScheme s);
SpectralScheme parse_scheme(const std::string& name);
std::string shadow_name(ShadowEstimator s);
ShadowChoice parse_shadow(const std::string& name);
std::vector<std::string> method_names();

// Resolve the plan (and warn about biased combinations) once volumes are loaded.
void plan_scene(Scene& scene);

}  // namespace nimbus
