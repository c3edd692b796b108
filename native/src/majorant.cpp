// Majorant / control structure built from the sparse NanoVDB tree (see majorant.h).
//
// Build, for a grid:
//  1. One top-down walk of the tree finds the support (the box of every leaf voxel and
//     tile with a value > 0: lookups clamp at 0) and each leaf's origin. The data box is
//     the support grown by the filter border: [lo - 1, hi + 1) (a box: [lo, hi + 1)).
//  2. Analysis, per 8^3 "region" (every leaf, and every non-leaf region whose filter
//     border reaches into a leaf: the -x/-y/-z neighbours of leaves; and the regions on
//     the faces of 8^3 and 128^3 tiles, inside and out): the region's 9^3
//     voxels (its own and the +1 faces of its neighbours, read leaf by leaf or as tile
//     values) give the exact bounds of its cells at the finest candidate size, reduced
//     2x2x2 at a time up to 8 voxels (a cell of 2C reads exactly the union of its eight
//     C cells' voxels). Each region keeps only its 8-voxel bound (8 bytes, dropped after
//     the build); the cost model's sums for every candidate are accumulated on the way
//     (volumes clipped to the data box), and coarser candidates (16, 32, ...) reduce
//     the 8-voxel bounds further.
//  3. The chosen cell size is built super-block by super-block (64^3 cells): a super
//     or block whose read box holds no leaf and one tile value is uniform (found from the
//     node tables without touching voxels); other blocks get their cells from the
//     regions (recomputed from voxels for C <= 8, united 8-voxel bounds for C > 8).
//     A block whose cells all come out equal is made uniform as well.
#include "majorant.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <exception>
#include <limits>
#include <mutex>
#include <thread>
#include <unordered_map>

namespace nimbus {
namespace {

using Coord = nanovdb::Coord;

constexpr size_t kMinBudget = size_t(16) << 10;  // small grids may always use this much
constexpr size_t kBoxBudget = size_t(1) << 20;   // a domain box has no grid to measure against
constexpr DensityBounds kNone{kInf, -kInf};      // identity of unite()

inline DensityBounds unite(DensityBounds a, DensityBounds b) {
    return {std::min(a.dmin, b.dmin), std::max(a.dmax, b.dmax)};
}
inline bool same(DensityBounds a, DensityBounds b) { return a.dmin == b.dmin && a.dmax == b.dmax; }
inline DensityBounds clamp0(DensityBounds b) { return {std::max(b.dmin, 0.0f), std::max(b.dmax, 0.0f)}; }

inline int64_t floordiv(int64_t a, int64_t b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }
inline int ilog2(int64_t v) {
    int l = 0;
    while ((int64_t(1) << l) < v) ++l;
    return l;
}

// Length of [a, a + len) inside [lo, hi).
inline double overlap(int64_t a, int64_t len, int64_t lo, int64_t hi) {
    return double(std::max<int64_t>(0, std::min(a + len, hi) - std::max(a, lo)));
}
// Volume of the cube [p, p + len)^3 inside the box [lo, hi).
inline double overlap3(const int64_t p[3], int64_t len, const int64_t lo[3], const int64_t hi[3]) {
    return overlap(p[0], len, lo[0], hi[0]) * overlap(p[1], len, lo[1], hi[1]) * overlap(p[2], len, lo[2], hi[2]);
}

inline uint64_t region_key(int x, int y, int z) {  // 8-aligned coordinates
    const uint64_t m = (uint64_t(1) << 21) - 1;
    return ((uint64_t(x >> 3) & m) << 42) | ((uint64_t(y >> 3) & m) << 21) | (uint64_t(z >> 3) & m);
}

// Runs f(begin, end) over [0, n) in chunks on all cores; workers stop on cancel, and the
// first exception (or Cancelled) is rethrown here.
template <class F>
void parallel_for(size_t n, size_t chunk, const BuildProgress* progress, F&& f) {
    if (n == 0) return;
    const unsigned hw = std::max(1u, std::thread::hardware_concurrency());
    const unsigned nt = unsigned(std::min<size_t>(hw, (n + chunk - 1) / chunk));
    std::atomic<size_t> next{0};
    std::exception_ptr err;
    std::mutex mutex;
    auto work = [&]() {
        try {
            for (;;) {
                if (progress && progress->cancelled()) return;
                const size_t b = next.fetch_add(chunk);
                if (b >= n) return;
                f(b, std::min(b + chunk, n));
            }
        } catch (...) {
            std::lock_guard<std::mutex> lock(mutex);
            if (!err) err = std::current_exception();
            next = n;
        }
    };
    std::vector<std::thread> threads;
    for (unsigned i = 1; i < nt; ++i) threads.emplace_back(work);
    work();
    for (auto& t : threads) t.join();
    if (err) std::rethrow_exception(err);
    if (progress) progress->check();
}

// The 9^3 voxels a region's cells read: its own 8^3 and the +1 faces of its neighbours.
template <class Acc>
void region_values(const Acc& acc, const Coord& r, float v[9][9][9]) {
    if (const auto* L = acc.probeLeaf(r)) {
        for (int i = 0; i < 512; ++i) v[i >> 6][(i >> 3) & 7][i & 7] = L->getValue(i);
    } else {
        const float c = acc.getValue(r);
        for (int x = 0; x < 8; ++x)
            for (int y = 0; y < 8; ++y)
                for (int z = 0; z < 8; ++z) v[x][y][z] = c;
    }
    for (int e = 1; e < 8; ++e) {
        const int dx = e >> 2, dy = (e >> 1) & 1, dz = e & 1;
        const Coord n(r[0] + 8 * dx, r[1] + 8 * dy, r[2] + 8 * dz);
        const int x0 = dx ? 8 : 0, x1 = dx ? 9 : 8, y0 = dy ? 8 : 0, y1 = dy ? 9 : 8, z0 = dz ? 8 : 0, z1 = dz ? 9 : 8;
        if (const auto* N = acc.probeLeaf(n)) {
            for (int x = x0; x < x1; ++x)
                for (int y = y0; y < y1; ++y)
                    for (int z = z0; z < z1; ++z) v[x][y][z] = N->getValue(((x & 7) << 6) | ((y & 7) << 3) | (z & 7));
        } else {
            const float c = acc.getValue(n);
            for (int x = x0; x < x1; ++x)
                for (int y = y0; y < y1; ++y)
                    for (int z = z0; z < z1; ++z) v[x][y][z] = c;
        }
    }
}

// Cells of G voxels (G in 1, 2, 4, 8) over the region: cell c reads [c G, c G + G]
// per axis. out[(cx * n + cy) * n + cz], n = 8 / G. Separable: z, then y, then x.
template <int G>
void region_cells_t(const float v[9][9][9], DensityBounds* out) {
    constexpr int n = 8 / G;
    float mn1[9][9][n], mx1[9][9][n];
    for (int x = 0; x < 9; ++x)
        for (int y = 0; y < 9; ++y)
            for (int c = 0; c < n; ++c) {
                float a = v[x][y][c * G], b = a;
                for (int k = 1; k <= G; ++k) a = std::min(a, v[x][y][c * G + k]), b = std::max(b, v[x][y][c * G + k]);
                mn1[x][y][c] = a, mx1[x][y][c] = b;
            }
    float mn2[9][n][n], mx2[9][n][n];
    for (int x = 0; x < 9; ++x)
        for (int cy = 0; cy < n; ++cy)
            for (int cz = 0; cz < n; ++cz) {
                float a = mn1[x][cy * G][cz], b = mx1[x][cy * G][cz];
                for (int k = 1; k <= G; ++k)
                    a = std::min(a, mn1[x][cy * G + k][cz]), b = std::max(b, mx1[x][cy * G + k][cz]);
                mn2[x][cy][cz] = a, mx2[x][cy][cz] = b;
            }
    for (int cx = 0; cx < n; ++cx)
        for (int cy = 0; cy < n; ++cy)
            for (int cz = 0; cz < n; ++cz) {
                float a = mn2[cx * G][cy][cz], b = mx2[cx * G][cy][cz];
                for (int k = 1; k <= G; ++k)
                    a = std::min(a, mn2[cx * G + k][cy][cz]), b = std::max(b, mx2[cx * G + k][cy][cz]);
                out[(cx * n + cy) * n + cz] = {std::max(a, 0.0f), std::max(b, 0.0f)};
            }
}
void region_cells(const float v[9][9][9], int g, DensityBounds* out) {
    switch (g) {
        case 1: return region_cells_t<1>(v, out);
        case 2: return region_cells_t<2>(v, out);
        case 4: return region_cells_t<4>(v, out);
        default: return region_cells_t<8>(v, out);
    }
}

// Per candidate size: the cost model's inputs.
struct Candidate {
    int C = 0;
    // Sums over the analysed cells of V max (delta reads the grid at every tentative
    // collision) and V (max - min) (a control reads nothing in a cell of one value), V the
    // cell's volume inside the data box. Tile interiors are left out: the same for every
    // candidate.
    double s_max = 0, s_ctl = 0;
    double s_inexact = 0;  // V max over the cells that are not of one value (dmin < dmax)
    double stored_blocks = 0, stored_supers = 0, supers = 0, volume = 0;
    double v_blocks = 0, v_supers = 0;  // volume of the stored blocks / supers inside the data box
    double cost_max = 0, cost_ctl = 0, bytes = 0;  // modelled cost without and with a control
    double steps = 0;  // cell steps per voxel length of ray (see evaluate)
};

// A finer structure for thinning (Majorants::fine) is read once per tentative collision of
// the coarser one, priced as a cell step: it is kept only if it stays this small, so that
// its codes stay in cache (a lookup into a grid beyond the caches costs far more).
constexpr double kFineBytes = 4.0 * (1 << 20);

// A quiet cell with a control costs this many plain cell steps: the tracker also carries
// the control's optical depth (and a shadow ray its closed form) across it. Measured in
// renders of the benchmark's cloud (about 16 against 12 ns per cell).
constexpr double kControlVisit = 1.4;

// The grid, as the builder reads it (BuildT: the leaves' encoding, float or Fp16; every
// bound comes from decoded values, as lookups read them).
template <class BuildT>
class TreeSource {
public:
    using GridT = nanovdb::NanoGrid<BuildT>;
    using LeafT = nanovdb::NanoLeaf<BuildT>;
    using LowerT = nanovdb::NanoLower<BuildT>;
    using UpperT = nanovdb::NanoUpper<BuildT>;
    using RootT = nanovdb::NanoRoot<BuildT>;
    using Acc = nanovdb::DefaultReadAccessor<BuildT>;

