// A heterogeneous volume: one density grid, placed in the world by an affine map,
// with Principled Volume coefficients. Extinction and scattering are
// density(x) times per-channel constants, so one scalar grid bounds every channel.
#pragma once
#include <map>
#include <memory>
#include <optional>
#include <string>
#include "grid.h"
#include "majorant.h"
#include "mesh_boundary.h"
#include "progress.h"
#include "vecmath.h"

namespace nimbus {

// Per-unit-density coefficients with the formulas of Cycles'
// svm_node_principled_volume: sigma_s = Color, sigma_t = Color +
// max(1 - Color, 0) * max(1 - sqrt(Absorption Color), 0).
struct PrincipledVolume {
    float density = 1.0f;  // Density input (times any object density scale)
    RGB color{0.5f, 0.5f, 0.5f};
    RGB absorption_color{0.0f, 0.0f, 0.0f};
    float anisotropy = 0.0f;
};

struct Coefficients {
    RGB sigma_t, sigma_s;  // per unit of grid density
    float g = 0.0f;
    bool grey() const { return sigma_t.is_grey() && sigma_s.is_grey(); }
};
Coefficients principled_coefficients(const PrincipledVolume& p);

// Cycles' blackbody colour (Rec.709, the fit of svm_math_blackbody_color_rec709;
// components may be negative outside Rec.709's gamut, as there).
RGB blackbody_rec709(float kelvin);
// Principled Volume's blackbody emission for temperature T (kelvin):
// tint * sigma_SB * 1e-6 / pi * mix(1, T^4, intensity) * colour(T).
RGB blackbody_emission(float kelvin, float intensity, const RGB& tint);

// Volume emission. Cycles evaluates emission wherever it shades the volume,
// independent of density, so an emitter is a field of its own: a constant
// radiance inside the volume's domain (Emission Strength x Color, or a
// blackbody of constant temperature), or the blackbody of a temperature grid.
// It adds no extinction; tracking collects it at tentative collisions, whose
// rate inside emitting regions is raised to at least `rate` so that regions
// without density still get samples (Cycles' majorant is max(sigma, emission)
// for the same reason).
struct Emitter {
    enum Kind { None, Domain, Temperature } kind = None;
    RGB radiance{0.0f};  // Domain: emitted radiance per unit length inside the domain
    float temperature = 1000.0f, intensity = 1.0f;  // Temperature: T = temperature * max(grid, 0)
    RGB tint{1.0f};
    float weight = 1.0f;  // Cycles' object density factor, which scales emission too
    float rate = 1.0f;    // tentative collisions, at least, where it emits most: per voxel until
                          // finalize_volume, per world unit after
    float peak = 0.0f;    // (finalize_volume) the largest emission channel at the grid's largest value
    // Emission where the domain or every voxel around has this value.
    RGB at(float value) const {
        if (kind == Domain) return value > 0.5f ? radiance : RGB(0.0f);
        const float T = temperature * std::max(value, 0.0f);
        return T > 0.0f ? blackbody_emission(T, intensity, tint) * weight : RGB(0.0f);
    }
    // The collision rate where the values are at most vmax: `rate` scaled by the emission
    // there against the peak (a tighter emission majorant per cell). Any rate > 0 where the
    // emission may be non-zero keeps the collision estimator unbiased; a rate in proportion
    // to the emission puts the lookups where the emission is (a fire's cool smoke needs
    // few, its core many). kMinShare keeps it from rounding to 0 where a cell may emit.
    float rate_at(float vmax) const {
        if (!(peak > 0.0f)) return rate;
        return rate * std::min(1.0f, std::max(at(vmax).max_abs() / peak, kMinShare));
    }
    static constexpr float kMinShare = 1.0f / 1024.0f;
};

// Where the world volume's stretch of a ray to infinity ends: far enough that nothing passes
// (any extinction > 1e-28 per unit is opaque over it), finite so that a channel without
// extinction gives 0 x length = 0. Also the world volume's mean chord.
constexpr float kWorldEnd = 1e30f;

struct Volume {
    std::string name;
    GridPtr grid;    // density (or an emitter's temperatures); null for a domain (`box`)
    IndexBox box;    // a domain's cells in its index space (nearest reads: 1 inside, 0 outside)
    // A mesh domain: the medium is `box` (the mesh's bounding box), or `grid` where it has
    // fields sampled inside it, cut to the mesh's inside, which the segment stream finds
    // along each ray. Null for volume objects and the world.
    std::shared_ptr<const MeshBoundary> boundary;
    // The world volume (the world's Volume output): fills all space; its box (one voxel of one
    // world unit) and majorants are placeholders with its value.
    bool everywhere = false;
    int object = -1;  // index of its description in the scene's `volumes` (Cryptomatte); -1: the world
    std::shared_ptr<const Majorants> majorants;  // majorant / control structure (shared by equal volumes)
    Affine world_to_index, index_to_world;
    Coefficients coeff;
    Emitter emitter;  // kind != None: this entry only emits (its grid is a domain or temperatures)
    float voxel_length = 1.0f;  // world length of one voxel (geometric mean over axes)
    // World length of the mean chord of the data box (4 volume / surface): how far a ray
    // crossing the volume typically runs inside it.
    float mean_chord = 1.0f;
    // The majorant's optical depth along that chord, at its mean over the data box (largest
    // channel): how thick the volume is to a ray through it (plan_scene's choice of scatter).
    double depth_across = 0.0;
    double build_seconds = 0.0;

