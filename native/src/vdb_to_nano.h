// OpenVDB grid -> one NanoVDB grid, written leaf by leaf into memory the caller provides, each
// OpenVDB leaf's values released as soon as its NanoVDB leaf is written. NanoVDB's own
// converter (OpenToNanoVDB) needs the whole OpenVDB tree until the NanoVDB grid is complete, so
// a reader holds both at once: on a production grid that is the reader's peak (the OpenVDB
// float leaves plus the NanoVDB grid). Here the peak is about the OpenVDB tree alone.
//
// The result is the same grid, byte for byte, as OpenToNanoVDB's with statistics for every
// node and no checksum (node order: breadth first, children in their parents' order; the
// NanoVDB library's own gridStats fills bounds and statistics). `native.vdb_to_nano_check`
// compares the two on a file. Only vdb_io.cpp includes this (it includes OpenVDB).
#pragma once
#include <openvdb/openvdb.h>
#include <nanovdb/NanoVDB.h>
#include <nanovdb/util/GridChecksum.h>
#include <nanovdb/util/GridStats.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <malloc.h>  // malloc_trim
#include <algorithm>
#include <cstring>
#include <functional>
#include <limits>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

namespace nimbus {

// Writes grid's NanoVDB form (NanoBuildT: float or nanovdb::Fp16 from a float grid, nanovdb::Vec3f
// from a Vec3s grid) into alloc(bytes) (32-byte aligned, at least bytes; it may throw) and returns
// its size. Every leaf of `grid` has no values afterwards (its topology stays): the grid is
// spent. Fp16 leaves quantise each leaf over its [min, max] with 16 bits,
// rounded to nearest; a leaf of one value stores it exactly.
template <class NanoBuildT, class OpenGridT>
uint64_t vdb_to_nano(OpenGridT& grid, const std::function<void*(uint64_t)>& alloc) {
    using OpenTreeT = typename OpenGridT::TreeType;
    using OpenRootT = typename OpenTreeT::RootNodeType;
    using OpenUpperT = typename OpenRootT::ChildNodeType;
    using OpenLowerT = typename OpenUpperT::ChildNodeType;
    using OpenLeafT = typename OpenLowerT::ChildNodeType;
    using OpenValueT = typename OpenTreeT::ValueType;
    using NanoGridT = nanovdb::NanoGrid<NanoBuildT>;
    using NanoTreeT = nanovdb::NanoTree<NanoBuildT>;
    using NanoRootT = nanovdb::NanoRoot<NanoBuildT>;
    using NanoUpperT = nanovdb::NanoUpper<NanoBuildT>;
    using NanoLowerT = nanovdb::NanoLower<NanoBuildT>;
    using NanoLeafT = nanovdb::NanoLeaf<NanoBuildT>;
    using NanoValueT = typename NanoGridT::ValueType;
    constexpr bool fp16 = std::is_same<NanoBuildT, nanovdb::Fp16>::value;
    static_assert(OpenLeafT::LOG2DIM == 3 && OpenLowerT::LOG2DIM == 4 && OpenUpperT::LOG2DIM == 5,
                  "a 5-4-3 tree (OpenVDB's and NanoVDB's standard configuration)");
    static_assert(std::is_same<NanoBuildT, float>::value || fp16 || std::is_same<NanoBuildT, nanovdb::Vec3f>::value,
                  "float, Fp16 or Vec3f");

    // Nodes breadth first, each level's children in their parents' order: a node's children
    // are contiguous, from first[i] to first[i + 1].
    OpenRootT& root = grid.tree().root();
    std::vector<OpenUpperT*> uppers;
    std::vector<OpenLowerT*> lowers;
    std::vector<OpenLeafT*> leaves;
    std::vector<size_t> upper_first{0}, lower_first{0};
    for (auto u = root.beginChildOn(); u; ++u) {
        uppers.push_back(&*u);
        for (auto l = u->beginChildOn(); l; ++l) {
            lowers.push_back(&*l);
            for (auto f = l->beginChildOn(); f; ++f) leaves.push_back(&*f);
            lower_first.push_back(leaves.size());
        }
        upper_first.push_back(lowers.size());
    }
    const uint64_t at_tree = NanoGridT::memUsage();
    const uint64_t at_root = at_tree + NanoTreeT::memUsage();
    const uint64_t at_upper = at_root + NanoRootT::memUsage(root.getTableSize());
    const uint64_t at_lower = at_upper + uppers.size() * NanoUpperT::memUsage();
    const uint64_t at_leaf = at_lower + lowers.size() * NanoLowerT::memUsage();
    const uint64_t total = at_leaf + leaves.size() * sizeof(NanoLeafT);
    auto* buf = static_cast<uint8_t*>(alloc(total));
    if (!buf) throw std::bad_alloc();
    if (uintptr_t(buf) % NANOVDB_DATA_ALIGNMENT != 0) throw std::logic_error("misaligned NanoVDB buffer");
    std::memset(buf, 0, at_leaf);  // grid, tree, root and internal nodes (padding included)
    auto* upper_at = reinterpret_cast<NanoUpperT*>(buf + at_upper);
    auto* lower_at = reinterpret_cast<NanoLowerT*>(buf + at_lower);
    auto* leaf_at = reinterpret_cast<NanoLeafT*>(buf + at_leaf);

    auto as_nano = [](const OpenValueT& v) {  // float -> float, Vec3s -> Vec3f: the same bytes
        NanoValueT n;
        std::memcpy(static_cast<void*>(&n), &v, sizeof n);
        return n;
    };
    // Internal nodes: origin, masks, and per entry a child's offset or a tile's value.
    auto internal = [&](auto* data, const auto& open, auto* first_child) {
        data->setOrigin(open.origin());
        data->mValueMask = open.getValueMask();
        data->mChildMask = open.getChildMask();
        OpenValueT value{};
        size_t k = 0;
        for (auto it = open.cbeginChildAll(); it; ++it) {
            if (it.probeChild(value)) data->setChild(it.pos(), first_child + k++);
            else data->setValue(it.pos(), as_nano(value));
        }
    };
    static_assert(sizeof(OpenValueT) == sizeof(NanoValueT), "tile values copied as they are");
    tbb::parallel_for(size_t(0), uppers.size(), [&](size_t i) {
        internal(upper_at[i].data(), *uppers[i], lower_at + upper_first[i]);
    });
    tbb::parallel_for(size_t(0), lowers.size(), [&](size_t i) {
        internal(lower_at[i].data(), *lowers[i], leaf_at + lower_first[i]);
    });

    // Leaves, in slices: a slice's OpenVDB values are freed once it is written, and the freed
    // pages go back to the system before the next slice (free() alone keeps them in the heap).
    auto write_leaf = [&](size_t i) {
        const OpenLeafT& open = *leaves[i];
        auto* data = leaf_at[i].data();
        std::memset(static_cast<void*>(data), 0, sizeof(NanoLeafT));
        data->setOrigin(open.origin());
        data->mValueMask = open.valueMask();
        const OpenValueT* src = open.buffer().data();
        if constexpr (fp16) {
            float lo = std::numeric_limits<float>::max(), hi = -lo;
            for (int n = 0; n < 512; ++n) lo = std::min(lo, src[n]), hi = std::max(hi, src[n]);
            data->init(lo, hi, 16);  // mMinimum, mQuantum
            const double encode = 65535.0 / double(hi - lo);
            for (int n = 0; n < 512; ++n)
                data->mCode[n] = hi > lo ? uint16_t(encode * double(src[n] - lo) + 0.5) : uint16_t(0);
        } else {
            std::memcpy(static_cast<void*>(data->mValues), src, sizeof(NanoValueT) * 512);
        }
    };
    constexpr size_t kSlice = 8192;  // leaves: 16 MB of OpenVDB float values
    for (size_t s = 0; s < leaves.size(); s += kSlice) {
        const size_t e = std::min(leaves.size(), s + kSlice);
        tbb::parallel_for(tbb::blocked_range<size_t>(s, e, 64), [&](const tbb::blocked_range<size_t>& r) {
            for (size_t i = r.begin(); i != r.end(); ++i) {
                write_leaf(i);
                // The leaf keeps its masks and origin; its values go with `gone`.
                typename OpenLeafT::Buffer gone(openvdb::PartialCreate(), OpenValueT{});
                leaves[i]->swap(gone);
            }
        });
        malloc_trim(0);
    }

    // The root: every entry of the table, children in order.
    auto* rd = reinterpret_cast<NanoRootT*>(buf + at_root)->data();
    rd->mBackground = as_nano(root.background());
    rd->mMinimum = rd->mMaximum = rd->mBackground;
    rd->mBBox.min() = nanovdb::Coord::max();  // empty until gridStats
    rd->mBBox.max() = nanovdb::Coord::min();
    uint32_t root_active_tiles = 0;
    {
        OpenValueT value{};
        size_t k = 0;
        for (auto it = root.cbeginChildAll(); it; ++it) {
            auto* tile = rd->tile(rd->mTableSize++);
            if (it.probeChild(value)) {
                tile->setChild(it.getCoord(), upper_at + k++, rd);
            } else {
                tile->setValue(it.getCoord(), it.isValueOn(), as_nano(value));
                root_active_tiles += it.isValueOn() ? 1 : 0;
            }
        }
    }

    // The tree: where each level starts, node, tile and voxel counts.
    auto* td = reinterpret_cast<NanoTreeT*>(buf + at_tree)->data();
    td->setRoot(reinterpret_cast<NanoRootT*>(buf + at_root));
    td->setFirstNode(uppers.empty() ? nullptr : upper_at);
    td->setFirstNode(lowers.empty() ? nullptr : lower_at);
    td->setFirstNode(leaves.empty() ? nullptr : leaf_at);
    td->mNodeCount[0] = uint32_t(leaves.size());
    td->mNodeCount[1] = uint32_t(lowers.size());
    td->mNodeCount[2] = uint32_t(uppers.size());
    uint64_t voxels = 0;
    for (const OpenLeafT* f : leaves) voxels += f->valueMask().countOn();
    for (const OpenLowerT* l : lowers) td->mTileCount[0] += l->getValueMask().countOn();
    for (const OpenUpperT* u : uppers) td->mTileCount[1] += u->getValueMask().countOn();
    td->mTileCount[2] = root_active_tiles;
    td->mVoxelCount = voxels + uint64_t(td->mTileCount[0]) * NanoLeafT::NUM_VALUES +
                      uint64_t(td->mTileCount[1]) * NanoLowerT::NUM_VALUES +
                      uint64_t(td->mTileCount[2]) * NanoUpperT::NUM_VALUES;

    // The grid: identity, type, name (at most 255 characters: Nimbus keeps names beside the
    // grid) and the transform.
    auto* nano = reinterpret_cast<NanoGridT*>(buf);
    auto* gd = nano->data();
    gd->mMagic = NANOVDB_MAGIC_NUMBER;
    gd->mVersion = nanovdb::Version();
    gd->mFlags = uint32_t(nanovdb::GridFlags::IsBreadthFirst);
    gd->mGridIndex = 0;
    gd->mGridCount = 1;
    gd->mGridSize = total;
    std::strncpy(gd->mGridName, grid.getName().c_str(), nanovdb::GridData::MaxNameSize - 1);
    gd->mWorldBBox = nanovdb::BBox<nanovdb::Vec3R>();
    switch (grid.getGridClass()) {
    case openvdb::GRID_LEVEL_SET: gd->mGridClass = nanovdb::GridClass::LevelSet; break;
    case openvdb::GRID_FOG_VOLUME: gd->mGridClass = nanovdb::GridClass::FogVolume; break;
    case openvdb::GRID_STAGGERED: gd->mGridClass = nanovdb::GridClass::Staggered; break;
    default: gd->mGridClass = nanovdb::GridClass::Unknown;
    }
    gd->mGridType = nanovdb::mapToGridType<NanoBuildT>();
    if (!grid.transform().baseMap()->isLinear()) throw std::runtime_error("a non-linear (frustum) transform");
    const auto affine = grid.transform().baseMap()->getAffineMap();
    const openvdb::Vec3d vs = affine->voxelSize();
    gd->mVoxelSize = grid.hasUniformVoxels() ? nanovdb::Vec3R(vs[0]) : nanovdb::Vec3R(vs[0], vs[1], vs[2]);
    const openvdb::Mat4d m = affine->getMat4();
    gd->mMap.set(m, m.inverse(), 1.0);

    // Bounds and statistics of every node (the majorants' source); an empty tree has none.
    const bool any = grid.tree().hasActiveTiles() || voxels > 0;
    nanovdb::gridStats(*nano, any ? nanovdb::StatsMode::All : nanovdb::StatsMode::Disable);
    nanovdb::updateChecksum(*nano, nanovdb::ChecksumMode::Disable);
    return total;
}

}  // namespace nimbus
