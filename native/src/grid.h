// A grid as the hot loop reads it: one sparse NanoVDB grid (scalar: float, or 16-bit
// quantised per leaf; vector: Vec3f), immutable and shared by everything that reads it (instances,
// media, emitters; see GridCache). Memory follows the active voxels and tiles,
// not the bounding box. Voxel centres sit at integer index coordinates
// (OpenVDB's convention); lookups are in index space.
#pragma once
#include <nanovdb/NanoVDB.h>
#include <cstdint>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <type_traits>
#include <vector>
#include "progress.h"
#include "vecmath.h"

namespace nimbus {

using NanoScalar = nanovdb::NanoGrid<float>;
using NanoHalf = nanovdb::NanoGrid<nanovdb::Fp16>;
using NanoVector = nanovdb::NanoGrid<nanovdb::Vec3f>;

// How a scalar grid's leaves hold their values: Blender's Volume > Render > Precision, with
// Cycles' conversion. Full: float. Half: NanoVDB's Fp16, 16-bit codes over each leaf's
// [min, max] (half the bytes). Vector grids are always Vec3f (Cycles' too).
enum class Precision : uint32_t { Full = 0, Half = 1 };

// The bytes of one NanoVDB grid. Freed with the last Grid that uses it.
class GridBytes {
public:
    virtual ~GridBytes() = default;
    virtual const void* data() const = 0;
    virtual size_t size() const = 0;
    virtual size_t huge_page_bytes() const { return 0; }  // of size(), how much is on huge pages
};

// Grid bytes in anonymous memory, on 2 MB pages where the kernel grants them (transparent
// huge pages, asked for with madvise). Tracking reads a grid at random along rays: on a grid
// far beyond the TLB's reach, every lookup in another leaf would otherwise pay a page walk
// too (under virtualisation, a two-level one). Small grids stay on ordinary pages.
class PageBytes : public GridBytes {
public:
    explicit PageBytes(size_t n);  // throws std::bad_alloc
    ~PageBytes() override;
    PageBytes(const PageBytes&) = delete;
    PageBytes& operator=(const PageBytes&) = delete;
    const void* data() const override { return p_; }
    size_t size() const override { return n_; }
    void* writable() { return p_; }  // for filling, before the grid is shared
    size_t huge_page_bytes() const override;  // what the kernel granted (reads /proc/self/smaps)

private:
    void* p_ = nullptr;
    size_t n_ = 0, mapped_ = 0;
};

// An inclusive box of index coordinates; lo > hi on any axis: empty.
struct IndexBox {
    int lo[3] = {0, 0, 0}, hi[3] = {-1, -1, -1};
    bool empty() const { return lo[0] > hi[0] || lo[1] > hi[1] || lo[2] > hi[2]; }
};

struct Grid {
    std::string name;
    std::shared_ptr<const GridBytes> bytes_;
    const NanoScalar* scalar = nullptr;  // exactly one of scalar / half / vector is set
    const NanoHalf* half = nullptr;
    const NanoVector* vector = nullptr;
    Affine index_to_file;  // index -> file (object) space; arrays: index -> world
    uint64_t nonfinite_replaced = 0;  // NaN/Inf values found on load and set to 0
    uint64_t negative_voxels = 0;     // negative voxels, set to 0 (as Cycles' lookups clamp them)
    size_t vdb_bytes = 0;             // in-core size of the grid as OpenVDB held it (0 for arrays)
    IndexBox active;                  // bounding box of the active values (voxels and tiles)