    static constexpr int border = 1;
    int lo[3] = {0, 0, 0}, hi[3] = {-1, -1, -1};  // support: the box of voxels > 0
    int64_t box_lo[3] = {0, 0, 0}, box_hi[3] = {0, 0, 0};  // data box [lo - 1, hi + 1)

    TreeSource(const GridT& g, const BuildProgress* progress) : g_(g) {
        const auto& tree = g.tree();
        nleaves_ = tree.nodeCount(0);
        first_ = nleaves_ ? tree.getFirstLeaf() : nullptr;
        origins_.resize(nleaves_);
        walk(progress);
        for (int a = 0; a < 3; ++a) box_lo[a] = int64_t(lo[a]) - border, box_hi[a] = int64_t(hi[a]) + 1;
    }
    bool empty() const { return lo[0] > hi[0]; }
    uint64_t leaves() const { return nleaves_; }

    // Regions and their 8-voxel bounds; sums for candidates C = g, 2g, ..., 8.
    void analyze(int g, std::vector<Candidate>& cands, const BuildProgress* progress);
    // Coarser candidates (C >= 16) from the 8-voxel bounds.
    void analyze_coarse(std::vector<Candidate>& cands) const;

    // True if every voxel of the inclusive box [a, b] holds one value (no leaf inside).
    bool constant(const int64_t a[3], const int64_t b[3], float& v) const;
    // The 512 cells of the block at `blo` (cells of C voxels).
    void block_cells(const Acc& acc, int C, const int64_t blo[3], DensityBounds* out) const;
    Acc accessor() const { return Acc(g_.tree().root()); }

private:
    void walk(const BuildProgress* progress);
    void add_support(const Coord& o, int64_t size) {
        for (int a = 0; a < 3; ++a) {
            lo[a] = int(std::min<int64_t>(lo[a], o[a]));
            hi[a] = int(std::max<int64_t>(hi[a], int64_t(o[a]) + size - 1));
        }
    }
    DensityBounds r8(const Acc& acc, const Coord& r) const {
        if (const LeafT* L = acc.probeLeaf(r)) return r8_leaf_[size_t(L - first_)];
        if (!r8_extra_.empty()) {
            auto it = r8_extra_.find(region_key(r[0], r[1], r[2]));
            if (it != r8_extra_.end()) return it->second;
        }
        DensityBounds b = kNone;  // tiles only: the region's value and its neighbours'
        for (int e = 0; e < 8; ++e) {
            const float v = acc.getValue(Coord(r[0] + 8 * (e >> 2), r[1] + 8 * ((e >> 1) & 1), r[2] + 8 * (e & 1)));
            b = unite(b, {v, v});
        }
        return clamp0(b);
    }

