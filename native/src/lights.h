// Point, spot and area lights with Cycles' definitions (docs/cycles.md):
// a point or spot light of radius r is a disk of that radius facing the shading
// point (soft falloff, Blender's default) or a sphere, with radiance
// P / (4 pi^2 r^2) (normalised); an area light emits from its -Z face with
// radiance P / (pi A). Each is sampled by area (disk, rectangle, ellipse) or by
// the cone it subtends (sphere) for next-event estimation.
#pragma once
#include "phase.h"
#include "rng.h"
#include "vecmath.h"

namespace nimbus {

struct LocalLight {
    enum Type { Point, Spot, Area } type = Point;
    RGB power{0.0f};  // colour x energy x 2^exposure (x temperature colour, x volume factor)
    bool normalized = true;  // Blender's Normalize: power spread over the light's area
    bool visible_camera = false, visible_volume = true;  // Cycles' ray visibility
    float volume_factor = 1.0f;  // scales what volumes receive (not what the camera sees)
    Vec3 pos;           // centre
    float radius = 0.0f;
    bool sphere = false;  // point/spot: a sphere (soft falloff off) rather than a facing disk
    // Spot: attenuation in the light's own (possibly non-uniformly scaled) frame.
    Affine world_to_light;
    float cos_half = -1.0f, spot_smooth = 0.0f;
    // Area: half-axes (world length) and the emitting normal.
    Vec3 u, v, normal;
    bool ellipse = false;
    float spread = kPi;

    // Derived
    RGB radiance;  // of the emitting surface (or intensity for r = 0 point/spot lights)
    float area = 0.0f;

    void finalize() {
        if (type == Area) {
            area = 4.0f * length(u) * length(v) * (ellipse ? kPi / 4.0f : 1.0f);
            radiance = power * ((normalized && area > 0.0f ? 1.0f / area : 1.0f) / kPi);
        } else {
            const float a = radius > 0.0f ? 4.0f * kPi * radius * radius : 4.0f;
            radiance = power * ((normalized ? 1.0f / a : 1.0f) / kPi);  // r = 0: intensity P / (4 pi)
            if (!(radius > 0.0f)) sphere = false;
        }
    }

    // The spot's cone at x, seen from the light's centre.
    float spot_attenuation(Vec3 x) const { return spot_attenuation_along(x - pos); }
    // The cone along a ray leaving the light in direction `out` (any length): Cycles weighs
    // each light sample by the direction of its own ray, from the point sampled on the disk
    // or sphere, not from the centre (it differs near the cone's edge, by about (r / d)^2).
    float spot_attenuation_along(Vec3 out) const {
        if (type != Spot) return 1.0f;
        const Vec3 w = normalize(world_to_light.vector(out));
        const float c = -w.z;
        if (!std::isfinite(spot_smooth)) return c > cos_half ? 1.0f : 0.0f;  // blend 0: a hard edge
        const float f = std::min(std::max((c - cos_half) * spot_smooth, 0.0f), 1.0f);
        return f * f * (3.0f - 2.0f * f);
    }

    // Cycles' spread: power-preserving falloff of an area light's emission with angle.
    float spread_factor(float cos_theta) const {
        if (spread >= kPi - 1e-4f) return 1.0f;
        const float half = 0.5f * spread;
        const float sin_t = std::sqrt(std::max(0.0f, 1.0f - cos_theta * cos_theta));
        const float tan_t = sin_t / std::max(cos_theta, 1e-7f);
        const float tan_a = std::tan(half);
        return std::max((tan_a - tan_t) / (tan_a - half), 0.0f);
    }

