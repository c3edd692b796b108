// Majorant / control structure: a two-level grid of density bounds built from the
// sparse tree itself, and a DDA that walks it along a ray (as pbrt-v4's
// DDAMajorantIterator, with empty and uniform blocks stepped whole).
//
// A cell of C^3 voxels (C a power of two) covering index-space positions
// [o + c C, o + (c+1) C) stores the min and max density a lookup anywhere inside it
// can return: a trilinear lookup at p reads voxels floor(p) and floor(p) + 1, so the
// bounds are over voxels [o + c C, o + (c+1) C] inclusive (the one-voxel filter
// border); a nearest read (domain box) reads voxel floor(p) only. Active tiles are
// exact. Bounds are stored as 8-bit codes within their block's bound, rounded
// outwards, so they stay conservative; a cell of one value (dmin == dmax) decodes
// exactly (the tracker then makes no lookups there), through a per-block exact value.
// Cells are grouped in blocks of 8^3 cells; a block whose cells all share one bound
// (empty space, tile interiors, a mesh-derived fog's constant inside) stores only
// that bound. Nothing is kept per voxel: memory is per cell, and the cell size is
// chosen (see MajorantParams) so that the structure stays a fraction of the grid.
// Cells are aligned to multiples of C, so coarse cells stick out of the data: walkers
// are clipped to the data box (where lookups may be non-zero) and the cost model
// counts only cell volume inside it.
#pragma once
#include <algorithm>
#include <cstdint>
#include <memory>
#include <vector>
#include "grid.h"
#include "progress.h"
#include "stats.h"

namespace nimbus {

// The least share of a volume's majorant a control must cover for auto to track with it
// (decomposition); below it, the control's bookkeeping costs more than it saves.
constexpr double kMinControlShare = 0.1;

struct DensityBounds {
    float dmin = 0, dmax = 0;
};

struct MajorantParams {
    // Finest cell allowed: no smaller than (power-of-two extent of the grid) / 2^(max_depth - 1)
    // voxels, and never below one voxel (1 = one cell for the whole volume).
    int max_depth = 12;
    float sigma_max = 1.0f;    // largest per-unit-density extinction of any channel (per world unit)
    float world_scale = 1.0f;  // world length of one voxel (geometric mean)
    float visit_cost = 0.25f;  // cost of one cell step, in lookups on a grid in cache (the benchmark measures both)
    double lookup_cost = 1.0;  // (set by the build) a lookup's cost on this grid relative to one in cache
    bool control = false;      // decomposition: lookups pay for sigma (max - min), else sigma max
    // auto: tune for whichever of the two costs less at its best cell size (with a control, a
    // quiet cell costs kControlVisit steps: it also carries the control's optical depth);
    // tuned_for_control() tells which won.
    bool choose = false;
    int cell_size = 0;         // > 0: force this cell size in voxels (a power of two), for tests and the bench
    float memory_fraction = 0.25f;  // the cells may take at most this fraction of the grid's bytes
    // Under the cost model (cell_size == 0): also keep a finer structure for thinning
    // (Majorants::fine) where it pays.
    bool fine = false;
    const BuildProgress* progress = nullptr;  // checked for cancel while building
};

class Majorants {
public:
    static constexpr int kMaxDepth = 16;

    Majorants() = default;
    // Bounds of trilinear lookups of scalar `grid` (values are >= 0; lookups are clamped at 0).
    Majorants(const Grid& grid, const MajorantParams& p);
    // A domain: `value` on the cells of `box` (nearest reads), 0 elsewhere.
    Majorants(const IndexBox& box, float value, const MajorantParams& p);

