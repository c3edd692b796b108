// Henyey-Greenstein phase function with Cycles' convention: cos_theta is the
// cosine between the incoming propagation direction and the outgoing one, so
// g > 0 scatters forward.
#pragma once
#include "rng.h"
#include "vecmath.h"

namespace nimbus {

inline float hg_eval(float cos_theta, float g) {
    float d = 1.0f + g * g - 2.0f * g * cos_theta;
    return (1.0f - g * g) / (4.0f * kPi * d * std::sqrt(d));
}

// Sample a new direction around `wi` (the propagation direction); pdf == eval.
inline Vec3 hg_sample(Vec3 wi, float g, float u1, float u2) {
    float cos_theta;
    if (std::abs(g) < 1e-3f) {
        cos_theta = 1.0f - 2.0f * u1;
    } else {
        float s = (1.0f - g * g) / (1.0f - g + 2.0f * g * u1);
        cos_theta = (1.0f + g * g - s * s) / (2.0f * g);
    }
    cos_theta = std::min(std::max(cos_theta, -1.0f), 1.0f);
    float sin_theta = std::sqrt(std::max(0.0f, 1.0f - cos_theta * cos_theta));
    float phi = 2.0f * kPi * u2;
    Vec3 t, b;
    make_basis(wi, t, b);
    return normalize(t * (sin_theta * std::cos(phi)) + b * (sin_theta * std::sin(phi)) + wi * cos_theta);
}

// Uniform direction in the cone of half-angle theta (cos_max = cos theta) around axis.
inline Vec3 sample_cone(Vec3 axis, float cos_max, float u1, float u2) {
    float cos_theta = 1.0f - u1 * (1.0f - cos_max);
    float sin_theta = std::sqrt(std::max(0.0f, 1.0f - cos_theta * cos_theta));
    float phi = 2.0f * kPi * u2;
    Vec3 t, b;
    make_basis(axis, t, b);
    return normalize(t * (sin_theta * std::cos(phi)) + b * (sin_theta * std::sin(phi)) + axis * cos_theta);
}

}  // namespace nimbus
