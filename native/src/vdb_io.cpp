// The only translation unit that includes OpenVDB (its headers are slow to compile):
// the in-process read into NanoVDB (the reader process' work), grids from arrays, and writing.
#include <openvdb/openvdb.h>
#include <openvdb/tools/Dense.h>
#include <openvdb/tools/Prune.h>
#include <openvdb/tree/LeafManager.h>
#include <nanovdb/util/OpenToNanoVDB.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <atomic>
#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <sys/mman.h>
#include <unistd.h>
#include "grid.h"
#include "progress.h"
#include "vdb_loader.h"
#include "vdb_to_nano.h"

namespace nimbus {
namespace {

void init_openvdb() {
    static std::once_flag once;
    std::call_once(once, [] { openvdb::initialize(); });
}


}  // namespace

std::vector<GridInfo> list_vdb_grids(const std::string& path) {
    // The layout scan reads the names, types and bounds itself: OpenVDB is not needed.
    std::vector<GridInfo> out;
    for (VdbGridEntry& g : scan_vdb_file_with_offsets(path).grids) {
        g.info.name = vdb_plain_grid_name(g.name);
        out.push_back(g.info);
    }
    return out;
}

namespace {

// NanoVDB's own converter (OpenToNanoVDB), kept as the reference that vdb_to_nano is checked
// against (check_vdb_to_nano): statistics for majorants, no checksum. NanoBuildT float or Fp16
// for a float grid, Vec3f for a vector grid.
template <class NanoBuildT, class GridT>
nanovdb::GridHandle<nanovdb::HostBuffer> reference_nano(const GridT& grid) {
    using OpenBuildT = typename GridT::ValueType;
    nanovdb::OpenToNanoVDB<OpenBuildT, NanoBuildT, nanovdb::AbsDiff, nanovdb::HostBuffer> convert;
    const nanovdb::StatsMode stats = grid.tree().hasActiveTiles() || grid.tree().activeLeafVoxelCount() > 0
                                         ? nanovdb::StatsMode::All
                                         : nanovdb::StatsMode::Disable;
    return convert(grid, stats, nanovdb::ChecksumMode::Disable, 0);
}
nanovdb::GridHandle<nanovdb::HostBuffer> reference_nano(const openvdb::FloatGrid& grid, Precision precision) {
    return precision == Precision::Half ? reference_nano<nanovdb::Fp16>(grid) : reference_nano<float>(grid);
}
nanovdb::GridHandle<nanovdb::HostBuffer> reference_nano(const openvdb::Vec3SGrid& grid, Precision) {
    return reference_nano<nanovdb::Vec3f>(grid);
}

// The grid in NanoVDB form, in alloc's memory (vdb_to_nano.h: the grid's leaves are spent); its size.
uint64_t to_nano(openvdb::FloatGrid& grid, Precision precision, const std::function<void*(uint64_t)>& alloc) {
    return precision == Precision::Half ? vdb_to_nano<nanovdb::Fp16>(grid, alloc) : vdb_to_nano<float>(grid, alloc);
}
uint64_t to_nano(openvdb::Vec3SGrid& grid, Precision, const std::function<void*(uint64_t)>& alloc) {
    return vdb_to_nano<nanovdb::Vec3f>(grid, alloc);
}

bool finite_value(float v) { return std::isfinite(v); }
bool finite_value(const openvdb::Vec3s& v) {
    return std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2]);
}

