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
                    // Cycles reads grids with one-tap stochastic trilinear lookups and
                    // clamps each value: in expectation, the voxels are clamped.
                    ++negative_voxels;
                    v = 0.0f;
                }
                data[index(i + 1, j + 1, k + 1)] = v;
            }
}

DenseGrid domain_mask(const std::vector<const DenseGrid*>& grids, float clipping, int padding) {
    int lo[3] = {INT32_MAX, INT32_MAX, INT32_MAX}, hi[3] = {INT32_MIN, INT32_MIN, INT32_MIN};
    for (const DenseGrid* g : grids)
        for (int k = 0; k < g->dims[2]; ++k)
            for (int j = 0; j < g->dims[1]; ++j)
                for (int i = 0; i < g->dims[0]; ++i) {
                    if (!(std::abs(g->at(i, j, k)) > clipping)) continue;
                    const int idx[3] = {g->origin[0] + i, g->origin[1] + j, g->origin[2] + k};
                    for (int a = 0; a < 3; ++a) {
                        lo[a] = std::min(lo[a], idx[a]);
                        hi[a] = std::max(hi[a], idx[a]);
                    }
                }
    DenseGrid m;
    if (lo[0] > hi[0]) {  // nothing above the clipping value: an empty domain
        const int z[3] = {0, 0, 0}, one[3] = {1, 1, 1};
        const float zero = 0.0f;
        m.assign(z, one, &zero, 1, 1, 1);
        return m;
    }
    int start[3], n[3];
    for (int a = 0; a < 3; ++a) {
        start[a] = lo[a] - padding;
        n[a] = hi[a] - lo[a] + 1 + 2 * padding;
    }
    std::vector<float> ones(size_t(n[0]) * n[1] * n[2], 1.0f);
    m.assign(start, n, ones.data(), 1, size_t(n[0]), size_t(n[0]) * n[1]);
    return m;
}

}  // namespace nimbus
