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

}  // namespace nimbus