// Nimbus' rules for values, in place over a tree: NaN/Inf (any component) -> 0 and counted,
// negative scalars -> 0 and counted, over active voxels and active tiles (a tile counts
// once); every inactive value and the background become 0, so the grid reads 0 wherever
// nothing is active and NanoVDB's node statistics (of active values) bound every value.
// Tiles stay tiles.
template <class TreeT>
void clean_tree(TreeT& tree, uint64_t& nonfinite, uint64_t& negative) {
    using V = typename TreeT::ValueType;
    constexpr bool scalar = std::is_same<V, float>::value;
    const V zero = openvdb::zeroVal<V>();
    auto fix = [&](V& v, bool active, uint64_t& nf, uint64_t& neg) {
        if (!active) {
            v = zero;
            return;
        }
        if (!finite_value(v)) {
            ++nf;
            v = zero;
        } else if constexpr (scalar) {
            if (v < 0.0f) {
                ++neg;
                v = zero;
            }
        }
    };
    openvdb::tree::LeafManager<TreeT> leaves(tree);
    std::atomic<uint64_t> nf_total{0}, neg_total{0};
    tbb::parallel_for(tbb::blocked_range<size_t>(0, leaves.leafCount(), 64), [&](const tbb::blocked_range<size_t>& r) {
        uint64_t nf = 0, neg = 0;
        for (size_t i = r.begin(); i != r.end(); ++i) {
            auto& leaf = leaves.leaf(i);
            V* data = leaf.buffer().data();
            const auto& mask = leaf.getValueMask();
            for (openvdb::Index n = 0; n < TreeT::LeafNodeType::SIZE; ++n) fix(data[n], mask.isOn(n), nf, neg);
        }
        nf_total += nf;
        neg_total += neg;
    });
    nonfinite += nf_total;
    negative += neg_total;
    // Tiles of the root and the internal nodes (not the leaves' voxels).
    auto it = tree.beginValueAll();
    it.setMaxDepth(it.getLeafDepth() - 1);
    for (; it; ++it) {
        V v = it.getValue();
        const V before = v;
        fix(v, it.isValueOn(), nonfinite, negative);
        if (!(v == before) || !finite_value(before)) it.setValue(v);
    }
    tree.root().setBackground(zero, false);
}

// A copy of `src` with the same topology (tiles stay tiles) and values f(value), for value
// types OpenVDB's converting copy does not take (Vec3d, Vec3i -> Vec3s).
template <class DstTreeT, class SrcTreeT, class F>
typename DstTreeT::Ptr convert_tree(const SrcTreeT& src, F f) {
    using V = typename DstTreeT::ValueType;
    auto dst = std::make_shared<DstTreeT>(src, openvdb::zeroVal<V>(), openvdb::TopologyCopy());
    openvdb::tree::LeafManager<DstTreeT> leaves(*dst);
    tbb::parallel_for(tbb::blocked_range<size_t>(0, leaves.leafCount(), 64), [&](const tbb::blocked_range<size_t>& r) {
        for (size_t i = r.begin(); i != r.end(); ++i) {
            auto& leaf = leaves.leaf(i);
            const auto* from = src.probeConstLeaf(leaf.origin());
            if (!from) continue;
            for (openvdb::Index n = 0; n < DstTreeT::LeafNodeType::SIZE; ++n) leaf.setValueOnly(n, f(from->getValue(n)));
        }
    });
    openvdb::tree::ValueAccessor<const SrcTreeT> acc(src);
    auto it = dst->beginValueAll();
    it.setMaxDepth(it.getLeafDepth() - 1);
    for (; it; ++it) it.setValue(f(acc.getValue(it.getCoord())));
    return dst;
}

void affine_of(const openvdb::math::Transform& xf, double out[12]) {
    // OpenVDB uses row vectors (p' = p M); transpose into our column convention.
    const openvdb::Mat4d m = xf.baseMap()->getAffineMap()->getMat4();
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) out[4 * i + j] = m(j, i);
        out[4 * i + 3] = m(3, i);
    }
}

template <class TreeT>
void active_box(const TreeT& tree, int32_t lo[3], int32_t hi[3]) {
    openvdb::CoordBBox bbox;
    if (!tree.evalActiveVoxelBoundingBox(bbox) || bbox.empty()) return;  // lo > hi stays
    for (int a = 0; a < 3; ++a) lo[a] = bbox.min()[a], hi[a] = bbox.max()[a];
}

}  // namespace

