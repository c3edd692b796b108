#include "grid.h"
#include <cstring>
#include <stdexcept>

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

DenseGrid domain_mask(const std::vector<PlacedGrid>& grids, const Affine& mask_index_to_world, float clipping,
                      int padding, const BuildProgress* progress) {
    // Cells [lo, hi] (inclusive) of the mask, in its index space.
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    const Affine world_to_mask = mask_index_to_world.inverse();
    for (const PlacedGrid& pg : grids) {
        const DenseGrid* g = pg.grid;
        int glo[3] = {INT32_MAX, INT32_MAX, INT32_MAX}, ghi[3] = {INT32_MIN, INT32_MIN, INT32_MIN};
        for (int k = 0; k < g->dims[2]; ++k) {
            if (progress) progress->check();
            for (int j = 0; j < g->dims[1]; ++j)
                for (int i = 0; i < g->dims[0]; ++i) {
                    if (!(std::abs(g->at(i, j, k)) > clipping)) continue;
                    const int idx[3] = {g->origin[0] + i, g->origin[1] + j, g->origin[2] + k};
                    for (int a = 0; a < 3; ++a) {
                        glo[a] = std::min(glo[a], idx[a]);
                        ghi[a] = std::max(ghi[a], idx[a]);
                    }
                }
        }
        if (glo[0] > ghi[0]) continue;  // nothing above the clipping value
        if (std::memcmp(pg.index_to_world.m, mask_index_to_world.m, sizeof pg.index_to_world.m) == 0) {
            for (int a = 0; a < 3; ++a) {
                lo[a] = std::min(lo[a], double(glo[a] - padding));
                hi[a] = std::max(hi[a], double(ghi[a] + padding));
            }
            continue;
        }
        // Another transform: the box's corners in the mask's index space, rounded
        // outwards to cells (a small tolerance keeps aligned grids exact).
        const Affine to_mask = world_to_mask * pg.index_to_world;
        double clo[3] = {1e300, 1e300, 1e300}, chi[3] = {-1e300, -1e300, -1e300};
        for (int c = 0; c < 8; ++c) {
            Vec3 p(float((c & 1) ? ghi[0] + padding + 1 : glo[0] - padding),
                   float((c & 2) ? ghi[1] + padding + 1 : glo[1] - padding),
                   float((c & 4) ? ghi[2] + padding + 1 : glo[2] - padding));
            const Vec3 q = to_mask.point(p);
            const double qa[3] = {q.x, q.y, q.z};
            for (int a = 0; a < 3; ++a) {
                clo[a] = std::min(clo[a], qa[a]);
                chi[a] = std::max(chi[a], qa[a]);
            }
        }
        for (int a = 0; a < 3; ++a) {
            if (!std::isfinite(clo[a]) || !std::isfinite(chi[a]) || std::abs(clo[a]) > 1e9 || std::abs(chi[a]) > 1e9)
                throw std::runtime_error("the grids' transforms place their boxes too far apart for one domain");
            lo[a] = std::min(lo[a], std::floor(clo[a] + 1e-3));
            hi[a] = std::max(hi[a], std::ceil(chi[a] - 1e-3) - 1.0);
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
    double cells = 1.0;
    for (int a = 0; a < 3; ++a) {
        start[a] = int(lo[a]);
        n[a] = int(hi[a] - lo[a] + 1);
        cells *= n[a];
    }
    if (cells > 2.0e9)
        throw std::runtime_error("its domain spans " + std::to_string(int64_t(cells)) +
                                 " voxels, more than Nimbus can hold densely");
    std::vector<float> ones(size_t(n[0]) * n[1] * n[2], 1.0f);
    m.assign(start, n, ones.data(), 1, size_t(n[0]), size_t(n[0]) * n[1]);
    return m;
}

}  // namespace nimbus
