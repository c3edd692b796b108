#include "adjoint.h"
#include <algorithm>
#include <cmath>

namespace nimbus {
namespace {
// A cell or block with n samples of sum s reads (s + k m) / (n + k), m the global mean: sparse
// ones lean on the mean instead of on one or two noisy paths.
constexpr double kShrink = 2.0;
// No guess below this share of the global mean: roulette by a guess of nearly 0 would end
// paths with probability near 1 and give the survivors huge weights.
constexpr double kFloor = 0.05;
}  // namespace

AdjointCache::AdjointCache(const std::vector<AdjointPath>& paths) {
    // The box of every vertex, then each vertex's carried-back radiance (after its next-event
    // estimate, per unit weight) into its cell.
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    double total = 0.0, image = 0.0;
    size_t used = 0;  // vertices with a finite carried-back radiance
    for (const AdjointPath& p : paths) {
        image += std::max(0.0f, p.value - p.seen);
        for (const AdjointPath::Vertex& v : p.vertices)
            for (int a = 0; a < 3; ++a) lo[a] = std::min(lo[a], double(v.x[a])), hi[a] = std::max(hi[a], double(v.x[a]));
        vertices_ += p.vertices.size();
    }
    const double image_mean = paths.empty() ? 0.0 : image / double(paths.size());
    const size_t n = size_t(kCells) * kCells * kCells;
    std::vector<double> sum(n, 0.0), count(n, 0.0);
    for (int a = 0; a < 3; ++a) {
        const double ext = vertices_ ? std::max(hi[a] - lo[a], 1e-6) : 1.0;
        lo_[a] = float(lo[a] - 1e-3 * ext);
        scale_[a] = float(double(kCells) / (ext * (1.0 + 2e-3)));
    }
    for (const AdjointPath& p : paths)
        for (const AdjointPath::Vertex& v : p.vertices) {
            if (!(v.w > 0.0f)) continue;
            const double carried = std::max(0.0, double(p.value) - double(v.before)) / double(v.w);
            if (!std::isfinite(carried)) continue;
            const size_t i = cell_of(v.x);
            sum[i] += carried, count[i] += 1.0, total += carried, ++used;
        }
    const double mean = used ? total / double(used) : 0.0;
    usable_ = mean > 0.0 && std::isfinite(mean) && image_mean > 0.0 && std::isfinite(image_mean);
    if (!usable_) return;
    cells_.resize(n);
    for (size_t i = 0; i < n; ++i)
        cells_[i] = float(std::max((sum[i] + kShrink * mean) / (count[i] + kShrink), kFloor * mean));
    // Pixel values per block of the image.
    const size_t nb = size_t(kScreen) * kScreen;
    std::vector<double> bsum(nb, 0.0), bcount(nb, 0.0);
    for (const AdjointPath& p : paths) {
        const size_t b = block_of(p.u, p.v);
        bsum[b] += std::max(0.0f, p.value - p.seen);
        bcount[b] += 1.0;
    }
    blocks_.resize(nb);
    for (size_t i = 0; i < nb; ++i)
        blocks_[i] = float(std::max((bsum[i] + kShrink * image_mean) / (bcount[i] + kShrink), kFloor * image_mean));
}

size_t AdjointCache::cell_of(Vec3 x) const {
    size_t i = 0;
    for (int a = 0; a < 3; ++a) {
        const float q = (x[a] - lo_[a]) * scale_[a];
        const int c = q >= 0.0f ? std::min(int(q), kCells - 1) : 0;  // (NaN: cell 0)
        i = i * kCells + size_t(c);
    }
    return i;
}

size_t AdjointCache::block_of(float u, float v) const {
    const int bx = u >= 0.0f ? std::min(int(u * kScreen), kScreen - 1) : 0;
    const int by = v >= 0.0f ? std::min(int(v * kScreen), kScreen - 1) : 0;
    return size_t(by) * kScreen + size_t(bx);
}

float AdjointCache::radiance(Vec3 x) const { return cells_[cell_of(x)]; }

float AdjointCache::pixel(float u, float v) const { return blocks_[block_of(u, v)]; }

}  // namespace nimbus