    // One sample of light arriving at x: direction wl, distance, and
    // radiance / pdf (solid angle) towards x; false if nothing arrives.
    bool sample(Vec3 x, Rng& rng, Vec3& wl, float& dist, RGB& weight) const {
        float u1, u2;
        rng.dims2(u1, u2);
        if (type == Area) {
            Vec3 p;
            if (ellipse) {
                float dx, dy;
                concentric_disk(u1, u2, dx, dy);
                p = pos + u * dx + v * dy;
            } else {
                p = pos + u * (2.0f * u1 - 1.0f) + v * (2.0f * u2 - 1.0f);
            }
            const Vec3 d = p - x;
            const float d2 = dot(d, d);
            dist = std::sqrt(d2);
            if (!(dist > 0.0f)) return false;
            wl = d * (1.0f / dist);
            const float cos_l = -dot(normal, wl);  // the light emits towards its normal
            if (!(cos_l > 0.0f)) return false;
            weight = radiance * (spread_factor(cos_l) * cos_l * area / d2);
            return true;
        }
        const Vec3 d0 = pos - x;
        const float c2 = dot(d0, d0);
        const float cdist = std::sqrt(c2);
        if (!(cdist > 0.0f)) return false;
        const Vec3 axis = d0 * (1.0f / cdist);
        if (!(radius > 0.0f)) {  // a point: intensity / d^2
            const float att = spot_attenuation(x);
            if (!(att > 0.0f)) return false;
            wl = axis;
            dist = cdist;
            weight = radiance * (att / c2);
            return true;
        }
        if (sphere && cdist > radius) {  // the cone the sphere subtends
            const float sin2 = radius * radius / c2;
            const float cos_max = std::sqrt(std::max(0.0f, 1.0f - sin2));
            wl = sample_cone(axis, cos_max, u1, u2);
            // Distance to the sphere along wl (nearest intersection).
            const float b = dot(wl, d0), disc = b * b - (c2 - radius * radius);
            dist = b - std::sqrt(std::max(disc, 0.0f));
            const float att = spot_attenuation_along(wl * -1.0f);
            if (!(att > 0.0f)) return false;
            weight = radiance * (att * 2.0f * kPi * (1.0f - cos_max));
            return true;
        }
        // A disk of the light's radius facing x.
        float dx, dy;
        concentric_disk(u1, u2, dx, dy);
        Vec3 t, b;
        make_basis(axis, t, b);
        const Vec3 p = pos + (t * dx + b * dy) * radius;
        const Vec3 d = p - x;
        const float d2 = dot(d, d);
        dist = std::sqrt(d2);
        if (!(dist > 0.0f)) return false;
        wl = d * (1.0f / dist);
        const float att = spot_attenuation_along(wl * -1.0f);
        if (!(att > 0.0f)) return false;
        const float cos_l = dot(axis, wl);
        weight = radiance * (att * cos_l * kPi * radius * radius / d2);
        return true;
    }

    // Where a camera ray sees the light (Cycles shows lights to the camera): the
    // distance and the radiance towards the ray's origin; false if missed.
    bool intersect(Vec3 o, Vec3 d, float tmax, float& t, RGB& Le) const {
        if (type == Area) {
            const float dn = dot(d, normal);
            if (!(dn < 0.0f)) return false;  // seen from behind: it emits towards its normal only
            t = dot(pos - o, normal) / dn;
            if (!(t > 0.0f && t < tmax)) return false;
            const Vec3 q = o + d * t - pos;
            const float a = dot(q, u) / dot(u, u), b = dot(q, v) / dot(v, v);
            if (ellipse ? a * a + b * b > 1.0f : (std::abs(a) > 1.0f || std::abs(b) > 1.0f)) return false;
            Le = radiance * spread_factor(-dn);
            return true;
        }
        if (!(radius > 0.0f)) return false;  // a point has no area to see
        const Vec3 oc = pos - o;
        const float b = dot(oc, d), c2 = dot(oc, oc);
        if (sphere) {
            const float disc = b * b - (c2 - radius * radius);
            if (disc < 0.0f) return false;
            t = b - std::sqrt(disc);
        } else {  // the disk facing the viewer
            const float dist = std::sqrt(c2);
            if (!(dist > 0.0f)) return false;
            const Vec3 n = oc * (1.0f / dist);
            const float dn = dot(d, n);
            if (!(dn > 0.0f)) return false;
            t = dist / dn;
            const Vec3 q = o + d * t - pos;
            if (dot(q, q) > radius * radius) return false;
        }
        if (!(t > 0.0f && t < tmax)) return false;
        const float att = spot_attenuation_along(d * -1.0f);  // (the camera ray's own direction, as Cycles)
        if (!(att > 0.0f)) return false;
        Le = radiance * att;
        return true;
    }

    static void concentric_disk(float u1, float u2, float& x, float& y) {
        const float a = 2.0f * u1 - 1.0f, b = 2.0f * u2 - 1.0f;
        if (a == 0.0f && b == 0.0f) {
            x = y = 0.0f;
            return;
        }
        float r, phi;
        if (std::abs(a) > std::abs(b)) {
            r = a;
            phi = (kPi / 4.0f) * (b / a);
        } else {
            r = b;
            phi = kPi / 2.0f - (kPi / 4.0f) * (a / b);
        }
        x = r * std::cos(phi);
        y = r * std::sin(phi);
    }
};

}  // namespace nimbus
