// Volumetric path tracer: delta-tracked free paths, next-event estimation to
// suns and the world at every scattering vertex, phase-function sampling.
#pragma once
#include <atomic>
#include "adjoint.h"
#include "scene.h"

namespace nimbus {

// Light passes, as Cycles splits them: Combined is everything; Volume Direct is
// light scattered once towards the camera (next-event estimation at the first
// vertex), Volume Indirect everything scattered at later vertices (including
// emission seen through them), Emission the volume emission seen directly.
// The light passes, then the denoising features (settings.denoising_passes, Cycles' Denoising
// Albedo and Denoising Normal: what its film writes for a camera ray's first volume segment).
enum Pass { kCombined = 0, kVolumeDirect, kVolumeIndirect, kEmission, kDenoisingAlbedo, kDenoisingNormal, kPassCount };
constexpr int kLightPassCount = kDenoisingAlbedo;
struct PathSample {
    RGB L[kPassCount];
    // What the camera ray sees straight through the media of a holdout surface or, with Film
    // Transparent, of the background: the average of its weight there (Cycles' "transparent");
    // the pixel's alpha is 1 - its mean.
    float transparent = 0.0f;
    // Cycles' mist accumulation, (1 - mist(d)) times the average weight, at the camera ray's
    // first real collision (settings.mist_pass): the Mist pass is 1 - its mean.
    float mist = 0.0f;
    // Cryptomatte (settings.cryptomatte): the volume description of the camera ray's first real
    // collision (-1: none) and the average path weight there, from a free path of its own.
    int crypto = -1;
    float crypto_w = 0.0f;
};
constexpr int kMistPass = kPassCount;  // Session::read_pixels: the Mist pass (not an RGB pass)

// The channel a camera path tracks and its starting weight. Model no more than the
// scene needs: grey media track one channel that stands for all three (0, weight 1);
// chromatic media either track one channel per path (chosen uniformly, weighted by
// 3: delta tracking's baseline) or all three at once with per-channel weights
// (spectral tracking, -1).
int path_channel(const Scene& scene, Rng& rng, RGB& w);

// Transmittance over [tmin, tmax] of the ray (the plan's shadow estimator), 0 where a
// holdout surface lies in between: surfaces block light.
RGB visibility(const Scene& scene, const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats);

// Radiance estimate of one camera sample through (u, v) on the image plane.
// If `cancel` is given and becomes true, the path stops at its next vertex (the
// caller discards the sample): one sample is bounded work at any bounce count.
// With a usable `adjoint`, Russian roulette and splitting follow its weight window
// (settings.adjoint_window) at every vertex; with `record` (the pre-pass), the path's
// vertices are written there and roulette is the plain one.
PathSample trace_camera_sample(const Scene& scene, float u, float v, Rng& rng, Stats& stats,
                               const std::atomic<bool>* cancel = nullptr, const AdjointCache* adjoint = nullptr,
                               AdjointPath* record = nullptr);

}  // namespace nimbus