    DensityBounds global() const { return global_; }
    // A finer structure over the same grid, or null. Walkers step this structure's cells; a
    // tracker thins each tentative collision drawn with a cell's bounds by the finer bounds at
    // its point (bounds_at), so that it looks up the grid at the finer majorant's rate and,
    // with a control, takes the finer control's collisions without a lookup. Chosen with the
    // cell size by the cost model (see majorant.cpp).
    const Majorants* fine() const { return fine_.get(); }
    // The bounds of the cell holding index-space point p ({0, 0} outside the structure).
    DensityBounds bounds_at(Vec3 p) const;
    // The cell size was chosen for a control (MajorantParams::control, or choose's pick).
    bool tuned_for_control() const { return control_; }
    int cell_size() const { return cell_; }
    int depth() const { return depth_; }  // log2(root extent / cell size) + 1, for reports
    size_t bytes() const;                 // memory of the structure
    size_t cells() const { return cells_; }  // cells with dmax > 0
    size_t blocks() const;                   // blocks that store cells
    // Volume-weighted sums over cells (how much of the majorant a control covers).
    double sum_min_volume() const { return sum_min_; }
    double sum_max_volume() const { return sum_max_; }

    // Every cell with dmax > 0: its index-space box and bounds (for tests and reports).
    struct Leaf {
        float lo[3], hi[3];
        DensityBounds b;
    };
    std::vector<Leaf> leaf_list() const;

    // The data box: index-space positions where a lookup may be non-zero ([support lo - 1,
    // hi + 1) for trilinear reads, [lo, hi + 1) for a box). Every lookup outside it is 0:
    // walkers are clipped to it and the cost model counts cell volume inside it only.
    const float* data_lo() const { return box_lo_; }
    const float* data_hi() const { return box_hi_; }
    bool in_data(Vec3 p) const {
        return p.x >= box_lo_[0] && p.x < box_hi_[0] && p.y >= box_lo_[1] && p.y < box_hi_[1] && p.z >= box_lo_[2] &&
               p.z < box_hi_[2];
    }
    // Clips [t0, t1) of the ray o + t d (index space) to the data box; false if nothing is left.
    bool clip_to_data(Vec3 o, Vec3 d, float& t0, float& t1) const {
        for (int a = 0; a < 3; ++a) {
            const float inv = 1.0f / d[a];
            if (d[a] == 0 || !std::isfinite(inv)) {
                if (!(o[a] >= box_lo_[a] && o[a] < box_hi_[a])) return false;
                continue;
            }
            const float ta = (box_lo_[a] - o[a]) * inv, tb = (box_hi_[a] - o[a]) * inv;
            t0 = std::max(t0, std::min(ta, tb)), t1 = std::min(t1, std::max(ta, tb));
        }
        return t0 < t1;
    }

    // (Layout, for the walker.)
    struct Block {
        DensityBounds b;      // the block's bound (exact if uniform)
        int32_t cells = -1;   // offset of its 512 codes in codes_ (a multiple of 512), or -1: uniform
    };
    // A stored cell: lo | hi << 8, 8-bit fixed point within its block's bound [b.dmin,
    // b.dmax] (dmin rounded down, dmax up; code 255 is b.dmax exactly, 0 b.dmin), or
    // kExact: the block's exact constant (a value some cells hold exactly, dmin == dmax).
    // Decoded bounds with dmin == dmax are always exact. Cells are in x-major order
    // (see cell_index).
    using Code = uint16_t;
    static constexpr Code kExact = 0xFEFF;  // lo 255 > hi 254: never a bound
    static DensityBounds decode(float bmin, float bmax, float exact, Code c) {
        // Every case computed, then selected: no branch for the walker to mispredict.
        const float s = (bmax - bmin) * (1.0f / 255.0f);
        const unsigned lo = c & 255u, hi = c >> 8;
        const float dlo = lo == 255 ? bmax : bmin + float(lo) * s, dhi = hi == 255 ? bmax : bmin + float(hi) * s;
        const bool ex = c == kExact;
        return {ex ? exact : dlo, ex ? exact : dhi};
    }
    // Cell (x, y, z) of a block (each 0..7): x-major, so that a step along an axis is one
    // add to the index (a block's codes are 1 KB, in cache once entered).
    static int cell_index(int x, int y, int z) { return (x << 6) | (y << 3) | z; }
    const Block* block(int bx, int by, int bz) const;  // null outside the block grid
    const int* origin() const { return origin_; }    // index coordinate of block (0,0,0)'s lower corner
    const int* block_dims() const { return nblocks_; }

private:
    friend class MajorantWalker;
    template <class Source>
    void build(const Source& src, int cell, const BuildProgress* progress);
    template <class BuildT>
    void from_tree(const nanovdb::NanoGrid<BuildT>& grid, const MajorantParams& p);
    void finish_stats();
    DensityBounds cell_bounds(const Block& blk, int c) const {
        return decode(blk.b.dmin, blk.b.dmax, exact_[size_t(blk.cells) >> 9], codes_[size_t(blk.cells) + c]);
    }

