// A heterogeneous volume: one density grid, placed in the world by an affine map,
// with Principled Volume coefficients. Extinction and scattering are
// density(x) times per-channel constants, so one scalar grid bounds every channel.
#pragma once
#include <memory>
#include <string>
#include "grid.h"
#include "octree.h"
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
    float rate = 1.0f;    // tentative collisions, at least, where it may emit: per voxel until
                          // finalize_volume, per world unit after
    // Emission where the mask or every voxel around has this value.
    RGB at(float value) const {
        if (kind == Domain) return value > 0.5f ? radiance : RGB(0.0f);
        const float T = temperature * std::max(value, 0.0f);
        return T > 0.0f ? blackbody_emission(T, intensity, tint) * weight : RGB(0.0f);
    }
};

struct Volume {
    std::string name;
    DenseGrid grid;
    Octree octree;          // majorant / control hierarchy
    Affine world_to_array;  // world -> array coordinates of `grid`
    Affine array_to_world;
    Coefficients coeff;
    bool nearest = false;  // a domain mask: read cell floor(p), not trilinear
    Emitter emitter;  // kind != None: this entry only emits (its grid is a domain mask or temperatures)
    float voxel_length = 1.0f;  // world length of one voxel (geometric mean over axes)
    double build_seconds = 0.0;

    // Density at array coordinates (voxels are clamped to >= 0 on load, as Cycles' lookups clamp them).
    float density(Vec3 pa) const { return nearest ? grid.cell(pa) : grid.trilinear(pa); }
    bool emits() const { return emitter.kind != Emitter::None; }
    // Principled Volume's Color Attribute: scattering and absorption per unit
    // density vary with a colour grid a. In expectation over Cycles' one-tap
    // lookups (independent for density and colour): sigma_s = d rho S, sigma_a =
    // d rho (k - G), with S = c a and G = k - k max(1 - c a, 0) interpolated per
    // channel (G is zero where the colour grid is, so outside it the absorption is
    // d rho k, as Cycles reads a = 0 there). `coeff` then holds upper bounds.
    std::vector<DenseGrid> colour;  // S r,g,b then G r,g,b (empty: constant coefficients)
    Affine colour_map;              // array coordinates of `grid` -> of the colour grids (each grid has its transform)
    float colour_scale = 1.0f;      // d
    RGB colour_k{0.0f};
    bool colored() const { return !colour.empty(); }
    void colour_at(Vec3 pa, RGB& st, RGB& ss) const {
        const Vec3 q = colour_map.point(pa);
        RGB S, K;
        for (int c = 0; c < 3; ++c) {
            S[c] = colour[c].trilinear(q);
            K[c] = colour_k[c] - colour[3 + c].trilinear(q);
        }
        ss = S * colour_scale;
        st = (S + K) * colour_scale;
    }
    // Cycles reads attributes with one-tap stochastic trilinear lookups, so in
    // expectation it interpolates the emission of the voxels, not the
    // temperature (T^4 is far from linear): the per-voxel emission is baked.
    std::vector<float> emission_rgb;  // Temperature emitters: emission per voxel, RGB, grid layout
    void bake_emission(const BuildProgress* progress = nullptr);
    RGB emission(Vec3 pa) const {
        if (emitter.kind == Emitter::Domain) return emitter.at(grid.cell(pa));
        return trilinear_rgb(pa);
    }
    RGB trilinear_rgb(Vec3 p) const;
};

// Build the derived data (hierarchy, inverse transform) once the grid, its
// index->world map and the coefficients are set. `progress` (optional) is
// checked for cancel during the long loops.
void finalize_volume(Volume& v, const Affine& index_to_world, int octree_depth, float visit_cost,
                     const BuildProgress* progress = nullptr);

}  // namespace nimbus