namespace {
// One grid read and made ready for NanoVDB: a float or a Vec3s grid, cleaned (Nimbus' value
// rules), with every header field but nano_bytes filled in.
struct PreparedGrid {
    VdbGridHeader h;
    openvdb::FloatGrid::Ptr scalar;
    openvdb::Vec3SGrid::Ptr vector;
};

PreparedGrid prepare_vdb_grid(const std::string& path, const std::string& grid_name, Precision precision) {
    init_openvdb();
    const std::string what = "grid '" + grid_name + "' in '" + path + "'";
    openvdb::GridBase::Ptr base;
    try {
        openvdb::io::File file(path);
        file.open(false);  // no delayed loading: read what we use, then close
        if (!file.hasGrid(grid_name)) throw std::runtime_error("grid '" + grid_name + "' not found in '" + path + "'");
        base = file.readGrid(grid_name);
        file.close();
    } catch (const std::runtime_error&) {
        throw;
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot read grid '" + grid_name + "' from '" + path + "': " + e.what());
    }
    if (!base->transform().isLinear())
        throw std::runtime_error(what + " has a non-linear (frustum) transform, which Nimbus does not support");

    VdbGridHeader h;
    h.magic = kVdbHeaderMagic;
    affine_of(base->transform(), h.index_to_file);
    h.vdb_bytes = uint64_t(base->memUsage());

    // Scalars as Cycles reads them: every numeric type as float, bool and mask as 0 or 1;
    // vectors as Vec3f. Value-converting tree copies keep the topology, tiles included.
    openvdb::FloatGrid::Ptr scalar;
    openvdb::Vec3SGrid::Ptr vector;
    auto scalar_from = [&](openvdb::FloatTree::Ptr tree) {
        scalar = openvdb::FloatGrid::create(tree);
    };
    auto vector_from = [&](openvdb::Vec3STree::Ptr tree) {
        vector = openvdb::Vec3SGrid::create(tree);
    };
    if (auto g = openvdb::gridPtrCast<openvdb::FloatGrid>(base)) {
        scalar = g;
    } else if (auto g = openvdb::gridPtrCast<openvdb::DoubleGrid>(base)) {
        scalar_from(std::make_shared<openvdb::FloatTree>(g->tree()));
    } else if (auto g = openvdb::gridPtrCast<openvdb::Int32Grid>(base)) {
        scalar_from(std::make_shared<openvdb::FloatTree>(g->tree()));
    } else if (auto g = openvdb::gridPtrCast<openvdb::Int64Grid>(base)) {
        scalar_from(std::make_shared<openvdb::FloatTree>(g->tree()));
    } else if (auto g = openvdb::gridPtrCast<openvdb::BoolGrid>(base)) {
        scalar_from(std::make_shared<openvdb::FloatTree>(g->tree()));
    } else if (auto g = openvdb::gridPtrCast<openvdb::MaskGrid>(base)) {
        // Active voxels and tiles read as 1, the rest as 0.
        scalar_from(std::make_shared<openvdb::FloatTree>(g->tree(), 0.0f, 1.0f, openvdb::TopologyCopy()));
    } else if (auto g = openvdb::gridPtrCast<openvdb::Vec3SGrid>(base)) {
        vector = g;
    } else if (auto g = openvdb::gridPtrCast<openvdb::Vec3DGrid>(base)) {
        vector_from(convert_tree<openvdb::Vec3STree>(
            g->tree(), [](const openvdb::Vec3d& v) { return openvdb::Vec3s(float(v[0]), float(v[1]), float(v[2])); }));
    } else if (auto g = openvdb::gridPtrCast<openvdb::Vec3IGrid>(base)) {
        vector_from(convert_tree<openvdb::Vec3STree>(
            g->tree(), [](const openvdb::Vec3i& v) { return openvdb::Vec3s(float(v[0]), float(v[1]), float(v[2])); }));
    } else {
        throw std::runtime_error(what + " holds " + base->valueType() +
                                 " values; Nimbus reads scalar grids (float, double, int32, int64, bool or mask) "
                                 "and vector grids (vec3s, vec3d or vec3i)");
    }
    const openvdb::math::Transform::Ptr xf = base->transform().copy();
    base.reset();  // a converted copy is all that is needed from here on
    // The same steps for a scalar and a vector grid.
    auto finish = [&](auto& grid, int components) {
        grid.setTransform(xf);
        grid.setName(grid_name);
        clean_tree(grid.tree(), h.nonfinite, h.negative);
        active_box(grid.tree(), h.lo, h.hi);
        h.components = components;
        h.precision = components == 1 ? uint32_t(precision) : 0;
        // A leaf of one value (uniform activity) becomes the tile it stands for (the same
        // lookups): Fp16 has no range to quantise it over.
        if (components == 1 && precision == Precision::Half) openvdb::tools::prune(grid.tree());
    };
    if (scalar) finish(*scalar, 1);
    else finish(*vector, 3);
    return PreparedGrid{h, scalar, vector};
}
}  // namespace

