#include "grid.h"

namespace nimbus {

void DenseGrid::assign(const int lo[3], const int n[3], const float* values, size_t sx, size_t sy, size_t sz) {
    for (int a = 0; a < 3; ++a) {
        origin[a] = lo[a] - 1;
        dims[a] = n[a] + 2;
    }
    data.assign(size_t(dims[0]) * dims[1] * dims[2], 0.0f);
    for (int k = 0; k < n[2]; ++k)
        for (int j = 0; j < n[1]; ++j)
            for (int i = 0; i < n[0]; ++i) {
                float v = values[i * sx + j * sy + k * sz];
                if (!std::isfinite(v)) {
                    ++nonfinite_replaced;
                    v = 0.0f;
                } else if (v < 0.0f) {
                    ++negative_voxels;  // kept: Cycles clamps after interpolation
                }
                data[index(i + 1, j + 1, k + 1)] = v;
            }
}

DenseGrid domain_mask(const std::vector<const DenseGrid*>& grids, float clipping, int padding) {
    DenseGrid m;
    if (grids.empty()) return m;
    int lo[3], hi[3];  // index bounds of the union, plus padding
    for (int a = 0; a < 3; ++a) {
        lo[a] = grids[0]->origin[a];
        hi[a] = grids[0]->origin[a] + grids[0]->dims[a];
        for (const DenseGrid* g : grids) {
            lo[a] = std::min(lo[a], g->origin[a]);
            hi[a] = std::max(hi[a], g->origin[a] + g->dims[a]);
        }
        lo[a] -= padding;
        hi[a] += padding;
    }
    const int n[3] = {hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]};
    std::vector<float> inside(size_t(n[0]) * n[1] * n[2], 0.0f);
    auto idx = [&](int i, int j, int k) { return (size_t(k) * n[1] + j) * n[0] + i; };
    for (const DenseGrid* g : grids)
        for (int k = 0; k < g->dims[2]; ++k)
            for (int j = 0; j < g->dims[1]; ++j)
                for (int i = 0; i < g->dims[0]; ++i) {
                    if (!(std::abs(g->at(i, j, k)) > clipping)) continue;
                    const int x = g->origin[0] + i - lo[0], y = g->origin[1] + j - lo[1], z = g->origin[2] + k - lo[2];
                    for (int dz = -padding; dz <= padding; ++dz)
                        for (int dy = -padding; dy <= padding; ++dy)
                            for (int dx = -padding; dx <= padding; ++dx) inside[idx(x + dx, y + dy, z + dz)] = 1.0f;
                }
    m.assign(lo, n, inside.data(), 1, size_t(n[0]), size_t(n[0]) * n[1]);
    return m;
}

}  // namespace nimbus
