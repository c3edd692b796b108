// Adjoint-driven Russian roulette and splitting (Vorba and Křivánek 2016; docs/methods.md).
// A path vertex x with weight w will still bring its pixel about w L(x), where L(x) is the
// radiance a path carries back from x beyond its next-event estimate. Against the pixel's
// value I, the ratio r = w L(x) / I says whether the path is worth more than its share (then
// it is split into copies of weight w / n) or less (then Russian roulette ends it with
// probability 1 - r, and survivors weigh w / r). Both keep the estimate unbiased for any L
// and I; good guesses only make it cheaper.
//
// L and I come from a short pre-pass (a fixed number of camera paths from a fixed seed,
// the same for any thread count or sample range), frozen before the main samples: images
// stay a function of (seed, pixel, sample), and sample ranges of one seed still merge exactly.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>
#include "vecmath.h"

namespace nimbus {

// What a pre-pass path left: its camera position (u, v), its value, what of it came before
// the first scattering vertex (seen straight through: background, emission), and per
// scattering vertex the position, the weight there and the radiance gathered up to and
// including that vertex's next-event estimate (so that the rest is what the path carried
// back from it).
struct AdjointPath {
    struct Vertex {
        Vec3 x;
        float w, before;
    };
    float u = 0, v = 0, value = 0, seen = 0;
    std::vector<Vertex> vertices;
};

class AdjointCache {
public:
    static constexpr int kPrepassSide = 64;  // pre-pass paths: one per cell of a 64 x 64 grid over the image
    static constexpr int kCells = 16;        // radiance cells per axis over the pre-pass vertices' box
    static constexpr int kScreen = 32;       // pixel-value blocks per image axis
    // Copies per split, and branches per camera sample (beyond: no more splits). Measured on
    // the HDRI-lit cloud (64 bounces): wider caps lower the variance per sample less than
    // they add time.
    static constexpr int kMaxSplit = 4;
    static constexpr int kMaxBranches = 16;

    // From the pre-pass paths, in their order (the build is a function of them alone).
    explicit AdjointCache(const std::vector<AdjointPath>& paths);
    // False when no pre-pass path carried light back from a vertex: nothing to go by.
    bool usable() const { return usable_; }
    float radiance(Vec3 x) const;      // L: the cell's mean, shrunk towards the global mean
    // I: the block's mean of what paths bring their pixels through scattering (the rest, seen
    // straight through, has no vertex to split or end), shrunk towards the image's mean.
    float pixel(float u, float v) const;
    size_t vertices() const { return vertices_; }

private:
    size_t cell_of(Vec3 x) const;            // x's radiance cell (outside the box: the nearest)
    size_t block_of(float u, float v) const;  // (u, v)'s image block
    float lo_[3] = {0, 0, 0}, scale_[3] = {0, 0, 0};
    std::vector<float> cells_, blocks_;
    bool usable_ = false;
    size_t vertices_ = 0;
};

// The weight window of width s (> 1) around r = 1, as Vorba and Křivánek: below 2 / (1 + s)
// roulette (survival probability r, at least kMinSurvival), above s times that a split into
// ceil(r) copies (at most `max_copies`). Returns the copies (0: ended) and the factor on w.
struct WindowStep {
    int copies;
    float scale;
};
inline WindowStep weight_window(float r, float s, float u, int max_copies) {
    constexpr float kMinSurvival = 0.02f;  // a guess of L = 0 must not end paths that carry light
    const float lo = 2.0f / (1.0f + s), hi = s * lo;
    if (!(r >= lo)) {  // (NaN too)
        const float q = std::max(std::isfinite(r) ? r : 0.0f, kMinSurvival);
        return u < q ? WindowStep{1, 1.0f / q} : WindowStep{0, 0.0f};
    }
    if (r > hi && max_copies > 1) {
        const int n = int(std::min(std::ceil(r), float(max_copies)));
        return WindowStep{n, 1.0f / float(n)};
    }
    return WindowStep{1, 1.0f};
}

}  // namespace nimbus