VdbGridHeader read_vdb_grid_in_process(const std::string& path, const std::string& grid_name, Precision precision,
                                       const std::function<void*(uint64_t bytes)>& alloc) {
    PreparedGrid g = prepare_vdb_grid(path, grid_name, precision);
    // The OpenVDB leaves are released as the NanoVDB grid is written: the reader never holds both whole.
    g.h.nano_bytes = g.scalar ? to_nano(*g.scalar, precision, alloc) : to_nano(*g.vector, precision, alloc);
    return g.h;
}

NanoConversionCheck check_vdb_to_nano(const std::string& path, const std::string& grid_name, Precision precision) {
    PreparedGrid g = prepare_vdb_grid(path, grid_name, precision);
    const auto ref = g.scalar ? reference_nano(*g.scalar, precision) : reference_nano(*g.vector, precision);
    std::unique_ptr<void, void (*)(void*)> ours(nullptr, std::free);
    const std::function<void*(uint64_t)> alloc = [&](uint64_t n) -> void* {
        ours.reset(std::aligned_alloc(NANOVDB_DATA_ALIGNMENT, (n + NANOVDB_DATA_ALIGNMENT - 1) & ~uint64_t(NANOVDB_DATA_ALIGNMENT - 1)));
        if (!ours) throw std::bad_alloc();
        std::memset(ours.get(), 0xA5, n);  // not zero: bytes the converter leaves unwritten show
        return ours.get();
    };
    NanoConversionCheck out;
    out.reference_bytes = ref.size();
    out.bytes = g.scalar ? to_nano(*g.scalar, precision, alloc) : to_nano(*g.vector, precision, alloc);
    const auto* a = static_cast<const uint8_t*>(ours.get());
    const auto* b = ref.data();
    const uint64_t n = std::min(out.bytes, out.reference_bytes);
    out.differing_bytes = std::max(out.bytes, out.reference_bytes) - n;
    for (uint64_t i = 0; i < n; ++i)
        if (a[i] != b[i]) {
            if (out.first_difference < 0) out.first_difference = int64_t(i);
            ++out.differing_bytes;
        }
    if (out.first_difference < 0 && out.bytes != out.reference_bytes) out.first_difference = int64_t(n);
    return out;
}

void read_grid_into(int fd, const std::string& path, const std::string& grid_name, Precision precision) {
    void* mapped = nullptr;
    uint64_t mapped_bytes = 0;
    const VdbGridHeader h = read_vdb_grid_in_process(path, grid_name, precision, [&](uint64_t bytes) -> void* {
        if (mapped) throw std::logic_error("the reader allocates one NanoVDB buffer");
        if (ftruncate(fd, off_t(kContainedOffset + bytes)) != 0) throw std::bad_alloc();
        void* p = mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_SHARED, fd, off_t(kContainedOffset));
        if (p == MAP_FAILED) throw std::bad_alloc();
        mapped = p;
        mapped_bytes = bytes;
        return p;
    });
    // The process exits next: no munmap needed, but keep it tidy.
    if (mapped) munmap(mapped, mapped_bytes);
    if (pwrite(fd, &h, sizeof h, off_t(kContainedInfo)) != ssize_t(sizeof h))
        throw std::runtime_error("cannot write the result");
}