    size_t bytes() const { return bytes_ ? bytes_->size() : 0; }
    size_t huge_page_bytes() const { return bytes_ ? bytes_->huge_page_bytes() : 0; }
    bool is_vector() const { return vector != nullptr; }
    bool is_scalar() const { return scalar || half; }
    Precision precision() const { return half ? Precision::Half : Precision::Full; }
    // f(the scalar NanoVDB grid), typed by its leaves' encoding; a scalar grid only.
    template <class F>
    decltype(auto) visit_scalar(F&& f) const {
        if (half) return f(*half);
        return f(*scalar);
    }
    // Largest |value| (vectors: largest component) over the grid, from the root's statistics.
    float max_abs() const;
    // Box of the voxels whose |value| (any component) exceeds `clipping`: leaves are
    // scanned only where their statistics allow it, tiles count whole. Empty if none.
    IndexBox box_above(float clipping, const BuildProgress* progress = nullptr) const;
};
using GridPtr = std::shared_ptr<const Grid>;

// Trilinear weights of p's cell: the cell's lower corner and its fractions.
struct Cell {
    nanovdb::Coord c;
    float fx, fy, fz;
    explicit Cell(Vec3 p) {
        const float x = std::floor(p.x), y = std::floor(p.y), z = std::floor(p.z);
        c = nanovdb::Coord(int(x), int(y), int(z));
        fx = p.x - x, fy = p.y - y, fz = p.z - z;
    }
    template <class T>
    T lerp(const T v[8]) const {  // v[dx*4 + dy*2 + dz]
        const T a0 = v[0] + (v[1] - v[0]) * fz, a1 = v[2] + (v[3] - v[2]) * fz;
        const T a2 = v[4] + (v[5] - v[4]) * fz, a3 = v[6] + (v[7] - v[6]) * fz;
        const T b0 = a0 + (a1 - a0) * fy, b1 = a2 + (a3 - a2) * fy;
        return b0 + (b1 - b0) * fx;
    }
};

// Reads one grid along a ray. It holds a NanoVDB accessor, whose cached path to the
// last leaf makes the next lookup nearby cheap, so make one per ray (or thread) and
// reuse it: it is a few pointers, built without touching the tree.
template <class BuildT>
class GridReader {
public:
    using NanoGridT = nanovdb::NanoGrid<BuildT>;
    using T = typename NanoGridT::ValueType;  // float for Fp16 leaves (decoded on read)
    explicit GridReader(const NanoGridT& g) : acc_(g.tree().root()) {}

