// A heterogeneous volume: one density grid, placed in the world by an affine map,
// with Principled Volume coefficients. Extinction and scattering are
// density(x) times per-channel constants, so one scalar grid bounds every channel.
#pragma once
#include <memory>
#include <string>
#include "grid.h"
#include "octree.h"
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

struct Volume {
    std::string name;
    DenseGrid grid;
    Octree octree;          // majorant / control hierarchy
    Affine world_to_array;  // world -> array coordinates of `grid`
    Affine array_to_world;
    Coefficients coeff;
    float voxel_length = 1.0f;  // world length of one voxel (geometric mean over axes)
    double build_seconds = 0.0;

    // Density at array coordinates (clamped at zero after interpolation, as Cycles).
    float density(Vec3 pa) const { return std::max(grid.trilinear(pa), 0.0f); }
};

// Build the derived data (hierarchy, inverse transform) once the grid, its
// index->world map and the coefficients are set.
void finalize_volume(Volume& v, const Affine& index_to_world, int octree_depth, float visit_cost);

}  // namespace nimbus