    const GridT& g_;
    const LeafT* first_ = nullptr;
    uint64_t nleaves_ = 0;
    std::vector<Coord> origins_;                // per leaf (by index)
    std::vector<Coord> extra_;                  // non-leaf regions whose border reads a leaf or a tile's face
    std::vector<std::pair<Coord, int>> tiles_;  // tiles of 8^3 and 128^3 voxels with a value > 0
    std::vector<DensityBounds> r8_leaf_;        // 8-voxel bound per leaf region
    std::unordered_map<uint64_t, DensityBounds> r8_extra_;
};

template <class BuildT>
void TreeSource<BuildT>::walk(const BuildProgress* progress) {
    lo[0] = lo[1] = lo[2] = std::numeric_limits<int>::max();
    hi[0] = hi[1] = hi[2] = std::numeric_limits<int>::min();
    // Tiles with a value > 0, active or not (a lookup reads a tile's value either way);
    // those of 8^3 and 128^3 voxels are kept for the analysis (root tiles are left out).
    // (The loader makes the background 0; a non-zero background outside the support is
    // not bounded here: constant() does read it, inside the block grid.)
    for_each_tile(g_.tree(), [&](const Coord& o, int dim, float v, bool) {
        if (!(v > 0.0f)) return;
        add_support(o, dim);
        if (dim < 4096) tiles_.emplace_back(o, dim);
    }, progress);
    for (uint64_t i = 0; i < nleaves_; ++i) origins_[i] = first_[i].origin();
    // Leaves: the box of their voxels > 0 (lookups clamp at 0; a grid whose size is not a
    // multiple of 8 leaves zero voxels at its far faces).
    std::mutex mutex;
    parallel_for(nleaves_, 512, progress, [&](size_t b, size_t e) {
        int l[3] = {std::numeric_limits<int>::max(), std::numeric_limits<int>::max(), std::numeric_limits<int>::max()};
        int h[3] = {std::numeric_limits<int>::min(), std::numeric_limits<int>::min(), std::numeric_limits<int>::min()};
        for (size_t i = b; i < e; ++i) {
            const LeafT& L = first_[i];
            int mn[3] = {8, 8, 8}, mx[3] = {-1, -1, -1};
            for (int v = 0; v < 512; ++v)
                if (L.getValue(uint32_t(v)) > 0.0f) {
                    const int q[3] = {v >> 6, (v >> 3) & 7, v & 7};
                    for (int a = 0; a < 3; ++a) mn[a] = std::min(mn[a], q[a]), mx[a] = std::max(mx[a], q[a]);
                }
            if (mx[0] < 0) continue;
            for (int a = 0; a < 3; ++a) l[a] = std::min(l[a], origins_[i][a] + mn[a]), h[a] = std::max(h[a], origins_[i][a] + mx[a]);
        }
        std::lock_guard<std::mutex> lock(mutex);
        for (int a = 0; a < 3; ++a) lo[a] = std::min(lo[a], l[a]), hi[a] = std::max(hi[a], h[a]);
    });
    if (lo[0] > hi[0] || lo[1] > hi[1] || lo[2] > hi[2]) lo[0] = lo[1] = lo[2] = 0, hi[0] = hi[1] = hi[2] = -1;
}

template <class BuildT>
void TreeSource<BuildT>::analyze(int g, std::vector<Candidate>& cands, const BuildProgress* progress) {
    // Non-leaf regions whose +1 border reads a leaf: the -x/-y/-z neighbours of leaves;
    // and those at a tile's faces (where cells may read another value: the tile's regions
    // at its faces and the -x/-y/-z neighbours; a tile's interior is exact, no cost).
    // (Root tiles, of 4096^3 voxels, are left out.)
    {
        std::mutex mutex;
        std::vector<uint64_t> keys;
        parallel_for(nleaves_ + tiles_.size(), 256, progress, [&](size_t b, size_t e) {
            Acc acc = accessor();
            std::vector<uint64_t> local;
            for (size_t i = b; i < e; ++i) {
                if (i >= nleaves_) {
                    const Coord& o = tiles_[i - nleaves_].first;
                    const int s = tiles_[i - nleaves_].second, n = s / 8 + 1;  // regions o - 8 .. o + s - 8 per axis
                    for (int x = 0; x < n; ++x)
                        for (int y = 0; y < n; ++y)
                            for (int z = 0; z < n; ++z) {
                                if (x != 0 && x != n - 1 && y != 0 && y != n - 1 && z != 0 && z != n - 1) continue;
                                const Coord r(o[0] - 8 + 8 * x, o[1] - 8 + 8 * y, o[2] - 8 + 8 * z);
                                if (!acc.probeLeaf(r)) local.push_back(region_key(r[0], r[1], r[2]));
                            }
                    continue;
                }
                const Coord& o = origins_[i];
                for (int k = 1; k < 8; ++k) {
                    const Coord n(o[0] - 8 * (k >> 2), o[1] - 8 * ((k >> 1) & 1), o[2] - 8 * (k & 1));
                    if (!acc.probeLeaf(n)) local.push_back(region_key(n[0], n[1], n[2]));
                }
            }
            std::lock_guard<std::mutex> lock(mutex);
            keys.insert(keys.end(), local.begin(), local.end());
        });
        std::sort(keys.begin(), keys.end());
        keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
        extra_.resize(keys.size());
        auto sx = [](uint64_t k, int s) { return int(int32_t(uint32_t(k >> s) << 11) >> 11) * 8; };
        for (size_t i = 0; i < keys.size(); ++i) extra_[i] = Coord(sx(keys[i], 42), sx(keys[i], 21), sx(keys[i], 0));
    }
    const size_t nreg = nleaves_ + extra_.size();
    r8_leaf_.assign(nleaves_, DensityBounds{});
    std::vector<DensityBounds> r8_extra(extra_.size());
    const int nlev = ilog2(8 / g) + 1;  // levels g, 2g, ..., 8
    std::mutex mutex;
    std::vector<double> s_max(nlev, 0.0), s_ctl(nlev, 0.0), s_inx(nlev, 0.0);
    parallel_for(nreg, 256, progress, [&](size_t b, size_t e) {
        Acc acc = accessor();
        std::vector<double> lmax(nlev, 0.0), lctl(nlev, 0.0), linx(nlev, 0.0);
        float v[9][9][9];
        DensityBounds c0[512], c1[512];
        for (size_t i = b; i < e; ++i) {
            const Coord& r = i < nleaves_ ? origins_[i] : extra_[i - nleaves_];
            region_values(acc, r, v);
            region_cells(v, g, c0);
            int n = 8 / g, C = g;
            for (int l = 0;; ++l) {
                double ov[3][8];  // per axis: each cell's length inside the data box
                for (int a = 0; a < 3; ++a)
                    for (int k = 0; k < n; ++k) ov[a][k] = overlap(int64_t(r[a]) + int64_t(k) * C, C, box_lo[a], box_hi[a]);
                for (int k = 0; k < n * n * n; ++k) {
                    const double vol = ov[0][k / (n * n)] * ov[1][(k / n) % n] * ov[2][k % n];
                    lmax[l] += vol * c0[k].dmax, lctl[l] += vol * (c0[k].dmax - c0[k].dmin);
                    if (c0[k].dmin < c0[k].dmax) linx[l] += vol * c0[k].dmax;
                }
                if (n == 1) break;
                const int m = n / 2;  // 2x2x2 reduction to cells of 2C
                for (int x = 0; x < m; ++x)
                    for (int y = 0; y < m; ++y)
                        for (int z = 0; z < m; ++z) {
                            DensityBounds u = kNone;
                            for (int q = 0; q < 8; ++q)
                                u = unite(u, c0[((2 * x + (q >> 2)) * n + 2 * y + ((q >> 1) & 1)) * n + 2 * z + (q & 1)]);
                            c1[(x * m + y) * m + z] = u;
                        }
                std::memcpy(c0, c1, sizeof(DensityBounds) * m * m * m);
                n = m, C *= 2;
            }
            (i < nleaves_ ? r8_leaf_[i] : r8_extra[i - nleaves_]) = c0[0];
        }
        std::lock_guard<std::mutex> lock(mutex);
        for (int l = 0; l < nlev; ++l) s_max[l] += lmax[l], s_ctl[l] += lctl[l], s_inx[l] += linx[l];
    });
    r8_extra_.reserve(extra_.size());
    for (size_t i = 0; i < extra_.size(); ++i) r8_extra_[region_key(extra_[i][0], extra_[i][1], extra_[i][2])] = r8_extra[i];
    for (auto& c : cands)
        if (c.C <= 8 && c.C >= g) {
            const int l = ilog2(c.C / g);
            c.s_max = s_max[l], c.s_ctl = s_ctl[l], c.s_inexact = s_inx[l];
        }
    // Stored blocks and supers (estimated: those holding a region) per candidate: the
    // distinct regions' boxes of 16, 32, ... voxels, halving a sorted list each time.
    struct K {
        int x, y, z;
        bool operator<(const K& o) const { return x != o.x ? x < o.x : y != o.y ? y < o.y : z < o.z; }
        bool operator==(const K& o) const { return x == o.x && y == o.y && z == o.z; }
    };
    std::vector<K> keys(nreg);
    for (size_t i = 0; i < nreg; ++i) {
        const Coord& r = i < nleaves_ ? origins_[i] : extra_[i - nleaves_];
        keys[i] = {r[0] >> 3, r[1] >> 3, r[2] >> 3};
    }
    int64_t largest = 8;
    for (const auto& c : cands) largest = std::max<int64_t>(largest, int64_t(c.C) * 64);
    struct Count {
        int64_t size;
        double n, vol;  // distinct boxes of `size` holding a region, their volume inside the data box
    };
    std::vector<Count> counts;
    for (int64_t size = 8; size <= largest && !keys.empty(); size *= 2) {
        if (size > 8)
            for (auto& k : keys) k.x >>= 1, k.y >>= 1, k.z >>= 1;
        std::sort(keys.begin(), keys.end());
        keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
        double vol = 0;
        for (const auto& k : keys) {
            const int64_t p[3] = {k.x * size, k.y * size, k.z * size};
            vol += overlap3(p, size, box_lo, box_hi);
        }
        counts.push_back({size, double(keys.size()), vol});
    }
    for (auto& c : cands)
        for (const auto& k : counts) {
            if (k.size == int64_t(c.C) * 8) c.stored_blocks = k.n, c.v_blocks = k.vol;
            if (k.size == int64_t(c.C) * 64) c.stored_supers = k.n, c.v_supers = k.vol;
        }
}

template <class BuildT>
void TreeSource<BuildT>::analyze_coarse(std::vector<Candidate>& cands) const {
    // Cells of 16, 32, ... voxels: sorted (cell, bound) lists reduced level by level.
    struct KB {
        int x, y, z;
        DensityBounds b;
    };
    std::vector<KB> cur;
    cur.reserve(nleaves_ + extra_.size());
    for (size_t i = 0; i < nleaves_; ++i) cur.push_back({origins_[i][0] >> 3, origins_[i][1] >> 3, origins_[i][2] >> 3, r8_leaf_[i]});
    for (const Coord& r : extra_) cur.push_back({r[0] >> 3, r[1] >> 3, r[2] >> 3, r8_extra_.at(region_key(r[0], r[1], r[2]))});
    int C = 8;
    for (;;) {
        bool any = false;
        for (auto& c : cands) any |= c.C > C;
        if (!any || cur.empty()) break;
        for (auto& k : cur) k.x >>= 1, k.y >>= 1, k.z >>= 1;
        std::sort(cur.begin(), cur.end(), [](const KB& a, const KB& b) {
            return a.x != b.x ? a.x < b.x : a.y != b.y ? a.y < b.y : a.z < b.z;
        });
        size_t w = 0;
        for (size_t i = 0; i < cur.size(); ++i) {
            if (w > 0 && cur[w - 1].x == cur[i].x && cur[w - 1].y == cur[i].y && cur[w - 1].z == cur[i].z)
                cur[w - 1].b = unite(cur[w - 1].b, cur[i].b);
            else
                cur[w++] = cur[i];
        }
        cur.resize(w);
        C *= 2;
        for (auto& c : cands)
            if (c.C == C)
                for (const auto& k : cur) {
                    const int64_t p[3] = {int64_t(k.x) * C, int64_t(k.y) * C, int64_t(k.z) * C};
                    const double vol = overlap3(p, C, box_lo, box_hi);
                    c.s_max += vol * k.b.dmax, c.s_ctl += vol * (k.b.dmax - k.b.dmin);
                    if (k.b.dmin < k.b.dmax) c.s_inexact += vol * k.b.dmax;
                }
    }
}

template <class BuildT>
bool TreeSource<BuildT>::constant(const int64_t a[3], const int64_t b[3], float& v) const {
    bool have = false;
    auto add = [&](float x) {
        if (!have) return have = true, v = x, true;
        return x == v;
    };
    auto range = [&](const Coord& o, int shift, int dim, int lo_i[3], int hi_i[3]) {
        // child index range of a node at o (children of 2^shift voxels, dim per axis) inside [a, b]
        for (int k = 0; k < 3; ++k) {
            lo_i[k] = int(std::max<int64_t>(0, (a[k] - o[k]) >> shift));
            hi_i[k] = int(std::min<int64_t>(dim - 1, (b[k] - o[k]) >> shift));
            if (lo_i[k] > hi_i[k]) return false;
        }
        return true;
    };
    const RootT& root = g_.tree().root();
    const auto* rd = root.data();
    double covered = 0, total = 1;
    for (int k = 0; k < 3; ++k) total *= double(b[k] - a[k] + 1);
    for (uint32_t t = 0; t < root.tileCount(); ++t) {
        const auto* tile = rd->tile(t);
        const Coord uo = tile->origin();
        double vol = 1;
        for (int k = 0; k < 3; ++k) {
            const int64_t l = std::max<int64_t>(a[k], uo[k]), h = std::min<int64_t>(b[k], int64_t(uo[k]) + 4095);
            vol *= double(std::max<int64_t>(0, h - l + 1));
        }
        if (vol == 0) continue;
        covered += vol;
        if (!tile->isChild()) {
            if (!add(tile->value)) return false;
            continue;
        }
        const UpperT* up = rd->getChild(tile);
        int ul[3], uh[3];
        if (!range(uo, 7, 32, ul, uh)) continue;
        for (int i = ul[0]; i <= uh[0]; ++i)
            for (int j = ul[1]; j <= uh[1]; ++j)
                for (int k = ul[2]; k <= uh[2]; ++k) {
                    const uint32_t n = (uint32_t(i) << 10) | (uint32_t(j) << 5) | uint32_t(k);
                    if (!up->data()->isChild(n)) {
                        if (!add(up->data()->getValue(n))) return false;
                        continue;
                    }
                    const LowerT* low = up->data()->getChild(n);
                    const Coord lo_o(uo[0] + i * 128, uo[1] + j * 128, uo[2] + k * 128);
                    int ll[3], lh[3];
                    if (!range(lo_o, 3, 16, ll, lh)) continue;
                    for (int p = ll[0]; p <= lh[0]; ++p)
                        for (int q = ll[1]; q <= lh[1]; ++q)
                            for (int s = ll[2]; s <= lh[2]; ++s) {
                                const uint32_t m = (uint32_t(p) << 8) | (uint32_t(q) << 4) | uint32_t(s);
                                if (low->data()->isChild(m)) return false;
                                if (!add(low->data()->getValue(m))) return false;
                            }
                }
    }
    if (covered < total && !add(root.background())) return false;
    return true;
}

template <class BuildT>
void TreeSource<BuildT>::block_cells(const Acc& acc, int C, const int64_t blo[3], DensityBounds* out) const {
    if (C < 8) {
        float v[9][9][9];
        DensityBounds cells[512];
        const int n = 8 / C;  // cells per region axis; C regions per block axis
        for (int rx = 0; rx < C; ++rx)
            for (int ry = 0; ry < C; ++ry)
                for (int rz = 0; rz < C; ++rz) {
                    const Coord r(int(blo[0] + 8 * rx), int(blo[1] + 8 * ry), int(blo[2] + 8 * rz));
                    if (!acc.probeLeaf(r) && r8_extra_.find(region_key(r[0], r[1], r[2])) == r8_extra_.end()) {
                        // Tiles only (no leaf in the region or its +1 border): the region's
                        // value, and the +x/+y/+z neighbours' values on the cells at those faces.
                        float nv[8];
                        for (int e = 0; e < 8; ++e)
                            nv[e] = acc.getValue(Coord(r[0] + 8 * (e >> 2), r[1] + 8 * ((e >> 1) & 1), r[2] + 8 * (e & 1)));
                        DensityBounds by_faces[8];
                        for (int f = 0; f < 8; ++f) {  // f: the faces a cell touches
                            DensityBounds u = kNone;
                            for (int e = 0; e < 8; ++e)
                                if ((e & ~f) == 0) u = unite(u, {nv[e], nv[e]});
                            by_faces[f] = clamp0(u);
                        }
                        for (int x = 0; x < n; ++x)
                            for (int y = 0; y < n; ++y)
                                for (int z = 0; z < n; ++z)
                                    out[(rx * n + x) * 64 + (ry * n + y) * 8 + rz * n + z] =
                                        by_faces[(x == n - 1) << 2 | (y == n - 1) << 1 | (z == n - 1)];
                        continue;
                    }
                    region_values(acc, r, v);
                    region_cells(v, C, cells);
                    for (int x = 0; x < n; ++x)
                        for (int y = 0; y < n; ++y)
                            for (int z = 0; z < n; ++z)
                                out[(rx * n + x) * 64 + (ry * n + y) * 8 + rz * n + z] = cells[(x * n + y) * n + z];
                }
        return;
    }
    // Only the regions that reach into the data box are read: every voxel a region outside
    // it reads is 0 (outside the support and its border), so such regions add {0, 0}.
    // (Coarse cells stick far out of the data: a cell of 256 voxels over a 90-voxel grid
    // would otherwise read 32^3 regions, nearly all of them empty.)
    const int64_t r_lo[3] = {floordiv(box_lo[0], 8) * 8, floordiv(box_lo[1], 8) * 8, floordiv(box_lo[2], 8) * 8};
    for (int c = 0; c < 512; ++c) {
        const int64_t c0[3] = {blo[0] + int64_t(c >> 6) * C, blo[1] + int64_t((c >> 3) & 7) * C, blo[2] + int64_t(c & 7) * C};
        int64_t a[3], b[3];  // regions a, a + 8, ... < b
        bool outside = false;
        for (int k = 0; k < 3; ++k) {
            a[k] = std::max(c0[k], r_lo[k]), b[k] = std::min(c0[k] + C, box_hi[k]);
            outside |= a[k] > c0[k] || b[k] < c0[k] + C;
        }
        DensityBounds u = outside ? DensityBounds{0, 0} : kNone;
        for (int64_t x = a[0]; x < b[0]; x += 8)
            for (int64_t y = a[1]; y < b[1]; y += 8)
                for (int64_t z = a[2]; z < b[2]; z += 8) u = unite(u, r8(acc, Coord(int(x), int(y), int(z))));
        out[c] = u;  // (no region in the box: the cell lies partly outside it, so u is {0, 0})
    }
}

// A domain: `v` on the voxels of [lo, hi], nearest reads, no border.
struct BoxSource {
    static constexpr int border = 0;
    int lo[3], hi[3];
    float v;
    int64_t box_lo[3], box_hi[3];  // the data box [lo, hi + 1)
    struct NoAcc {};
    NoAcc accessor() const { return {}; }
    int cls(const int64_t a[3], const int64_t b[3]) const {  // 0 outside, 1 inside, 2 partly
        bool inside = true;
        for (int k = 0; k < 3; ++k) {
            if (b[k] < lo[k] || a[k] > hi[k]) return 0;
            inside &= a[k] >= lo[k] && b[k] <= hi[k];
        }
        return inside ? 1 : 2;
    }
    bool constant(const int64_t a[3], const int64_t b[3], float& out) const {
        const int c = cls(a, b);
        out = c == 1 ? v : 0.0f;
        return c != 2;
    }
    void block_cells(NoAcc, int C, const int64_t blo[3], DensityBounds* out) const {
        for (int c = 0; c < 512; ++c) {
            const int64_t a[3] = {blo[0] + int64_t(c >> 6) * C, blo[1] + int64_t((c >> 3) & 7) * C, blo[2] + int64_t(c & 7) * C};
            const int64_t b[3] = {a[0] + C - 1, a[1] + C - 1, a[2] + C - 1};
            const int k = cls(a, b);
            out[c] = k == 0 ? DensityBounds{0, 0} : k == 1 ? DensityBounds{v, v} : DensityBounds{0, v};
        }
    }
};

// Fixed-point codes within [bmin, bmax], dmin rounded down, dmax up (checked against
// the decoder itself, so the stored bound always contains the exact one). Equal codes
// (lo == hi) decode exactly: the checks leave lo == hi only where the decoded value is
// both <= dmin and >= dmax.
Majorants::Code encode(float bmin, float bmax, DensityBounds c) {
    const float range = bmax - bmin;
    auto dec = [&](int code) { return Majorants::decode(bmin, bmax, 0.0f, Majorants::Code(code | code << 8)); };
    int lo = range > 0 ? int(std::floor(double(c.dmin - bmin) / range * 255.0)) : 0;
    lo = std::min(std::max(lo, 0), 255);
    while (lo > 0 && dec(lo).dmin > c.dmin) --lo;
    int hi = range > 0 ? int(std::ceil(double(c.dmax - bmin) / range * 255.0)) : 255;
    hi = std::min(std::max(hi, 0), 255);
    while (hi < 255 && dec(hi).dmax < c.dmax) ++hi;
    if (c.dmax <= bmin) hi = 0;  // an empty cell in a block whose min is 0 stays exactly 0
    if (c.dmin >= bmax) lo = 255, hi = 255;
    hi = std::max(hi, lo);
    return Majorants::Code(lo | hi << 8);
}

// A stored block's codes (bricked order) from its cells (x*64 + y*8 + z), and the value
// kExact stands for: the most frequent constant (dmin == dmax) that the codes would not
// hold exactly (tile interiors, a fog's constant inside).
float encode_block(const Majorants::Block& blk, const DensityBounds* cells, Majorants::Code* out) {
    float inexact[512];
    int n = 0;
    for (int c = 0; c < 512; ++c) {
        const Majorants::Code k = encode(blk.b.dmin, blk.b.dmax, cells[c]);
        out[Majorants::cell_index(c >> 6, (c >> 3) & 7, c & 7)] = k;
        if (cells[c].dmin == cells[c].dmax && (k & 255) != (k >> 8)) inexact[n++] = cells[c].dmax;
    }
    if (n == 0) return 0.0f;
    std::sort(inexact, inexact + n);
    float best = inexact[0];
    int run = 0, best_run = 0;
    for (int i = 0; i < n; ++i) {
        run = i > 0 && inexact[i] == inexact[i - 1] ? run + 1 : 1;
        if (run > best_run) best_run = run, best = inexact[i];
    }
    for (int c = 0; c < 512; ++c)
        if (cells[c].dmin == best && cells[c].dmax == best) out[Majorants::cell_index(c >> 6, (c >> 3) & 7, c & 7)] = Majorants::kExact;
    return best;
}

// Cost model, per voxel length of ray averaged over the structure's volume:
//   visit_cost * 1.5 * (V_stored / C + V_uniform_blocks / 8C + V_uniform_supers / 64C)
//   + sigma_max * world_scale * sum_cells(C^3 * (control ? max - min : max)).
// 1.5 / C: cells a random direction crosses per unit length in a grid of C.
// The volume rays cross is the data box (v0), the same for every candidate: walkers are
// clipped to it, so cells, blocks and supers count only their volume inside it (the
// padding of the block and super grids around it is not traversed at all).
// What a lookup costs on a grid of `bytes`, relative to a grid that stays in cache: a
// tracker's tentative collisions lie voxels apart, so on a grid far larger than the
// caches nearly every lookup goes to memory. Measured with `unit_costs` at a tracker's
// collisions: about 35 ns on the 1 MB shipped cloud, about 200 ns on the 555 MB
// production cloud, while a cell step costs the same on both (its codes are small).
// Log-linear from 1 at 4 MB to 6 at 256 MB and above. A function of the size alone,
// so that the structure (and the image's noise) does not depend on timings.
double lookup_cost_factor(double bytes) {
    constexpr double lo = 4.0 * (1 << 20), hi = 256.0 * (1 << 20), top = 6.0;
    if (!(bytes > lo)) return 1.0;
    if (bytes >= hi) return top;
    return std::exp(std::log(top) * std::log(bytes / lo) / std::log(hi / lo));
}

// A lookup's price in the cost model, per voxel length of ray and unit of density.
double lookup_price(const MajorantParams& p) { return p.lookup_cost * double(p.sigma_max) * p.world_scale; }

void evaluate(Candidate& c, const MajorantParams& p, double v0) {
    const double C = c.C;
    const double v_stored = std::min(c.v_blocks, v0);
    const double v_sup = std::min(std::max(v_stored, c.v_supers), v0);
    const double steps = 1.5 * (v_stored / C + (v_sup - v_stored) / (8 * C) + std::max(0.0, v0 - v_sup) / (64 * C));
    const double per_lookup = lookup_price(p);
    c.steps = steps;
    c.cost_max = double(p.visit_cost) * steps + per_lookup * c.s_max;
    c.cost_ctl = double(p.visit_cost) * kControlVisit * steps + per_lookup * c.s_ctl;
    c.bytes = double(sizeof(Majorants::Block)) * (c.supers + 512 * c.stored_supers) +
              (double(sizeof(Majorants::Code)) * 512 + sizeof(float)) * c.stored_blocks;
}

void grid_dims(const int lo[3], const int hi[3], int border, int C, int64_t first[3], int nb[3], int ns[3],
               double& volume) {
    volume = 1;
    for (int a = 0; a < 3; ++a) {
        first[a] = floordiv(int64_t(lo[a]) - border, int64_t(8) * C);
        nb[a] = int(floordiv(hi[a], int64_t(8) * C) - first[a] + 1);
        ns[a] = (nb[a] + 7) / 8;
        volume *= double(ns[a]) * 64.0 * C;
    }
}

int pow2_at_least(int64_t v) { return 1 << std::min(30, ilog2(std::max<int64_t>(1, v))); }

}  // namespace

template <class Source>
void Majorants::build(const Source& src, int C, const BuildProgress* progress) {
    cell_ = C;
    int64_t first[3];
    double volume;
    grid_dims(src.lo, src.hi, Source::border, C, first, nblocks_, nsupers_, volume);
    inv_cell_ = 1.0f / float(C);
    for (int a = 0; a < 3; ++a) {
        origin_[a] = int(first[a] * 8 * C);
        origin_f_[a] = float(origin_[a]);
        ncell_[a] = nblocks_[a] * 8;
        data_lo_[a] = src.box_lo[a], data_hi_[a] = src.box_hi[a];
        // As floats rounded outwards. Not padded: where the walker's clip rounds inwards,
        // the sliver left out reads at most a float rounding's share of one voxel (the
        // trilinear ramp from the zero border), as at every cell border of the DDA.
        float lo = float(data_lo_[a]), hi = float(data_hi_[a]);
        if (double(lo) > double(data_lo_[a])) lo = std::nextafter(lo, -kInf);
        if (double(hi) < double(data_hi_[a])) hi = std::nextafter(hi, kInf);
        box_lo_[a] = lo, box_hi_[a] = hi;
    }
    const size_t nsup = size_t(nsupers_[0]) * nsupers_[1] * nsupers_[2];
    struct SuperOut {
        Block b;
        std::vector<Block> blocks;
        std::vector<Code> cells;
        std::vector<float> exact;
    };
    std::vector<SuperOut> out(nsup);
    parallel_for(nsup, 1, progress, [&](size_t b, size_t e) {
        auto acc = src.accessor();
        std::vector<DensityBounds> tmp(512);
        for (size_t s = b; s < e; ++s) {
            const int sx = int(s / (size_t(nsupers_[1]) * nsupers_[2])), sy = int((s / nsupers_[2]) % nsupers_[1]),
                      sz = int(s % nsupers_[2]);
            const int sc[3] = {sx, sy, sz};
            int64_t a[3], z[3];
            for (int k = 0; k < 3; ++k)
                a[k] = origin_[k] + int64_t(sc[k]) * 64 * C, z[k] = a[k] + int64_t(64) * C - 1 + Source::border;
            SuperOut& so = out[s];
            float v;
            if (src.constant(a, z, v)) {
                so.b = Block{{std::max(v, 0.0f), std::max(v, 0.0f)}, -1};
                continue;
            }
            so.blocks.resize(512);
            bool uniform = true;
            for (int i = 0; i < 512; ++i) {
                const int lb[3] = {i >> 6, (i >> 3) & 7, i & 7};
                Block& blk = so.blocks[i];
                bool inside = true;
                for (int k = 0; k < 3; ++k) inside &= sc[k] * 8 + lb[k] < nblocks_[k];
                if (!inside) {
                    blk = Block{{0, 0}, -1};
                } else {
                    int64_t ba[3], bz[3];
                    for (int k = 0; k < 3; ++k)
                        ba[k] = a[k] + int64_t(lb[k]) * 8 * C, bz[k] = ba[k] + int64_t(8) * C - 1 + Source::border;
                    if (src.constant(ba, bz, v)) {
                        blk = Block{{std::max(v, 0.0f), std::max(v, 0.0f)}, -1};
                    } else {
                        src.block_cells(acc, C, ba, tmp.data());
                        DensityBounds u = kNone;
                        bool all_same = true;
                        for (int c = 0; c < 512; ++c) u = unite(u, tmp[c]), all_same &= same(tmp[c], tmp[0]);
                        blk.b = u;
                        if (all_same) {
                            blk.cells = -1;
                        } else {
                            blk.cells = int32_t(so.cells.size());
                            so.cells.resize(so.cells.size() + 512);
                            so.exact.push_back(encode_block(blk, tmp.data(), so.cells.data() + blk.cells));
                        }
                    }
                }
                uniform &= blk.cells < 0 && same(blk.b, so.blocks[0].b);
            }
            if (uniform) {
                so.b = Block{so.blocks[0].b, -1};
                so.blocks.clear();
            } else {
                DensityBounds u = kNone;
                for (const Block& blk : so.blocks) u = unite(u, blk.b);
                so.b = Block{u, 0};
            }
        }
    });
    // Assemble.
    size_t nblk = 0, ncell = 0;
    for (const auto& so : out) nblk += so.blocks.size(), ncell += so.cells.size();
    if (ncell / 512 > size_t(std::numeric_limits<int32_t>::max() / 512) || nblk > size_t(std::numeric_limits<int32_t>::max()))
        throw std::runtime_error("majorant structure too large");
    supers_.resize(nsup);
    blocks_.clear();
    blocks_.reserve(nblk);
    codes_.clear();
    codes_.reserve(ncell);
    exact_.clear();
    exact_.reserve(ncell / 512);
    for (size_t s = 0; s < nsup; ++s) {
        SuperOut& so = out[s];
        supers_[s] = so.b;
        if (so.blocks.empty()) {
            supers_[s].cells = -1;
            continue;
        }
        supers_[s].cells = int32_t(blocks_.size());
        const int32_t base = int32_t(codes_.size());
        for (Block blk : so.blocks) {
            if (blk.cells >= 0) blk.cells += base;
            blocks_.push_back(blk);
        }
        codes_.insert(codes_.end(), so.cells.begin(), so.cells.end());
        exact_.insert(exact_.end(), so.exact.begin(), so.exact.end());
        std::vector<Block>().swap(so.blocks);
        std::vector<Code>().swap(so.cells);
        std::vector<float>().swap(so.exact);
    }
    stored_blocks_ = codes_.size() / 512;
    finish_stats();
}

void Majorants::finish_stats() {
    cells_ = 0;
    sum_min_ = sum_max_ = 0;
    global_ = DensityBounds{};
    bool have = false;
    // n cells of bound b: a cube of side `side` cells at cell (x, y, z), whose volume inside the data box is counted.
    auto add = [&](DensityBounds b, double n, int64_t x, int64_t y, int64_t z, int64_t side) {
        if (n <= 0) return;
        global_ = have ? unite(global_, b) : b;
        have = true;
        if (!(b.dmax > 0)) return;
        const int64_t p[3] = {origin_[0] + x * cell_, origin_[1] + y * cell_, origin_[2] + z * cell_};
        const double v = overlap3(p, side * cell_, data_lo_, data_hi_);
        cells_ += size_t(n), sum_min_ += v * b.dmin, sum_max_ += v * b.dmax;
    };
    for (int sx = 0; sx < nsupers_[0]; ++sx)
        for (int sy = 0; sy < nsupers_[1]; ++sy)
            for (int sz = 0; sz < nsupers_[2]; ++sz) {
                const Block& sb = supers_[(size_t(sx) * nsupers_[1] + sy) * nsupers_[2] + sz];
                const int sc[3] = {sx, sy, sz};
                if (sb.cells < 0) {
                    double n = 1;
                    for (int k = 0; k < 3; ++k) n *= std::min(64, ncell_[k] - 64 * sc[k]);
                    add(sb.b, n, 64 * sx, 64 * sy, 64 * sz, 64);
                    continue;
                }
                for (int i = 0; i < 512; ++i) {
                    const int lb[3] = {i >> 6, (i >> 3) & 7, i & 7};
                    bool inside = true;
                    for (int k = 0; k < 3; ++k) inside &= sc[k] * 8 + lb[k] < nblocks_[k];
                    if (!inside) continue;
                    const Block& blk = blocks_[size_t(sb.cells) + i];
                    const int64_t bx = 8 * (sx * 8 + lb[0]), by = 8 * (sy * 8 + lb[1]), bz = 8 * (sz * 8 + lb[2]);
                    if (blk.cells < 0) {
                        add(blk.b, 512, bx, by, bz, 8);
                        continue;
                    }
                    for (int c = 0; c < 512; ++c) {
                        const int x = c >> 6, y = (c >> 3) & 7, z = c & 7;
                        add(cell_bounds(blk, cell_index(x, y, z)), 1, bx + x, by + y, bz + z, 1);
                    }
                }
            }
}

Majorants::Majorants(const Grid& grid, const MajorantParams& p) {
    grid.visit_scalar([&](const auto& g) { from_tree(g, p); });
}

template <class BuildT>
void Majorants::from_tree(const nanovdb::NanoGrid<BuildT>& grid, const MajorantParams& p) {
    TreeSource<BuildT> src(grid, p.progress);
    if (src.empty()) return;
    int64_t ext = 0;
    for (int a = 0; a < 3; ++a) ext = std::max<int64_t>(ext, int64_t(src.hi[a]) - src.lo[a] + 2);
    const int root = pow2_at_least(ext);
    const int depth = std::min(std::max(p.max_depth, 1), kMaxDepth);
    const int finest = std::max(1, root >> (depth - 1));
    int C, fine_cell = 0;
    std::vector<Candidate> cands;
    const double budget = std::max<double>(kMinBudget, double(p.memory_fraction) * double(grid.gridSize()));
    if (p.cell_size > 0) {
        C = pow2_at_least(p.cell_size);
        control_ = p.control || p.choose;
        src.analyze(std::min(C, 8), cands, p.progress);  // the 8-voxel bounds (cells of C >= 8 unite them)
    } else {
        MajorantParams q = p;
        q.lookup_cost = lookup_cost_factor(double(grid.gridSize()));
        for (int c = finest; c <= std::max(finest, root); c *= 2) {
            Candidate k;
            k.C = c;
            int64_t first[3];
            int nb[3], ns[3];
            grid_dims(src.lo, src.hi, 1, c, first, nb, ns, k.volume);
            k.supers = double(ns[0]) * ns[1] * ns[2];
            cands.push_back(k);
        }
        // A block of C^3-voxel cells holds at most C^3 leaves: skip the analysis of sizes
        // whose cells alone would exceed the budget.
        int g = std::min(finest, 8);
        while (g < 8 && double(src.leaves()) / (double(g) * g * g) * 512 * sizeof(Code) > budget) g *= 2;
        cands.erase(std::remove_if(cands.begin(), cands.end(), [&](const Candidate& k) { return k.C < g; }), cands.end());
        src.analyze(g, cands, p.progress);
        src.analyze_coarse(cands);
        double v0 = 1;  // the data box's volume
        for (int a = 0; a < 3; ++a) v0 *= double(src.box_hi[a] - src.box_lo[a]);
        for (auto& k : cands) evaluate(k, q, v0);
        // Each size alone, or stepped with a finer one for thinning. Free paths (half the
        // walks) then draw tentative collisions at the coarser rate, each reading the finer
        // codes (priced as a step), and look up at the finer one's; with a control
        // (decomposition) they take the finer control's collisions without lookups. Shadow
        // rays (tracking.h): ratio tracking does not thin and reads at the walked rate;
        // residual ratio tracking (the control in closed form per walked cell) reads the finer
        // codes at the walked rate and thins by the finer maximum above the walked control,
        // reading no grid where the finer cell is of one value (priced as that maximum times
        // the share of the finer majorant in cells that are not exact). The walked cells are
        // those chosen without thinning, which only adds the finer bounds where they pay:
        // coarser walked cells would change the shadow rays' variance, which the model does
        // not count (a control's closed form would weaken, ratio tracking's majorant loosen).
        struct Choice {
            double cost = 0;
            const Candidate *cell = nullptr, *fine = nullptr;
        } best_max, best_ctl;
        const double per_lookup = lookup_price(q);
        const double per_query = double(q.visit_cost) * double(q.sigma_max) * q.world_scale;
        auto offer = [](Choice& b, double cost, const Candidate* k, const Candidate* f) {
            if (!b.cell || cost < b.cost) b = Choice{cost, k, f};
        };
        for (const auto& k : cands) {
            if (k.bytes > budget) continue;
            offer(best_max, k.cost_max, &k, nullptr);
            offer(best_ctl, k.cost_ctl, &k, nullptr);
        }
        const Candidate *walked_max = best_max.cell, *walked_ctl = best_ctl.cell;
        for (const auto& f : cands) {
            if (!p.fine) break;
            if (f.bytes > kFineBytes) continue;
            if (walked_max && f.C < walked_max->C && walked_max->bytes + f.bytes <= budget) {
                const Candidate& k = *walked_max;
                offer(best_max, double(q.visit_cost) * k.steps + 0.5 * (per_query * k.s_max + per_lookup * (f.s_max + k.s_max)),
                      &k, &f);
            }
            if (walked_ctl && f.C < walked_ctl->C && walked_ctl->bytes + f.bytes <= budget) {
                const Candidate& k = *walked_ctl;
                const double above = std::max(f.s_ctl, f.s_max - (k.s_max - k.s_ctl));  // fine max over walked min
                const double shadow = f.s_max > 0 ? above * std::min(1.0, f.s_inexact / f.s_max) : 0.0;
                offer(best_ctl,
                      double(q.visit_cost) * kControlVisit * k.steps + per_query * k.s_ctl + per_lookup * 0.5 * (f.s_ctl + shadow),
                      &k, &f);
            }
        }
        // (choose: a control that covers too little of the majorant is not tracked with (the
        // plan's rule, kMinControlShare), so the cells are then tuned for sigma max.)
        auto share = [](const Choice& c) {
            const Candidate* k = c.fine ? c.fine : c.cell;
            return k && k->s_max > 0 ? 1.0 - k->s_ctl / k->s_max : 0.0;
        };
        control_ = p.choose ? best_ctl.cell && best_max.cell && best_ctl.cost < best_max.cost &&
                                  share(best_ctl) >= kMinControlShare
                            : p.control;
        const Choice& best = control_ ? best_ctl : best_max;
        C = best.cell ? best.cell->C : cands.back().C;
        fine_cell = best.fine ? best.fine->C : 0;
    }
    for (;;) {
        build(src, C, p.progress);
        // The estimate left out blocks that hold tile borders only: grow the cells if the
        // structure came out over budget (never for a forced size).
        if (p.cell_size > 0 || bytes() <= budget || C >= root) break;
        C *= 2;
    }
    depth_ = std::max(1, ilog2(std::max(1, root / C)) + 1);
    if (fine_cell > 0 && fine_cell < C) {
        auto f = std::make_unique<Majorants>();
        f->build(src, fine_cell, p.progress);
        f->depth_ = std::max(1, ilog2(std::max(1, root / fine_cell)) + 1);
        // (The estimate may fall short, as above: then no finer structure.)
        if (double(f->bytes()) <= kFineBytes && double(bytes() + f->bytes()) <= budget) fine_ = std::move(f);
    }
}

Majorants::Majorants(const IndexBox& box, float value, const MajorantParams& p) {
    if (box.empty() || !(value > 0)) return;
    BoxSource src{{box.lo[0], box.lo[1], box.lo[2]}, {box.hi[0], box.hi[1], box.hi[2]}, value, {}, {}};
    for (int a = 0; a < 3; ++a) src.box_lo[a] = box.lo[a], src.box_hi[a] = int64_t(box.hi[a]) + 1;
    int64_t ext = 0;
    for (int a = 0; a < 3; ++a) ext = std::max<int64_t>(ext, int64_t(box.hi[a]) - box.lo[a] + 1);
    const int root = pow2_at_least(ext);
    const int depth = std::min(std::max(p.max_depth, 1), kMaxDepth);
    const int finest = std::max(1, root >> (depth - 1));
    int C = p.cell_size > 0 ? pow2_at_least(p.cell_size) : 0;
    if (!C) {
        // Per axis: cells (or blocks) touching the box, and those inside it.
        auto touch = [&](int a, int64_t s) { return double(floordiv(box.hi[a], s) - floordiv(box.lo[a], s) + 1); };
        auto in = [&](int a, int64_t s) {
            return double(std::max<int64_t>(0, floordiv(int64_t(box.hi[a]) + 1, s) - floordiv(int64_t(box.lo[a]) + s - 1, s)));
        };
        double best = 0, v0 = 1;  // v0: the box's volume (its cells' parts inside it)
        for (int a = 0; a < 3; ++a) v0 *= double(int64_t(box.hi[a]) - box.lo[a] + 1);
        for (int c = finest; c <= std::max(finest, root); c *= 2) {
            Candidate k;
            k.C = c;
            double vi = 1, bt = 1, bi = 1, vbi = 1, st = 1, sti = 1, vsi = 1;
            for (int a = 0; a < 3; ++a) {
                vi *= in(a, c) * c;
                bt *= touch(a, 8 * int64_t(c)), bi *= in(a, 8 * int64_t(c)), vbi *= in(a, 8 * int64_t(c)) * 8 * c;
                st *= touch(a, 64 * int64_t(c)), sti *= in(a, 64 * int64_t(c)), vsi *= in(a, 64 * int64_t(c)) * 64 * c;
            }
            // Cells inside the box are exact (no lookups); those on its faces are [0, value].
            k.s_max = value * (v0 - vi), k.s_ctl = value * (v0 - vi), k.s_inexact = k.s_max;
            k.stored_blocks = bt - bi, k.stored_supers = st - sti, k.supers = st;
            k.v_blocks = v0 - vbi, k.v_supers = v0 - vsi;
            k.volume = st * std::pow(64.0 * c, 3);
            // (Lookups are the same with and without a control: a box's cells are exact or
            // reach 0. No control, then, under choose.)
            evaluate(k, p, v0);
            const double cost = p.control && !p.choose ? k.cost_ctl : k.cost_max;
            if (k.bytes <= double(kBoxBudget) && (!C || cost < best)) C = c, best = cost;
        }
        if (!C) C = std::max(finest, root);
    }
    control_ = p.control && !p.choose;
    build(src, C, p.progress);
    depth_ = std::max(1, ilog2(std::max(1, root / C)) + 1);
}

size_t Majorants::bytes() const {
    return sizeof(*this) + supers_.capacity() * sizeof(Block) + blocks_.capacity() * sizeof(Block) +
           codes_.capacity() * sizeof(Code) + exact_.capacity() * sizeof(float) + (fine_ ? fine_->bytes() : 0);
}

size_t Majorants::blocks() const { return stored_blocks_; }

const Majorants::Block* Majorants::block(int bx, int by, int bz) const {
    if (bx < 0 || by < 0 || bz < 0 || bx >= nblocks_[0] || by >= nblocks_[1] || bz >= nblocks_[2]) return nullptr;
    const Block& s = supers_[(size_t(bx >> 3) * nsupers_[1] + (by >> 3)) * nsupers_[2] + (bz >> 3)];
    if (s.cells < 0) return &s;
    return &blocks_[size_t(s.cells) + ((bx & 7) << 6) + ((by & 7) << 3) + (bz & 7)];
}

std::vector<Majorants::Leaf> Majorants::leaf_list() const {
    std::vector<Leaf> out;
    // Uniform blocks and supers are listed cell by cell unless that would be huge
    // (over 2^24 cells): then as one box each.
    const bool expand = cells_ <= (size_t(1) << 24);
    auto box = [&](int64_t x, int64_t y, int64_t z, int64_t n, DensityBounds b) {
        Leaf l;
        const int64_t c[3] = {x, y, z};
        for (int k = 0; k < 3; ++k) {
            l.lo[k] = float(origin_[k] + c[k] * cell_);
            l.hi[k] = float(origin_[k] + std::min<int64_t>(c[k] + n, int64_t(nblocks_[k]) * 8) * cell_);
        }
        l.b = b;
        out.push_back(l);
    };
    auto uniform = [&](int64_t x, int64_t y, int64_t z, int64_t n, DensityBounds b) {
        if (!(b.dmax > 0)) return;
        if (!expand) return box(x, y, z, n, b);
        const int64_t nx = std::min<int64_t>(n, int64_t(nblocks_[0]) * 8 - x), ny = std::min<int64_t>(n, int64_t(nblocks_[1]) * 8 - y),
                      nz = std::min<int64_t>(n, int64_t(nblocks_[2]) * 8 - z);
        for (int64_t i = 0; i < nx; ++i)
            for (int64_t j = 0; j < ny; ++j)
                for (int64_t k = 0; k < nz; ++k) box(x + i, y + j, z + k, 1, b);
    };
    for (int bx = 0; bx < nblocks_[0]; ++bx)
        for (int by = 0; by < nblocks_[1]; ++by)
            for (int bz = 0; bz < nblocks_[2]; ++bz) {
                const Block& s = supers_[(size_t(bx >> 3) * nsupers_[1] + (by >> 3)) * nsupers_[2] + (bz >> 3)];
                if (s.cells < 0) {
                    if ((bx & 7) == 0 && (by & 7) == 0 && (bz & 7) == 0) uniform(bx * 8, by * 8, bz * 8, 64, s.b);
                    continue;
                }
                const Block& blk = *block(bx, by, bz);
                if (blk.cells < 0) {
                    uniform(bx * 8, by * 8, bz * 8, 8, blk.b);
                    continue;
                }
                for (int c = 0; c < 512; ++c) {
                    const int x = c >> 6, y = (c >> 3) & 7, z = c & 7;
                    const DensityBounds b = cell_bounds(blk, cell_index(x, y, z));
                    if (b.dmax > 0) box(bx * 8 + x, by * 8 + y, bz * 8 + z, 1, b);
                }
            }
    return out;
}

// ---- walker ----------------------------------------------------------------------
//
// The walker's position is the integer cell it is in and the t at which it entered it.
// Each step finds the largest uniform unit holding that cell (a super of 64^3 cells, a
// block of 8^3, or the cell), computes the unit's exit t on each axis from the integer
// bounds (no accumulated error), and leaves through the nearest face: that axis' cell
// coordinate moves one past the unit, the others (when a unit larger than a cell was
// crossed) are recomputed at the exit point and clamped into the unit and to never move
// backwards. Every step moves one coordinate strictly forward and none back, so the walk
// ends; t never decreases.

MajorantWalker::MajorantWalker(const Majorants& m, Vec3 o, Vec3 d, float tmin, float tmax) : m_(&m) {
    done_ = true;
    if (m.ncell_[0] <= 0 || !(tmin < tmax)) return;
    const float C = float(m.cell_), ic = m.inv_cell_;
    float t0 = tmin, t1 = tmax;
    for (int a = 0; a < 3; ++a) {
        if (!std::isfinite(o[a]) || !std::isfinite(d[a])) return;
        oc_[a] = (o[a] - m.origin_f_[a]) * ic;  // exact as a division: ic is a power of two
        const float inv = 1.0f / d[a];
        if (d[a] == 0 || !std::isfinite(inv)) {
            step_[a] = 0, inv_[a] = 0, add_[a] = kInf, dc_[a] = 0, tdelta_[a] = 0;
            continue;
        }
        dc_[a] = d[a] * ic;
        step_[a] = d[a] > 0 ? 1 : -1;
        inv_[a] = C * inv;
        tdelta_[a] = std::abs(inv_[a]);
        add_[a] = 0;
    }
    // The data box (every lookup outside it is 0), not the block grid around it.
    if (!m.clip_to_data(o, d, t0, t1)) return;
    for (int a = 0; a < 3; ++a) {
        // floor, clamped into the grid (non-negative there, so truncation is floor).
        const float p = std::min(std::max(oc_[a] + t0 * dc_[a], 0.0f), float(m.ncell_[a] - 1));
        cell_[a] = int(p);
    }
    t_ = t0, tend_ = t1;
    done_ = false;
}

bool MajorantWalker::step_unit(float& t0, float& t1, DensityBounds& b, uint64_t& visits, bool merge) {
    const Majorants& m = *m_;
    const Majorants::Block& s =
        m.supers_[(size_t(cell_[0] >> 6) * size_t(m.nsupers_[1]) + size_t(cell_[1] >> 6)) * size_t(m.nsupers_[2]) +
                  size_t(cell_[2] >> 6)];
    int k = 6;
    DensityBounds ub = s.b;
    if (s.cells >= 0) {
        const Majorants::Block& bl =
            m.blocks_[size_t(s.cells) + (((cell_[0] >> 3) & 7) << 6) + (((cell_[1] >> 3) & 7) << 3) + ((cell_[2] >> 3) & 7)];
        if (bl.cells >= 0) {
            blk_ = &bl, code_ = ~0u;
            return false;
        }
        k = 3, ub = bl.b;
    }
    // A uniform super (k = 6) or block (k = 3): leave it whole, exits from its integer bounds.
    ++visits;
    int bnd[3];
    float te[3];
    for (int a = 0; a < 3; ++a) {
        const int base = (cell_[a] >> k) << k;
        bnd[a] = step_[a] > 0 ? base + (1 << k) : base;
        te[a] = (float(bnd[a]) - oc_[a]) * inv_[a] + add_[a];
    }
    const int ax = te[0] <= te[1] ? (te[0] <= te[2] ? 0 : 2) : (te[1] <= te[2] ? 1 : 2);
    const float tx = std::max(te[ax], t_);
    if (!(tx < tend_)) {
        done_ = true;
        return account(ub, tend_, t0, t1, b, merge);
    }
    const bool got = account(ub, tx, t0, t1, b, merge);
    for (int a = 0; a < 3; ++a) {
        if (a == ax || step_[a] == 0) continue;
        // The other axes at the exit point, kept inside the unit and never moved back
        // (clamped first, so truncation is floor: the unit's cells are >= 0).
        const int base = (cell_[a] >> k) << k;
        const float p = std::min(std::max(oc_[a] + tx * dc_[a], float(base)), float(base + (1 << k) - 1));
        int v = int(p);
        if (step_[a] > 0 ? v < cell_[a] : v > cell_[a]) v = cell_[a];
        cell_[a] = v;
    }
    cell_[ax] = step_[ax] > 0 ? bnd[ax] : bnd[ax] - 1;
    if (unsigned(cell_[ax]) >= unsigned(m.ncell_[ax])) done_ = true;
    tvalid_ = false;
    return got;
}

}  // namespace nimbus
