#include "octree.h"
#include <cmath>

namespace nimbus {

Octree::Octree(const DenseGrid& g, const OctreeParams& p) {
    auto check = [&] {
        if (p.progress) p.progress->check();
    };
    // Pyramid level 0: cell (i,j,k) spans voxels i..i+1 (what a trilinear lookup
    // inside it reads; a nearest-voxel lookup reads voxel i, one of them).
    std::array<int, 3> cd{std::max(1, g.dims[0] - 1), std::max(1, g.dims[1] - 1), std::max(1, g.dims[2] - 1)};
    const std::array<int, 3> cd0 = cd;
    std::vector<DensityBounds> level(size_t(cd[0]) * cd[1] * cd[2]);
    for (int k = 0; k < cd[2]; ++k) {
        check();
        for (int j = 0; j < cd[1]; ++j)
            for (int i = 0; i < cd[0]; ++i) {
                float mn = INFINITY, mx = -INFINITY;
                for (int c = 0; c < 8; ++c) {
                    int x = std::min(i + (c & 1), g.dims[0] - 1), y = std::min(j + ((c >> 1) & 1), g.dims[1] - 1),
                        z = std::min(k + ((c >> 2) & 1), g.dims[2] - 1);
                    float v = g.at(x, y, z);
                    mn = std::min(mn, v);
                    mx = std::max(mx, v);
                }
                // Density is clamped at zero after interpolation.
                level[(size_t(k) * cd[1] + j) * cd[0] + i] = {std::max(mn, 0.0f), std::max(mx, 0.0f)};
            }
    }
    pyramid_.push_back(std::move(level));
    pyramid_dims_.push_back(cd);
    while (cd[0] > 1 || cd[1] > 1 || cd[2] > 1) {
        std::array<int, 3> nd{(cd[0] + 1) / 2, (cd[1] + 1) / 2, (cd[2] + 1) / 2};
        const auto& prev = pyramid_.back();
        std::vector<DensityBounds> next(size_t(nd[0]) * nd[1] * nd[2]);
        for (int k = 0; k < nd[2]; ++k) {
            check();
            for (int j = 0; j < nd[1]; ++j)
                for (int i = 0; i < nd[0]; ++i) {
                    DensityBounds b{INFINITY, -INFINITY};
                    bool outside = false;  // part of the node lies beyond the data: density 0 there
                    for (int c = 0; c < 8; ++c) {
                        int x = 2 * i + (c & 1), y = 2 * j + ((c >> 1) & 1), z = 2 * k + ((c >> 2) & 1);
                        if (x >= cd[0] || y >= cd[1] || z >= cd[2]) {
                            outside = true;
                            continue;
                        }
                        const DensityBounds& s = prev[(size_t(z) * cd[1] + y) * cd[0] + x];
                        b.dmin = std::min(b.dmin, s.dmin);
                        b.dmax = std::max(b.dmax, s.dmax);
                    }
                    if (outside) b.dmin = 0.0f;
                    next[(size_t(k) * nd[1] + j) * nd[0] + i] = b;
                }
        }
        pyramid_.push_back(std::move(next));
        pyramid_dims_.push_back(nd);
        cd = nd;
    }

    float ext = 1.0f;
    for (int a = 0; a < 3; ++a) {
        extent_[a] = float(std::max(1, g.dims[a] - 1));
        ext = std::max(ext, extent_[a]);
    }
    root_size_ = std::exp2(std::ceil(std::log2(ext)));
    OctreeParams params = p;
    params.max_depth = std::min(std::max(1, p.max_depth), kMaxDepth);
    // Memory and build-time guard for extreme media (the cost model would
    // refine optically huge gradients far below a voxel): a few nodes per cell.
    const size_t cells = size_t(cd0[0]) * cd0[1] * cd0[2];
    params.max_nodes = std::min(p.max_nodes, std::max<size_t>(size_t(1) << 16, 4 * cells));
    nodes_.reserve(1024);
    nodes_.resize(1);
    const float lo[3] = {0, 0, 0};
    build(g, 0, lo, root_size_, 1, params);

    // Statistics over leaves, clipped to the data extent.
    for (const Leaf& l : leaf_list()) {
        ++leaves_;
        double vol = 1.0;
        for (int a = 0; a < 3; ++a) vol *= std::max(0.0f, std::min(l.hi[a], extent_[a]) - std::max(l.lo[a], 0.0f));
        sum_min_ += vol * l.b.dmin;
        sum_max_ += vol * l.b.dmax;
        depth_ = std::max(depth_, int(std::lround(std::log2(root_size_ / (l.hi[0] - l.lo[0])))) + 1);
    }
}

DensityBounds Octree::bounds(const DenseGrid& g, const float lo[3], float size, bool nearest) const {
    if (size >= 1.0f) {
        int level = int(std::lround(std::log2(size)));
        if (level >= int(pyramid_.size())) return pyramid_.back()[0];  // the root covers all data
        const auto& d = pyramid_dims_[level];
        int idx[3];
        for (int a = 0; a < 3; ++a) {
            idx[a] = int(lo[a] / size);
            if (idx[a] >= d[a]) return {0.0f, 0.0f};  // beyond the data: empty
        }
        return pyramid_[level][(size_t(idx[2]) * d[1] + idx[1]) * d[0] + idx[0]];
    }
    // A sub-voxel node lies inside one cell [i, i+1)^3: a nearest-voxel lookup
    // returns voxel i everywhere in it (the trilinear range below would miss
    // it: the patch can be far below voxel i away from its corner).
    if (nearest) {
        const float v = g.at(int(lo[0]), int(lo[1]), int(lo[2]));
        return {std::max(v, 0.0f), std::max(v, 0.0f)};
    }
    // Inside one voxel cell the lookup is a single trilinear patch: its range
    // over a sub-box is attained at the sub-box corners.
    DensityBounds b{INFINITY, -INFINITY};
    for (int c = 0; c < 8; ++c) {
        Vec3 q{lo[0] + ((c & 1) ? size : 0.0f), lo[1] + ((c & 2) ? size : 0.0f), lo[2] + ((c & 4) ? size : 0.0f)};
        float v = g.trilinear(q);
        b.dmin = std::min(b.dmin, v);
        b.dmax = std::max(b.dmax, v);
    }
    return {std::max(b.dmin, 0.0f), std::max(b.dmax, 0.0f)};
}

// Expected cost, in lookups, of a ray that crosses this node. A ray crossing a
// cube crosses each of its 8 children with probability 1/4 (surface areas).
// In a leaf, lookups are only needed for the residual above the node's
// minimum (the control is sampled in closed form, and constant nodes are never
// looked up by any tracker), so a leaf costs sigma_max * (dmax - dmin) *
// (mean chord = 2/3 edge) lookups plus its visit. A node is split when its
// children's optimal cost is lower.
double Octree::build(const DenseGrid& g, int node, const float lo[3], float size, int depth, const OctreeParams& p) {
    if (p.progress && (++build_calls_ & 1023) == 0) p.progress->check();  // ~1024 nodes: well under a millisecond
    const DensityBounds b = bounds(g, lo, size, p.nearest);
    nodes_[node].b = b;
    nodes_[node].first_child = -1;
    const double chord = (2.0 / 3.0) * size * p.world_scale;
    const double residual = p.sigma_max * (b.dmax - b.dmin) * chord;
    const double leaf_cost = p.visit_cost + residual;
    // Children add at least one expected visit (two visits instead of one):
    // skip splitting when even residual-free children would not pay.
    const double max_gain = residual;
    // Sub-voxel nodes stop at 1/8 voxel: below that the trilinear patch is
    // nearly linear and bounds hardly tighten.
    if (depth >= p.max_depth || size <= 0.125f || max_gain < 2.0 * p.visit_cost || nodes_.size() + 8 > p.max_nodes)
        return leaf_cost;
    const int first = int(nodes_.size());
    nodes_.resize(first + 8);
    nodes_[node].first_child = first;
    const float half = 0.5f * size;
    double split_cost = p.visit_cost;
    for (int c = 0; c < 8; ++c) {
        const float clo[3] = {lo[0] + ((c & 1) ? half : 0.0f), lo[1] + ((c & 2) ? half : 0.0f),
                              lo[2] + ((c & 4) ? half : 0.0f)};
        split_cost += 0.25 * build(g, first + c, clo, half, depth + 1, p);
    }
    if (split_cost < leaf_cost) return split_cost;
    nodes_.resize(first);  // children and all their descendants were appended after `first`
    nodes_[node].first_child = -1;
    return leaf_cost;
}

void Octree::collect(int node, const float lo[3], float size, std::vector<Leaf>& out) const {
    const OctreeNode& n = nodes_[node];
    if (n.first_child < 0) {
        Leaf l;
        for (int a = 0; a < 3; ++a) {
            l.lo[a] = lo[a];
            l.hi[a] = lo[a] + size;
        }
        l.b = n.b;
        out.push_back(l);
        return;
    }
    const float half = 0.5f * size;
    for (int c = 0; c < 8; ++c) {
        const float clo[3] = {lo[0] + ((c & 1) ? half : 0.0f), lo[1] + ((c & 2) ? half : 0.0f),
                              lo[2] + ((c & 4) ? half : 0.0f)};
        collect(n.first_child + c, clo, half, out);
    }
}

std::vector<Octree::Leaf> Octree::leaf_list() const {
    std::vector<Leaf> out;
    const float lo[3] = {0, 0, 0};
    if (!nodes_.empty()) collect(0, lo, root_size_, out);
    return out;
}

OctreeWalker::OctreeWalker(const Octree& tree, Vec3 o, Vec3 d, float tmin, float tmax) : tree_(&tree), o_(o), d_(d) {
    // Clip to the data box [0, extent]: outside it every lookup is zero.
    float t0 = tmin, t1 = tmax;
    const float* ext = tree.extent();
    for (int a = 0; a < 3; ++a) {
        if (d[a] == 0.0f) {
            if (o[a] < 0.0f || o[a] > ext[a]) t1 = -1.0f;
            continue;
        }
        float inv = 1.0f / d[a];
        float ta = (0.0f - o[a]) * inv, tb = (ext[a] - o[a]) * inv;
        if (ta > tb) std::swap(ta, tb);
        t0 = std::max(t0, ta);
        t1 = std::min(t1, tb);
    }
    t0_ = t0;
    t1_ = t1;
}

void OctreeWalker::push(int node, const float lo[3], float size, float t0, float t1, Stats& stats) {
    ++stats.node_visits;
    Frame& f = stack_[++top_];
    const OctreeNode& n = tree_->nodes()[node];
    f.node = node;
    f.t = t0;
    f.t1 = t1;
    f.leaf = n.first_child < 0;
    f.b = n.b;
    f.size = size;
    for (int a = 0; a < 3; ++a) f.lo[a] = lo[a];
    if (f.leaf) return;
    f.child = 0;
    for (int a = 0; a < 3; ++a) {
        float mid = lo[a] + 0.5f * size;
        f.tm[a] = d_[a] != 0.0f ? (mid - o_[a]) / d_[a] : INFINITY;
        // Which half the ray is in at t0, decided from the crossing time so that
        // it agrees with the exits computed in next().
        bool upper = d_[a] > 0.0f ? f.tm[a] <= t0 : (d_[a] < 0.0f ? f.tm[a] > t0 : o_[a] >= mid);
        if (upper) f.child |= uint8_t(1u << a);
    }
}

bool OctreeWalker::next(float& t0, float& t1, DensityBounds& b, Stats& stats) {
    if (!started_) {
        started_ = true;
        if (!(t0_ < t1_)) return false;
        const float lo[3] = {0, 0, 0};
        push(0, lo, tree_->root_size(), t0_, t1_, stats);
    }
    while (top_ >= 0) {
        Frame& f = stack_[top_];
        if (f.leaf) {
            t0 = f.t;
            t1 = f.t1;
            b = f.b;
            --top_;
            if (t1 > t0) return true;
            continue;
        }
        if (!(f.t < f.t1)) {
            --top_;
            continue;
        }
        float te = f.t1;
        int axis = -1;
        for (int a = 0; a < 3; ++a) {
            bool upper = (f.child >> a) & 1;
            bool crosses = (d_[a] > 0.0f && !upper) || (d_[a] < 0.0f && upper);
            if (crosses && f.tm[a] < te) {
                te = f.tm[a];
                axis = a;
            }
        }
        te = std::max(te, f.t);
        const float start = f.t;
        const uint8_t c = f.child;
        const float half = 0.5f * f.size;
        const float clo[3] = {f.lo[0] + ((c & 1) ? half : 0.0f), f.lo[1] + ((c & 2) ? half : 0.0f),
                              f.lo[2] + ((c & 4) ? half : 0.0f)};
        const int child_node = tree_->nodes()[f.node].first_child + c;
        if (axis >= 0) {
            f.t = te;
            f.child = uint8_t(c ^ (1u << axis));
        } else {
            f.t = f.t1;
        }
        if (te > start) push(child_node, clo, half, start, te, stats);
    }
    return false;
}

}  // namespace nimbus
