#include "volume.h"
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

void finalize_volume(Volume& v, const Affine& index_to_world, int cell_size) {
    // array coordinate a = index - origin  =>  index = a + origin
    Affine shift;
    for (int i = 0; i < 3; ++i) shift.m[i][3] = float(v.grid.origin[i]);
    v.array_to_world = index_to_world * shift;
    double det = v.array_to_world.det3();
    if (!(std::abs(det) > 1e-30) || !std::isfinite(det))
        throw std::runtime_error("volume '" + v.name + "' has a degenerate (zero-scale) transform");
    v.world_to_array = v.array_to_world.inverse();
    v.majorants = MajorantGrid(v.grid, cell_size);
}

}  // namespace nimbus