    int origin_[3] = {0, 0, 0};
    int nblocks_[3] = {0, 0, 0};
    int nsupers_[3] = {0, 0, 0};  // super-blocks of 8^3 blocks (64^3 cells)
    int ncell_[3] = {0, 0, 0};    // cells per axis (nblocks_ * 8)
    int cell_ = 1, depth_ = 1;
    bool control_ = false;
    // For the walker: origin_ as float, 1 / cell_ (exact: a power of two), the data box as floats.
    float origin_f_[3] = {0, 0, 0}, inv_cell_ = 1;
    float box_lo_[3] = {0, 0, 0}, box_hi_[3] = {0, 0, 0};
    int64_t data_lo_[3] = {0, 0, 0}, data_hi_[3] = {0, 0, 0};  // the data box, exact (integers)
    size_t cells_ = 0, stored_blocks_ = 0;
    DensityBounds global_;
    // Super-blocks, x-major: cells = -1: uniform (every block inside has bound b), else
    // the offset of its 512 blocks in blocks_ (block (x, y, z) of the super at x*64 + y*8 + z).
    std::vector<Block> supers_;
    std::vector<Block> blocks_;
    std::vector<Code> codes_;    // 512 per stored block, cell (x, y, z) at cell_index(x, y, z)
    std::vector<float> exact_;   // per stored block: the value kExact stands for
    double sum_min_ = 0, sum_max_ = 0;
    std::unique_ptr<Majorants> fine_;
};

inline DensityBounds Majorants::bounds_at(Vec3 p) const {
    int c[3];
    for (int a = 0; a < 3; ++a) {
        const float q = (p[a] - origin_f_[a]) * inv_cell_;
        if (!(q >= 0.0f && q < float(ncell_[a]))) return DensityBounds{};
        c[a] = int(q);
    }
    const Block& bl = *block(c[0] >> 3, c[1] >> 3, c[2] >> 3);
    return bl.cells < 0 ? bl.b : cell_bounds(bl, cell_index(c[0] & 7, c[1] & 7, c[2] & 7));
}

// Walks the cells a ray crosses, front to back; cells with equal bounds in a row are
// merged into one segment, uniform blocks are stepped whole. Resumable, so several
// volumes' walkers merge into one stream of segments (SegmentStream).
class MajorantWalker {
public:
    // Ray p(t) = o + t d in the grid's index space (t in world units).
    MajorantWalker(const Majorants& m, Vec3 o, Vec3 d, float tmin, float tmax);
    // Calls f(t0, t1, bounds) for each segment [t0, t1) front to back (only segments with
    // dmax > 0), from where the last call stopped, until f returns false (then returns
    // true: paused after that segment) or the ray leaves the structure (returns false).
    // Inlined with f, so a caller that consumes most segments itself (skipping stretches
    // without events) pays no call per cell. Counts one node visit per cell or block entered.
    template <class F>
    bool walk(F&& f, Stats& stats) {
        return walk_units<true>(f, stats);
    }
    // As walk, but cell by cell (and uniform block by block): no merging, so no branch on
    // whether a cell's bounds equal its predecessor's (in a cloud they mostly differ, and
    // that branch is a misprediction per cell). f also gets cells with dmax = 0 and empty
    // ones (t0 == t1). For a caller that consumes cells without events itself (a tracker's
    // quiet stretches). A walker uses one of walk and walk_cells for its whole ray.
    template <class F>
    bool walk_cells(F&& f, Stats& stats) {
        return walk_units<false>(f, stats);
    }
    // Next segment [t0, t1) with its bounds; false when the ray has left the structure.
    bool next(float& t0, float& t1, DensityBounds& b, Stats& stats) {
        bool got = false;
        walk([&](float a, float e, DensityBounds bb) {
            t0 = a, t1 = e, b = bb, got = true;
            return false;
        }, stats);
        return got;
    }
    bool done() const { return done_ && !open_; }

private:
    template <bool kMerge, class F>
    bool walk_units(F& f, Stats& stats);
    // One stored block's cells (from cell_ on): 0 when it left the block or the ray
    // ended, 1 when f paused the walk.
    template <bool kMerge, class F>
    int walk_block(F& f, uint64_t& visits);
    // One uniform unit (or finds the stored block holding cell_); true if a segment was
    // closed into (t0, t1, b) (without merging: the unit itself, if it has length).
    bool step_unit(float& t0, float& t1, DensityBounds& b, uint64_t& visits, bool merge);
    // A unit [t_, te) with bounds ub: extends, closes (true) or opens the segment; without
    // merging, it is the segment.
    bool account(DensityBounds ub, float te, float& t0, float& t1, DensityBounds& b, bool merge) {
        bool got = false;
        if (!merge) {
            if (te > t_) t0 = t_, t1 = te, b = ub, got = true;
        } else if (te > t_) {
            if (open_ && !(ub.dmin == sb_.dmin && ub.dmax == sb_.dmax)) t0 = s0_, t1 = t_, b = sb_, open_ = false, got = true;
            if (!open_ && ub.dmax > 0) open_ = true, s0_ = t_, sb_ = ub;
        }
        t_ = te;
        return got;
    }

