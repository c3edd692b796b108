#include "volume.h"
#include <chrono>
#include <stdexcept>

namespace nimbus {

Coefficients principled_coefficients(const PrincipledVolume& p) {
    Coefficients c;
    float d = std::max(p.density, 0.0f);
    for (int i = 0; i < 3; ++i) {
        float col = std::max(p.color[i], 0.0f);
        float absorb = std::max(1.0f - col, 0.0f) *
                       std::max(1.0f - std::sqrt(std::max(p.absorption_color[i], 0.0f)), 0.0f);
        c.sigma_s[i] = col * d;
        c.sigma_t[i] = (col + absorb) * d;
    }
    // Henyey-Greenstein is undefined at |g| = 1; Cycles clamps likewise.
    c.g = std::min(std::max(p.anisotropy, -0.999f), 0.999f);
    return c;
}

void finalize_volume(Volume& v, const Affine& index_to_world, int octree_depth, float visit_cost) {
    // array coordinate a = index - origin  =>  index = a + origin
    Affine shift;
    for (int i = 0; i < 3; ++i) shift.m[i][3] = float(v.grid.origin[i]);
    v.array_to_world = index_to_world * shift;
    double det = v.array_to_world.det3();
    if (!(std::abs(det) > 1e-30) || !std::isfinite(det))
        throw std::runtime_error("volume '" + v.name + "' has a degenerate (zero-scale) transform");
    v.world_to_array = v.array_to_world.inverse();
    v.voxel_length = float(std::cbrt(std::abs(det)));
    OctreeParams p;
    p.max_depth = octree_depth;
    p.visit_cost = visit_cost;
    p.sigma_max = v.coeff.sigma_t.max();
    p.world_scale = v.voxel_length;
    auto t0 = std::chrono::steady_clock::now();
    v.octree = Octree(v.grid, p);
    v.build_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace nimbus
