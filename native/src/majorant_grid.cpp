#include "majorant_grid.h"

namespace nimbus {

MajorantGrid::MajorantGrid(const DenseGrid& grid, int cell) : cell_(std::max(1, cell)) {
    for (int a = 0; a < 3; ++a) {
        extent_[a] = float(grid.dims[a] - 1);
        n_[a] = std::max(1, (grid.dims[a] - 1 + cell_ - 1) / cell_);
    }
    b_.assign(size_t(n_[0]) * n_[1] * n_[2], DensityBounds{0, 0});
    global_ = {INFINITY, 0.0f};
    for (int ck = 0; ck < n_[2]; ++ck)
        for (int cj = 0; cj < n_[1]; ++cj)
            for (int ci = 0; ci < n_[0]; ++ci) {
                // Lookups at p in [c*cell, (c+1)*cell] read voxels floor(p) and floor(p)+1.
                int lo[3] = {ci * cell_, cj * cell_, ck * cell_};
                int hi[3];
                int c3[3] = {ci, cj, ck};
                for (int a = 0; a < 3; ++a) hi[a] = std::min((c3[a] + 1) * cell_ + 1, grid.dims[a] - 1);
                float mn = INFINITY, mx = 0.0f;
                for (int k = lo[2]; k <= hi[2]; ++k)
                    for (int j = lo[1]; j <= hi[1]; ++j)
                        for (int i = lo[0]; i <= hi[0]; ++i) {
                            float v = grid.at(i, j, k);
                            mn = std::min(mn, v);
                            mx = std::max(mx, v);
                        }
                // Density is clamped at zero after interpolation.
                DensityBounds b{std::max(mn, 0.0f), std::max(mx, 0.0f)};
                b_[(size_t(ck) * n_[1] + cj) * n_[0] + ci] = b;
                global_.dmin = std::min(global_.dmin, b.dmin);
                global_.dmax = std::max(global_.dmax, b.dmax);
            }
}

}  // namespace nimbus