    const Majorants* m_ = nullptr;
    // DDA state (see majorant.cpp): the ray in cell units relative to the block grid's
    // origin, the current cell (integer, the walker's only position) and the entry t.
    float oc_[3] = {0, 0, 0}, dc_[3] = {0, 0, 0};  // origin and direction in cells
    float inv_[3] = {0, 0, 0}, add_[3] = {0, 0, 0};  // t per cell along each axis (0 and +inf where d = 0)
    float tdelta_[3] = {0, 0, 0}, tnext_[3] = {0, 0, 0};  // inside a stored block: incremental DDA
    float t_ = 0, tend_ = -1;
    int cell_[3] = {0, 0, 0}, step_[3] = {0, 0, 0};
    bool done_ = true;
    bool tvalid_ = false;  // tnext_ holds the current cell's exits
    bool open_ = false;    // a segment [s0_, t_) with bounds sb_ is being extended
    const Majorants::Block* blk_ = nullptr;  // the stored block holding cell_, if known (resume here)
    uint32_t code_ = ~0u;  // inside blk_: the code of the last cell accounted (sb_ if open), else ~0
    float s0_ = 0;
    DensityBounds sb_;
};

#if defined(__GNUC__)
#define NIMBUS_WALK_INLINE __attribute__((always_inline)) inline
#else
#define NIMBUS_WALK_INLINE inline
#endif

// (Inlined with f, so that the caller's optical depths stay in registers across cells.)
template <bool kMerge, class F>
NIMBUS_WALK_INLINE bool MajorantWalker::walk_units(F& f, Stats& stats) {
    uint64_t visits = 0;
    bool paused = false;
    while (!done_ && !paused) {
        if (blk_) {
            paused = walk_block<kMerge>(f, visits) != 0;
        } else {
            float t0, t1;
            DensityBounds b;
            if (step_unit(t0, t1, b, visits, kMerge)) paused = !f(t0, t1, b);
        }
    }
    if (!paused && open_) {  // done: the last segment
        open_ = false;
        if (t_ > s0_) paused = !f(s0_, t_, sb_);
    }
    stats.node_visits += visits;
    return paused;
}

template <bool kMerge, class F>
NIMBUS_WALK_INLINE int MajorantWalker::walk_block(F& f, uint64_t& visits) {
    // Amanatides-Woo over the block's cells, position and exits in registers, the axis
    // chosen without a branch. Cells are compared by code: bounds are decoded only where
    // the code changes. A closed segment goes to f once the step past it is made, so
    // that a pause leaves the walker's state whole.
    const Majorants& m = *m_;
    const Majorants::Block& blk = *blk_;
    const Majorants::Code* cb = m.codes_.data() + blk.cells;
    const float exact = m.exact_[size_t(blk.cells) >> 9];
    const int c0 = cell_[0], c1 = cell_[1], c2 = cell_[2];
    const int st0 = step_[0], st1 = step_[1], st2 = step_[2];
    float n0, n1, n2;
    if (tvalid_) {
        n0 = tnext_[0], n1 = tnext_[1], n2 = tnext_[2];
    } else {
        n0 = (float(c0 + (st0 > 0)) - oc_[0]) * inv_[0] + add_[0];
        n1 = (float(c1 + (st1 > 0)) - oc_[1]) * inv_[1] + add_[1];
        n2 = (float(c2 + (st2 > 0)) - oc_[2]) * inv_[2] + add_[2];
    }
    const float d0 = tdelta_[0], d1 = tdelta_[1], d2 = tdelta_[2];
    const int b0 = c0 & ~7, b1 = c1 & ~7, b2 = c2 & ~7;
    // The cell within the block (0..7 per axis while inside) and its code's index.
    int l0 = c0 & 7, l1 = c1 & 7, l2 = c2 & 7;
    int idx = Majorants::cell_index(l0, l1, l2);
    const int i0 = st0 * 64, i1 = st1 * 8, i2 = st2;
    const float tend = tend_;
    float t = t_, s0 = s0_;
    bool open = open_;
    DensityBounds sb = sb_;
    uint32_t code = code_;
    uint64_t v = 0;
    int result = 0;
    for (;;) {
        const uint32_t pc = cb[idx];
        ++v;
        const bool m0 = n0 <= n1 && n0 <= n2, m1 = !m0 && n1 <= n2;
        const float tx = std::max(m0 ? n0 : m1 ? n1 : n2, t);
        const bool last = !(tx < tend);
        const float te = last ? tend : tx;
        bool got = false;
        float g0 = 0, g1 = 0;
        DensityBounds gb;
        if constexpr (kMerge) {
            if (pc != code && te > t) {
                code = pc;
                const DensityBounds cbd = Majorants::decode(blk.b.dmin, blk.b.dmax, exact, Majorants::Code(pc));
                if (open && !(cbd.dmin == sb.dmin && cbd.dmax == sb.dmax)) g0 = s0, g1 = t, gb = sb, open = false, got = true;
                if (!open && cbd.dmax > 0) open = true, s0 = t, sb = cbd;
            }
        } else {
            g0 = t, g1 = te, gb = Majorants::decode(blk.b.dmin, blk.b.dmax, exact, Majorants::Code(pc)), got = true;
        }
        t = te;
        bool left = last;
        if (!last) {
            if (m0) l0 += st0, n0 += d0, idx += i0;
            else if (m1) l1 += st1, n1 += d1, idx += i1;
            else l2 += st2, n2 += d2, idx += i2;
            if (unsigned(l0 | l1 | l2) > 7u) {  // one of them left 0..7
                left = true;
                blk_ = nullptr;  // left the block: the next unit is found from the cell
                done_ = (unsigned(b0 + l0) >= unsigned(m.ncell_[0])) | (unsigned(b1 + l1) >= unsigned(m.ncell_[1])) |
                        (unsigned(b2 + l2) >= unsigned(m.ncell_[2]));
            }
        } else {
            done_ = true;
        }
        // (f never touches the walker: the state is stored only when the loop stops.)
        if (got && !f(g0, g1, gb)) result = 1;
        if (result | left) {
            cell_[0] = b0 + l0, cell_[1] = b1 + l1, cell_[2] = b2 + l2;
            tnext_[0] = n0, tnext_[1] = n1, tnext_[2] = n2;
            tvalid_ = true;
            t_ = t, code_ = code, s0_ = s0, open_ = open, sb_ = sb;
            break;
        }
    }
    visits += v;
    return result;
}

}  // namespace nimbus