GridPtr grid_from_dense(const std::string& name, const int lo[3], const int n[3], const float* values, size_t sx,
                        size_t sy, size_t sz, const Affine& index_to_world, int components,
                        const BuildProgress* progress, Precision precision) {
    if (components != 1 && components != 3)
        throw std::invalid_argument("grid_from_dense: components must be 1 or 3");
    for (int a = 0; a < 3; ++a)
        if (n[a] < 0) throw std::invalid_argument("grid_from_dense: negative size");
    init_openvdb();
    VdbGridHeader h;
    h.magic = kVdbHeaderMagic;
    h.components = uint32_t(components);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) h.index_to_file[4 * i + j] = index_to_world.m[i][j];
    const openvdb::Coord origin(lo[0], lo[1], lo[2]);
    // Leaf by leaf: each 8^3 block of the array fills one leaf, kept if any voxel is non-zero.
    auto fill = [&](auto& tree, auto read) {
        using TreeT = std::decay_t<decltype(tree)>;
        using LeafT = typename TreeT::LeafNodeType;
        using V = typename TreeT::ValueType;
        const openvdb::Coord first = origin & ~(LeafT::DIM - 1);
        const openvdb::Coord last(lo[0] + n[0] - 1, lo[1] + n[1] - 1, lo[2] + n[2] - 1);
        if (n[0] == 0 || n[1] == 0 || n[2] == 0) return;
        for (int bx = first.x(); bx <= last.x(); bx += LeafT::DIM) {
            if (progress) progress->check();
            for (int by = first.y(); by <= last.y(); by += LeafT::DIM)
                for (int bz = first.z(); bz <= last.z(); bz += LeafT::DIM) {
                    std::unique_ptr<LeafT> leaf;
                    for (int x = std::max(bx, lo[0]); x < std::min(bx + int(LeafT::DIM), lo[0] + n[0]); ++x)
                        for (int y = std::max(by, lo[1]); y < std::min(by + int(LeafT::DIM), lo[1] + n[1]); ++y)
                            for (int z = std::max(bz, lo[2]); z < std::min(bz + int(LeafT::DIM), lo[2] + n[2]);
                                 ++z) {
                                const size_t at = size_t(x - lo[0]) * sx + size_t(y - lo[1]) * sy +
                                                  size_t(z - lo[2]) * sz;
                                const V v = read(at);
                                if (v == openvdb::zeroVal<V>()) continue;
                                if (!leaf)
                                    leaf.reset(new LeafT(openvdb::Coord(bx, by, bz), openvdb::zeroVal<V>(), false));
                                leaf->setValueOn(openvdb::Coord(x, y, z), v);
                            }
                    if (leaf) tree.addLeaf(leaf.release());
                }
        }
        // A constant block becomes a tile (tolerance 0: exact values only).
        openvdb::tools::prune(tree, openvdb::zeroVal<V>());
    };
    std::shared_ptr<const GridBytes> bytes;
    // The same steps for a scalar and a vector grid once its tree is filled.
    auto finish = [&](auto& grid) {
        if (progress) progress->check();
        active_box(grid.tree(), h.lo, h.hi);
        h.precision = components == 1 ? uint32_t(precision) : 0;
        std::shared_ptr<PageBytes> page;  // built in place, in memory that lookups read fast
        const std::function<void*(uint64_t)> alloc = [&](uint64_t n) -> void* {
            if (page) throw std::logic_error("the converter allocates one NanoVDB buffer");
            page = std::make_shared<PageBytes>(size_t(n));
            return page->writable();
        };
        h.nano_bytes = to_nano(grid, precision, alloc);
        bytes = std::move(page);
    };
    if (components == 1) {
        auto grid = openvdb::FloatGrid::create(0.0f);
        fill(grid->tree(), [&](size_t at) {
            float v = values[at];
            if (!std::isfinite(v)) {
                ++h.nonfinite;
                return 0.0f;
            }
            if (v < 0.0f) {  // Cycles clamps each stochastic lookup: in expectation, the voxels
                ++h.negative;
                return 0.0f;
            }
            return v;
        });
        finish(*grid);
    } else {
        auto grid = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
        fill(grid->tree(), [&](size_t at) {
            const openvdb::Vec3s v(values[at], values[at + 1], values[at + 2]);
            if (!finite_value(v)) {
                ++h.nonfinite;
                return openvdb::Vec3s(0.0f);
            }
            return v;
        });
        finish(*grid);
    }
    return grid_from_nano(std::move(bytes), h, name, "grid '" + name + "'");
}

