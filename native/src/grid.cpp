// Grid statistics and boxes over the NanoVDB tree (no OpenVDB here: the reader process and
// the fuzz harness link this too).
#include "grid.h"
#include <algorithm>
#include <climits>
#include <cmath>
#include <cstring>
#include <cstdio>
#include <new>
#include <stdexcept>
#include <sys/mman.h>

namespace nimbus {
namespace {

// |value| as box_above tests it: vectors by their largest component.
float magnitude(float v) { return std::abs(v); }
float magnitude(const nanovdb::Vec3f& v) { return std::max(std::abs(v[0]), std::max(std::abs(v[1]), std::abs(v[2]))); }
// A bound of magnitude() over a node from its statistics: NanoVDB's extrema of vectors are
// the vectors of least and greatest length, and a length bounds every component.
float stat_bound(float lo, float hi) { return std::max(std::abs(lo), std::abs(hi)); }
float stat_bound(const nanovdb::Vec3f&, const nanovdb::Vec3f& hi) { return hi.length(); }
// A bound of magnitude() over every value of a leaf. Float and vector leaves: from their
// statistics. Fp16 leaves: from the range of their codes, [minimum, minimum + 65535 quantum]
// (decoded as code * quantum + minimum), so no rounding of the quantised statistics can
// make it smaller than a value.
template <class LeafT>
float leaf_bound(const LeafT& leaf) { return stat_bound(leaf.minimum(), leaf.maximum()); }
float leaf_bound(const nanovdb::NanoLeaf<nanovdb::Fp16>& leaf) {
    const auto* d = leaf.data();
    return stat_bound(d->mMinimum, 65535.0f * d->mQuantum + d->mMinimum);
}

struct BoxAcc {
    int lo[3] = {INT_MAX, INT_MAX, INT_MAX}, hi[3] = {INT_MIN, INT_MIN, INT_MIN};
    void add(const nanovdb::Coord& a, const nanovdb::Coord& b) {
        for (int k = 0; k < 3; ++k) {
            lo[k] = std::min(lo[k], a[k]);
            hi[k] = std::max(hi[k], b[k]);
        }
    }
    void add(const nanovdb::Coord& a) { add(a, a); }
    IndexBox box() const {
        IndexBox b;
        if (lo[0] > hi[0]) return b;
        for (int k = 0; k < 3; ++k) b.lo[k] = lo[k], b.hi[k] = hi[k];
        return b;
    }
};

template <class BuildT>
IndexBox box_above_of(const nanovdb::NanoGrid<BuildT>& grid, float clipping, const BuildProgress* progress) {
    using TreeT = typename nanovdb::NanoGrid<BuildT>::TreeType;
    const TreeT& tree = grid.tree();
    BoxAcc acc;
    // Leaves: skipped where their statistics say nothing exceeds the clipping value; taken
    // whole (their active bbox) where everything does; scanned otherwise.
    if (const auto* leaves = tree.getFirstLeaf()) {
        const uint32_t count = tree.nodeCount(0);
        for (uint32_t i = 0; i < count; ++i) {
            if (progress && (i & 4095) == 4095) progress->check();
            const auto& leaf = leaves[i];
            if (leaf.valueMask().isOff()) continue;
            if (!(leaf_bound(leaf) > clipping)) continue;
            if constexpr (std::is_same<BuildT, float>::value) {
                if (std::min(std::abs(leaf.minimum()), std::abs(leaf.maximum())) > clipping &&
                    (leaf.minimum() >= 0.0f) == (leaf.maximum() >= 0.0f)) {
                    const auto b = leaf.bbox();
                    acc.add(b.min(), b.max());
                    continue;
                }
            }
            const nanovdb::Coord o = leaf.origin();
            for (auto it = leaf.valueMask().beginOn(); it; ++it) {
                const uint32_t n = *it;
                if (magnitude(leaf.getValue(n)) > clipping)
                    acc.add(nanovdb::Coord(o[0] + int(n >> 6), o[1] + int((n >> 3) & 7), o[2] + int(n & 7)));
            }
        }
    }
    // Active tiles whose value exceeds the clipping value, as whole boxes.
    for_each_tile(tree, [&](const nanovdb::Coord& o, int dim, const auto& v, bool active) {
        if (active && magnitude(v) > clipping) acc.add(o, o + nanovdb::Coord(dim - 1));
    }, progress);
    return acc.box();
}

}  // namespace

float Grid::max_abs() const {
    if (active.empty()) return 0.0f;  // an empty tree has no statistics
    if (is_scalar())
        return visit_scalar([](const auto& g) { return stat_bound(g.tree().root().minimum(), g.tree().root().maximum()); });
    if (vector) return stat_bound(vector->tree().root().minimum(), vector->tree().root().maximum());
    return 0.0f;
}

IndexBox Grid::box_above(float clipping, const BuildProgress* progress) const {
    if (active.empty()) return IndexBox();
    if (is_scalar()) return visit_scalar([&](const auto& g) { return box_above_of(g, clipping, progress); });
    if (vector) return box_above_of(*vector, clipping, progress);
    return IndexBox();
}

IndexBox domain_box(const std::vector<PlacedGrid>& grids, const Affine& mask_index_to_world, float clipping,
                    int padding, const BuildProgress* progress) {
    // Cells [lo, hi] (inclusive) of the mask, in its index space.
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    const Affine world_to_mask = mask_index_to_world.inverse();
    for (const PlacedGrid& pg : grids) {
        if (progress) progress->check();
        const IndexBox b = pg.grid->box_above(clipping, progress);
        if (b.empty()) continue;  // nothing above the clipping value
        const int* glo = b.lo;
        const int* ghi = b.hi;
        if (std::memcmp(pg.index_to_world.m, mask_index_to_world.m, sizeof pg.index_to_world.m) == 0) {
            for (int a = 0; a < 3; ++a) {
                lo[a] = std::min(lo[a], double(glo[a]) - padding);
                hi[a] = std::max(hi[a], double(ghi[a]) + padding);
            }
            continue;
        }
        // Another transform: the box's corners in the mask's index space, rounded
        // outwards to cells (a small tolerance keeps aligned grids exact).
        const Affine to_mask = world_to_mask * pg.index_to_world;
        double clo[3] = {1e300, 1e300, 1e300}, chi[3] = {-1e300, -1e300, -1e300};
        for (int c = 0; c < 8; ++c) {
            Vec3 p(float((c & 1) ? double(ghi[0]) + padding + 1 : double(glo[0]) - padding),
                   float((c & 2) ? double(ghi[1]) + padding + 1 : double(glo[1]) - padding),
                   float((c & 4) ? double(ghi[2]) + padding + 1 : double(glo[2]) - padding));
            const Vec3 q = to_mask.point(p);
            const double qa[3] = {q.x, q.y, q.z};
            for (int a = 0; a < 3; ++a) {
                clo[a] = std::min(clo[a], qa[a]);
                chi[a] = std::max(chi[a], qa[a]);
            }
        }
        for (int a = 0; a < 3; ++a) {
            if (!std::isfinite(clo[a]) || !std::isfinite(chi[a]) || std::abs(clo[a]) > 1e9 || std::abs(chi[a]) > 1e9)
                throw std::runtime_error("the grids' transforms place their boxes too far apart for one domain");
            lo[a] = std::min(lo[a], std::floor(clo[a] + 1e-3));
            hi[a] = std::max(hi[a], std::ceil(chi[a] - 1e-3) - 1.0);
        }
    }
    IndexBox out;
    if (lo[0] > hi[0] || lo[1] > hi[1] || lo[2] > hi[2]) return out;  // nothing above the clipping value
    for (int a = 0; a < 3; ++a) {
        if (lo[a] < double(INT_MIN) || hi[a] > double(INT_MAX))
            throw std::runtime_error("the grids' transforms place their boxes too far apart for one domain");
        out.lo[a] = int(lo[a]);
        out.hi[a] = int(hi[a]);
    }
    return out;
}


std::vector<float> dense_from_grid(const Grid& g, int n[3]) {
    const IndexBox& b = g.active;
    for (int a = 0; a < 3; ++a) n[a] = b.empty() ? 0 : b.hi[a] - b.lo[a] + 1;
    const int comp = g.is_vector() ? 3 : 1;
    std::vector<float> out(size_t(n[0]) * n[1] * n[2] * comp);
    if (out.empty()) return out;
    auto fill = [&](auto&& value) {
        float* o = out.data();
        for (int x = b.lo[0]; x <= b.hi[0]; ++x)
            for (int y = b.lo[1]; y <= b.hi[1]; ++y)
                for (int z = b.lo[2]; z <= b.hi[2]; ++z, o += comp) value(nanovdb::Coord(x, y, z), o);
    };
    if (g.is_vector()) {
        VectorReader rd(*g.vector);
        fill([&](const nanovdb::Coord& c, float* o) {
            const nanovdb::Vec3f v = rd.voxel(c);
            o[0] = v[0], o[1] = v[1], o[2] = v[2];
        });
    } else {
        ScalarReader rd(g);
        fill([&](const nanovdb::Coord& c, float* o) { *o = rd.voxel(c); });
    }
    return out;
}

namespace {
constexpr size_t kHugePage = size_t(2) << 20;
}

PageBytes::PageBytes(size_t n) : n_(n) {
    const size_t page = 4096;
    mapped_ = std::max(page, (n + page - 1) / page * page);
    if (mapped_ < kHugePage) {  // no whole huge page in it: no alignment needed
        p_ = mmap(nullptr, mapped_, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
        if (p_ == MAP_FAILED) throw std::bad_alloc();
        return;
    }
    // Over-map by one huge page, then trim to a 2 MB-aligned start (huge pages need it).
    void* raw = mmap(nullptr, mapped_ + kHugePage, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (raw == MAP_FAILED) throw std::bad_alloc();
    const uintptr_t r = uintptr_t(raw), a = (r + kHugePage - 1) & ~(kHugePage - 1);
    if (a > r) munmap(raw, a - r);
    if (r + kHugePage > a) munmap(reinterpret_cast<void*>(a + mapped_), r + kHugePage - a);
    p_ = reinterpret_cast<void*>(a);
    madvise(p_, mapped_, MADV_HUGEPAGE);  // advice: where refused (THP off), ordinary pages
}

PageBytes::~PageBytes() {
    if (p_) munmap(p_, mapped_);
}

size_t PageBytes::huge_page_bytes() const {
    // /proc/self/smaps: the AnonHugePages line of the mapping that holds p_ (the kernel may
    // have merged it with a neighbour: then at most our own size).
    FILE* f = std::fopen("/proc/self/smaps", "r");
    if (!f) return 0;
    char line[512];
    bool ours = false, found = false;
    size_t kb = 0;
    const unsigned long at = uintptr_t(p_);
    while (!found && std::fgets(line, sizeof line, f)) {
        unsigned long lo = 0, hi = 0;
        char dash = 0;
        if (std::sscanf(line, "%lx%c%lx ", &lo, &dash, &hi) == 3 && dash == '-') {
            ours = lo <= at && at < hi;
            continue;
        }
        found = ours && std::sscanf(line, "AnonHugePages: %zu kB", &kb) == 1;
    }
    std::fclose(f);
    return found ? std::min(kb * 1024, mapped_) : 0;
}

}  // namespace nimbus
