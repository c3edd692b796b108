// Majorant/control hierarchy: an adaptive octree over a density grid. Each node
// stores the min and max density a trilinear lookup can return anywhere inside
// it (including the one-voxel filter border; sub-voxel nodes use the exact
// range of the trilinear patch, which a multilinear function attains at its
// corners, or the one voxel a nearest-voxel read returns there), so every
// bound is conservative. A node is split only where a cost
// model says tighter majorants save more lookups than the extra node visits
// cost (see build). A resumable front-to-back walker yields the leaves a ray
// crosses, as pbrt-v4's majorant iterator does.
#pragma once
#include <array>
#include <cstdint>
#include <vector>
#include "grid.h"
#include "progress.h"
#include "stats.h"

namespace nimbus {

struct DensityBounds {
    float dmin = 0, dmax = 0;
};

struct OctreeNode {
    DensityBounds b;
    int32_t first_child = -1;  // 8 consecutive children, or -1 for a leaf
};

struct OctreeParams {
    int max_depth = 12;          // 1 = one node for the whole volume; at most 16
    float sigma_max = 1.0f;      // largest per-unit-density extinction of any channel
    float world_scale = 1.0f;    // world length of one voxel (geometric mean)
    float visit_cost = 4.0f;     // node visit / lookup cost: the benchmark measures ~60 ns vs ~14 ns
    size_t max_nodes = 1 << 24;  // memory guard
    bool nearest = false;        // the volume reads cell floor(p) (a domain mask), not trilinear
    const BuildProgress* progress = nullptr;  // cancel: check() per pyramid slice and every 1024 nodes built
};

class Octree {
public:
    static constexpr int kMaxDepth = 16;

    Octree() = default;
    Octree(const DenseGrid& grid, const OctreeParams& p);

    const std::vector<OctreeNode>& nodes() const { return nodes_; }
    float root_size() const { return root_size_; }
    const float* extent() const { return extent_; }
    int depth() const { return depth_; }  // deepest level actually built (1 = root only)
    size_t leaves() const { return leaves_; }
    DensityBounds global() const { return nodes_.empty() ? DensityBounds{} : nodes_[0].b; }
    // Volume-weighted sums over leaves (for reports: how much of the majorant a control covers).
    double sum_min_volume() const { return sum_min_; }
    double sum_max_volume() const { return sum_max_; }

    // Leaf boxes (array coordinates) with their bounds, for tests and reports.
    struct Leaf {
        float lo[3], hi[3];
        DensityBounds b;
    };
    std::vector<Leaf> leaf_list() const;

private:
    double build(const DenseGrid& g, int node, const float lo[3], float size, int depth, const OctreeParams& p);
    DensityBounds bounds(const DenseGrid& g, const float lo[3], float size, bool nearest) const;
    void collect(int node, const float lo[3], float size, std::vector<Leaf>& out) const;

    // Min/max pyramid over voxel cells: level l holds nodes of 2^l voxels.
    std::vector<std::vector<DensityBounds>> pyramid_;
    std::vector<std::array<int, 3>> pyramid_dims_;

    std::vector<OctreeNode> nodes_;
    float root_size_ = 1;
    float extent_[3] = {0, 0, 0};
    int depth_ = 1;
    size_t leaves_ = 0;
    double sum_min_ = 0, sum_max_ = 0;
    uint64_t build_calls_ = 0;  // nodes evaluated while building (for cancel checks)
};

// Walks the leaves a ray crosses in front-to-back order. Resumable, so several
// volumes' walkers can be merged into one stream of segments.
class OctreeWalker {
public:
    // Ray p(t) = o + t d in the tree's array coordinates (t in world units).
    OctreeWalker(const Octree& tree, Vec3 o, Vec3 d, float tmin, float tmax);
    // Next leaf segment [t0, t1) with its bounds; false when the ray has left the tree.
    bool next(float& t0, float& t1, DensityBounds& b, Stats& stats);

private:
    struct Frame {
        int node;
        float t, t1;    // current position and exit of this node along the ray
        float tm[3];    // ray parameter at the node's three mid-planes
        float lo[3], size;
        uint8_t child;  // child the ray is in at t
        bool leaf;
        DensityBounds b;
    };
    void push(int node, const float lo[3], float size, float t0, float t1, Stats& stats);

    const Octree* tree_;
    Vec3 o_, d_;
    float t0_ = 0, t1_ = -1;  // clipped ray interval; the root is pushed on the first next()
    Frame stack_[Octree::kMaxDepth + 1];
    int top_ = -1;
    bool started_ = false;
};

}  // namespace nimbus