void write_vdb(const std::string& path, const std::vector<std::string>& names,
               const std::vector<const float*>& arrays, const int dims[3],
               const Affine& index_to_world, float tolerance, const std::vector<int>& components) {
    init_openvdb();
    openvdb::Mat4d m(openvdb::Mat4d::identity());
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) m(j, i) = index_to_world.m[i][j];
        m(3, i) = index_to_world.m[i][3];
    }
    auto xf = openvdb::math::Transform::createLinearTransform(m);
    openvdb::GridPtrVec grids;
    openvdb::CoordBBox box(openvdb::Coord(0, 0, 0), openvdb::Coord(dims[0] - 1, dims[1] - 1, dims[2] - 1));
    for (size_t g = 0; g < names.size(); ++g) {
        if (g < components.size() && components[g] == 3) {  // a vector grid, [x][y][z][3]
            auto grid = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
            auto acc = grid->getAccessor();
            size_t n = 0;
            for (int x = 0; x < dims[0]; ++x)
                for (int y = 0; y < dims[1]; ++y)
                    for (int z = 0; z < dims[2]; ++z, n += 3) {
                        const float* v = arrays[g] + n;
                        if (std::abs(v[0]) > tolerance || std::abs(v[1]) > tolerance || std::abs(v[2]) > tolerance)
                            acc.setValueOn(openvdb::Coord(x, y, z), openvdb::Vec3s(v[0], v[1], v[2]));
                    }
            openvdb::tools::prune(grid->tree(), openvdb::Vec3s(0.0f));  // constant blocks as tiles
            grid->setTransform(xf);
            grid->setName(names[g]);
            grids.push_back(grid);
            continue;
        }
        // Arrays arrive C-ordered as [x][y][z]: z fastest, which OpenVDB calls LayoutZYX.
        openvdb::tools::Dense<const float, openvdb::tools::LayoutZYX> dense(box, arrays[g]);
        auto grid = openvdb::FloatGrid::create(0.0f);
        // Serial: on the caller's thread, in its floating-point mode. TBB's workers may carry
        // flush-to-zero / denormals-are-zero from an Embree BVH build (mesh domains) earlier in
        // the process, which would turn denormal voxels into background.
        openvdb::tools::copyFromDense(dense, *grid, tolerance, /*serial=*/true);
        // copyFromDense drops NaN (it compares unequal to everything); keep the file faithful.
        auto acc = grid->getAccessor();
        const size_t count = size_t(dims[0]) * dims[1] * dims[2];
        for (size_t n = 0; n < count; ++n)
            if (std::isnan(arrays[g][n])) {
                int x = int(n / (size_t(dims[1]) * dims[2])), y = int((n / dims[2]) % dims[1]), z = int(n % dims[2]);
                acc.setValueOn(openvdb::Coord(x, y, z), arrays[g][n]);
            }
        openvdb::tools::prune(grid->tree(), 0.0f);  // constant blocks (a uniform interior) as tiles
        grid->setTransform(xf);
        grid->setName(names[g]);
        grid->setGridClass(openvdb::GRID_FOG_VOLUME);
        grids.push_back(grid);
    }
    try {
        openvdb::io::File file(path);
        file.write(grids);
        file.close();
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot write VDB file " + path + ": " + e.what());
    }
}

}  // namespace nimbus