    T voxel(const nanovdb::Coord& ijk) const { return acc_.getValue(ijk); }
    // The 8 voxels around p's cell, v[dx*4 + dy*2 + dz]; one leaf fetch when they share
    // it, none when the cell is the last one read (dense media make many lookups per cell).
    void corners(const nanovdb::Coord& c, T v[8]) const {
        if (c == last_) {
            for (int n = 0; n < 8; ++n) v[n] = last_v_[n];
            return;
        }
        fetch(c, v);
        last_ = c;
        for (int n = 0; n < 8; ++n) last_v_[n] = v[n];
    }
    void fetch(const nanovdb::Coord& c, T v[8]) const {
        // Corners in c's 8^3 block come from its leaf, or are all the block's tile value
        // (no leaf: one value for the whole block); only corners past a face at 7 read
        // through the accessor (another leaf or tile).
        const auto* leaf = acc_.probeLeaf(c);
        const uint32_t o = ((c[0] & 7) << 6) | ((c[1] & 7) << 3) | (c[2] & 7);
        const int ex = (c[0] & 7) == 7, ey = (c[1] & 7) == 7, ez = (c[2] & 7) == 7;
        if (leaf && !(ex | ey | ez)) {
            v[0] = leaf->getValue(o), v[1] = leaf->getValue(o + 1);
            v[2] = leaf->getValue(o + 8), v[3] = leaf->getValue(o + 9);
            v[4] = leaf->getValue(o + 64), v[5] = leaf->getValue(o + 65);
            v[6] = leaf->getValue(o + 72), v[7] = leaf->getValue(o + 73);
            return;
        }
        const T tile = leaf ? T() : acc_.getValue(c);
        for (int n = 0; n < 8; ++n) {
            const int dx = n >> 2, dy = (n >> 1) & 1, dz = n & 1;
            if ((dx & ex) | (dy & ey) | (dz & ez))
                v[n] = acc_.getValue(nanovdb::Coord(c[0] + dx, c[1] + dy, c[2] + dz));
            else
                v[n] = leaf ? leaf->getValue(o + uint32_t(dx * 64 + dy * 8 + dz)) : tile;
        }
    }
    T trilinear(Vec3 p) const {
        const Cell cell(p);
        T v[8];
        corners(cell.c, v);
        return cell.lerp(v);
    }
    // Trilinear interpolation of f(voxel): what one-tap stochastic lookups of f give in
    // expectation (Cycles reads attributes so; f is non-linear for colour and blackbody).
    template <class F>
    auto trilinear_of(Vec3 p, F&& f) const -> decltype(f(T())) {
        const Cell cell(p);
        T v[8];
        corners(cell.c, v);
        decltype(f(T())) m[8];
        for (int n = 0; n < 8; ++n) m[n] = f(v[n]);
        return cell.lerp(m);
    }
    // Value of cell floor(p).
    T nearest(Vec3 p) const { return acc_.getValue(Cell(p).c); }

private:
    nanovdb::DefaultReadAccessor<BuildT> acc_;
    mutable nanovdb::Coord last_{std::numeric_limits<int>::min()};
    mutable T last_v_[8];
};
using VectorReader = GridReader<nanovdb::Vec3f>;

// Reads a scalar grid whatever its leaves' encoding: one branch per lookup, the same for
// every lookup of a grid (so predicted).
class ScalarReader {
public:
    explicit ScalarReader(const Grid& g) {
        if (g.half) half_.emplace(*g.half);
        else full_.emplace(*g.scalar);
    }
    float voxel(const nanovdb::Coord& ijk) const { return half_ ? half_->voxel(ijk) : full_->voxel(ijk); }
    float trilinear(Vec3 p) const { return half_ ? half_->trilinear(p) : full_->trilinear(p); }
    template <class F>
    auto trilinear_of(Vec3 p, F&& f) const -> decltype(f(0.0f)) {
        return half_ ? half_->trilinear_of(p, f) : full_->trilinear_of(p, f);
    }
    float nearest(Vec3 p) const { return half_ ? half_->nearest(p) : full_->nearest(p); }

private:
    std::optional<GridReader<float>> full_;
    std::optional<GridReader<nanovdb::Fp16>> half_;
};

// Every tile of a NanoVDB tree (the values of internal nodes and the root that are not
// children): f(origin, dim, value, active) with dim 8 (lower nodes), 128 (upper nodes)
// or 4096 (root). Leaves are not visited. `progress` (optional) is checked for cancel.
template <class BuildT, class F>
void for_each_tile(const nanovdb::NanoTree<BuildT>& tree, F&& f, const BuildProgress* progress = nullptr) {
    auto level = [&](const auto* nodes, uint32_t count) {
        using NodeT = std::remove_cv_t<std::remove_pointer_t<decltype(nodes)>>;
        constexpr int dim = int(NodeT::ChildNodeType::DIM);
        for (uint32_t i = 0; i < count; ++i) {
            if (progress && (i & 255) == 255) progress->check();
            const NodeT& node = nodes[i];
            for (auto it = node.childMask().beginOff(); it; ++it) {
                const uint32_t n = *it;
                f(node.offsetToGlobalCoord(n), dim, node.data()->getValue(n), node.valueMask().isOn(n));
            }
        }
    };
    if (const auto* lower = tree.getFirstLower()) level(lower, tree.nodeCount(1));
    if (const auto* upper = tree.getFirstUpper()) level(upper, tree.nodeCount(2));
    const auto& root = tree.root();
    using UpperT = typename std::remove_cv_t<std::remove_reference_t<decltype(root)>>::ChildNodeType;
    for (uint32_t i = 0; i < root.tileCount(); ++i) {
        const auto* tile = root.data()->tile(i);
        if (!tile->isChild()) f(tile->origin(), int(UpperT::DIM), tile->value, bool(tile->isActive()));
    }
}

// A grid with its own index -> world map.
struct PlacedGrid {
    const Grid* grid;
    Affine index_to_world;
};

// The region where Cycles (null scattering) shades a volume object: one box, the
// bounding box of every grid's box, where a grid's box is the index bounding box
// [lo, hi] of its voxels exceeding `clipping` in magnitude, dilated by `padding` (1
// for linear interpolation), as cells: [lo - padding, hi + padding + 1) in its index
// space. Each grid keeps its own transform: its box is carried through world space
// into the index space of `mask_index_to_world` and rounded outwards to whole cells
// there. Returned as inclusive cells of that index space (empty if nothing exceeds
// the clipping value). `progress` (optional) is checked for cancel.
IndexBox domain_box(const std::vector<PlacedGrid>& grids, const Affine& mask_index_to_world, float clipping,
                    int padding, const BuildProgress* progress = nullptr);

// A grid from a dense block of index-space values starting at `lo` (x stride sx ...),
// as the add-on's arrays give it: zero voxels stay inactive, NaN/Inf and negative
// values are set to 0 and counted. components = 3: values are vectors (x, y, z
// consecutive per voxel), giving a vector grid; `precision` encodes a scalar grid.
GridPtr grid_from_dense(const std::string& name, const int lo[3], const int n[3], const float* values, size_t sx,
                        size_t sy, size_t sz, const Affine& index_to_world, int components = 1,
                        const BuildProgress* progress = nullptr, Precision precision = Precision::Full);

// The inverse of grid_from_dense: the grid's values over its active box (g.active) as a
// dense block [x][y][z], a vector grid's 3 components consecutive per voxel, with the box's
// size in n (all 0 when nothing is active). For the add-on's readers of simulation caches.
std::vector<float> dense_from_grid(const Grid& g, int n[3]);

struct GridInfo {
    std::string name, type;
    int64_t active_voxels = 0;
    int bbox_min[3] = {0, 0, 0}, bbox_max[3] = {0, 0, 0};
};

// VDB I/O (vdb_io.cpp, vdb_loader.cpp). Errors are std::runtime_error with one message
// for the user naming the file (and grid) and the fault.
// A grid of a VDB file, loaded once per process: a cache keyed on the resolved path,
// the file's size and modification time, the grid name and the precision returns the
// same Grid to every caller while any of them holds it (a changed file is read again).
// Scalar grids (float, double, int32, int64, bool, mask) become float grids (or Fp16 at
// Precision::Half), vector grids Vec3f grids; active tiles stay tiles. OpenVDB reads the file in a separate reader process,
// so a fault inside OpenVDB on a corrupt file becomes an error here; `progress`
// (optional) is polled for cancel while it runs (the reader is killed and Cancelled
// thrown). Negative scalar voxels are set to 0 and counted in Grid::negative_voxels,
// NaN/Inf values in nonfinite_replaced; the background becomes 0.
GridPtr load_vdb_grid(const std::string& path, const std::string& grid_name, Precision precision,
                      const BuildProgress* progress = nullptr);
// Grids loaded so far and still held (for tests and reports): count and bytes.
struct GridCacheStats {
    size_t grids = 0, bytes = 0;
    uint64_t loads = 0, hits = 0;  // reads from files, and requests served from the cache
};
GridCacheStats grid_cache_stats();
// Names, value types, voxel counts and bounds from the file's descriptors and metadata,
// read by Nimbus' own bounds-checked scan (no OpenVDB).
std::vector<GridInfo> list_vdb_grids(const std::string& path);
// components[g] == 3: arrays[g] is [x][y][z][3], written as a vector grid.
void write_vdb(const std::string& path, const std::vector<std::string>& names,
               const std::vector<const float*>& arrays, const int dims[3],
               const Affine& index_to_world, float tolerance, const std::vector<int>& components = {});

}  // namespace nimbus
