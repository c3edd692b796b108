// Conservative majorant/control structure over a density grid: the array is cut
// into cells of `cell` voxels, and each cell stores the min and max density that
// a trilinear lookup anywhere inside it can return (it reads the voxels of the
// cell plus the one-voxel filter border, so bounds hold up to node borders).
// A 3D DDA walks the cells a ray crosses and hands each segment to a callback,
// in the spirit of pbrt-v4's majorant iterator.
#pragma once
#include <vector>
#include "grid.h"
#include "stats.h"

namespace nimbus {

struct DensityBounds {
    float dmin, dmax;
};

class MajorantGrid {
public:
    MajorantGrid() = default;
    MajorantGrid(const DenseGrid& grid, int cell);

    int cell_size() const { return cell_; }
    const int* cells() const { return n_; }
    const DensityBounds& bounds(int i, int j, int k) const { return b_[(size_t(k) * n_[1] + j) * n_[0] + i]; }
    DensityBounds global() const { return global_; }

    // Walk the segments of the ray p(t) = o + t d (array coordinates, t in world
    // units) inside [tmin, tmax). fn(t0, t1, bounds) returns false to stop early.
    template <class Fn>
    void traverse(Vec3 o, Vec3 d, float tmin, float tmax, Stats& stats, Fn&& fn) const;

private:
    int cell_ = 8;
    int n_[3] = {0, 0, 0};
    float extent_[3] = {0, 0, 0};  // array-space size covered by trilinear support
    std::vector<DensityBounds> b_;
    DensityBounds global_{0, 0};
};

template <class Fn>
void MajorantGrid::traverse(Vec3 o, Vec3 d, float tmin, float tmax, Stats& stats, Fn&& fn) const {
    // Clip to the box [0, extent] where lookups can be non-zero.
    float t0 = tmin, t1 = tmax;
    for (int a = 0; a < 3; ++a) {
        if (d[a] == 0.0f) {
            if (o[a] < 0.0f || o[a] > extent_[a]) return;
            continue;
        }
        float inv = 1.0f / d[a];
        float ta = (0.0f - o[a]) * inv, tb = (extent_[a] - o[a]) * inv;
        if (ta > tb) std::swap(ta, tb);
        t0 = std::max(t0, ta);
        t1 = std::min(t1, tb);
    }
    if (!(t0 < t1)) return;

    const float cs = float(cell_);
    int idx[3], step[3];
    float tnext[3], tdelta[3];
    Vec3 p = o + d * t0;
    for (int a = 0; a < 3; ++a) {
        int c = int(std::floor(p[a] / cs));
        idx[a] = std::min(std::max(c, 0), n_[a] - 1);
        if (d[a] > 0.0f) {
            step[a] = 1;
            tnext[a] = t0 + ((idx[a] + 1) * cs - p[a]) / d[a];
            tdelta[a] = cs / d[a];
        } else if (d[a] < 0.0f) {
            step[a] = -1;
            tnext[a] = t0 + (idx[a] * cs - p[a]) / d[a];
            tdelta[a] = -cs / d[a];
        } else {
            step[a] = 0;
            tnext[a] = kInf;
            tdelta[a] = kInf;
        }
    }
    float t = t0;
    while (t < t1) {
        int a = (tnext[0] < tnext[1]) ? (tnext[0] < tnext[2] ? 0 : 2) : (tnext[1] < tnext[2] ? 1 : 2);
        float tend = std::min(tnext[a], t1);
        ++stats.node_visits;
        if (tend > t && !fn(t, tend, bounds(idx[0], idx[1], idx[2]))) return;
        t = tend;
        idx[a] += step[a];
        if (idx[a] < 0 || idx[a] >= n_[a]) return;
        tnext[a] += tdelta[a];
    }
}

}  // namespace nimbus