    bool nearest() const { return !grid; }
    // One value wherever the medium is, with exact bounds (all control): a mesh domain without
    // sampled fields, or the world volume. Reads at arbitrary points must test the mesh.
    bool homogeneous() const { return (boundary || everywhere) && !grid && !colour; }
    bool emits() const { return emitter.kind != Emitter::None; }
    const Majorants& maj() const { return *majorants; }
    // Principled Volume's Color Attribute: scattering and absorption per unit density
    // vary with a colour grid a. In expectation over Cycles' one-tap lookups
    // (independent for density and colour): sigma_s = d rho S, sigma_a = d rho (k - G),
    // with S = c a and G = k - k max(1 - c a, 0) interpolated per channel from the
    // voxels' values (G is zero outside the colour grid, so there the absorption is
    // d rho k, as Cycles reads a = 0). Evaluated from the shared colour grid at lookup
    // time; `coeff` then holds upper bounds.
    GridPtr colour;      // vector grid (a scalar grid: grey colour)
    Affine colour_map;   // index space of `grid` -> of the colour grid (each grid has its transform)
    RGB colour_c{0.0f}, colour_k{0.0f};
    float colour_scale = 1.0f;  // d
    bool colored() const { return colour != nullptr; }
    bool in_box(Vec3 p) const {
        return everywhere || (p.x >= float(box.lo[0]) && p.x < float(box.hi[0] + 1) && p.y >= float(box.lo[1]) &&
                              p.y < float(box.hi[1] + 1) && p.z >= float(box.lo[2]) && p.z < float(box.hi[2] + 1));
    }
};

// Reads one volume's grids along a ray: NanoVDB accessors that keep their cached
// path between lookups, so make one per ray (or thread) and reuse it.
class VolumeReader {
public:
    explicit VolumeReader(const Volume& v) : v_(&v) {
        if (v.grid && v.grid->is_scalar()) d_.emplace(*v.grid);
        if (v.colour && v.colour->is_scalar()) cs_.emplace(*v.colour);
        if (v.colour && v.colour->vector) cv_.emplace(*v.colour->vector);
    }

    // Density at index coordinates p (voxels are clamped to >= 0 on load, as Cycles' lookups clamp them).
    float density(Vec3 p) const { return d_ ? d_->trilinear(p) : (v_->in_box(p) ? 1.0f : 0.0f); }
    // Extinction and scattering per unit density at p (a colour grid's volume).
    void colour_at(Vec3 p, RGB& st, RGB& ss) const;
    RGB emission(Vec3 p) const;

private:
    const Volume* v_;
    std::optional<ScalarReader> d_, cs_;
    std::optional<VectorReader> cv_;
};

// Majorant structures already built in this scene, keyed on what they are built from,
// so that instances of one grid share theirs.
struct MajorantCache {
    struct Key {
        const void* source;  // the grid, or null for a box
        int box[6];
        float sigma_max, world_scale, visit_cost;
        int max_depth;
        bool control, choose, fine;
        bool operator<(const Key& o) const;
    };
    std::map<Key, std::shared_ptr<const Majorants>> built;
};

// How a volume's majorant structure is tuned: for delta-like methods (sigma max), for a
// control (decomposition: sigma (max - min)), or for whichever costs less (auto).
enum class Tuning { Plain, Control, Choose };

// Majorant structures built in this process so far (a structure shared by instances
// counts once): tests and the benchmark count rebuilds with it.
uint64_t majorant_builds();

// Build the derived data (majorants, inverse transform) once the grid, its
// index->world map and the coefficients are set. `progress` (optional) is checked for
// cancel during the long loops. `any_tuning`: where no structure alive in the process matches exactly, take one of the same
// grid built for another extinction or control (still conservative: bounds are in density
// units; only its cell size was chosen for those). An edit in the viewport then builds
// nothing, but the structure depends on what was alive: final renders leave it off.
void finalize_volume(Volume& v, const Affine& index_to_world, int max_depth, float visit_cost, Tuning tuning,
                     MajorantCache& cache, const BuildProgress* progress = nullptr, bool any_tuning = false,
                     bool thinning = false);

}  // namespace nimbus
