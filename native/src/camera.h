// Blender's camera as the add-on exports it: the camera's world matrix (scale
// removed) and the four corners of its view frame in camera space, as
// Camera.view_frame() returns them (top-right, bottom-right, bottom-left,
// top-left). The frame already accounts for sensor fit, shift and aspect, so
// framing matches Blender exactly without re-deriving those rules here.
//
// Depth of field as Cycles: a thin lens of radius `aperture` (world units) at
// the camera, sharp on the plane at `focus` along the view axis; the lens is a
// disk, or a regular polygon of `blades` sides turned by `rotation`, squeezed
// by `ratio` horizontally.
#pragma once
#include "lights.h"
#include "tracking.h"

namespace nimbus {

struct Camera {
    bool ortho = false;
    Affine to_world;
    Vec3 frame[4];
    float clip_start = 0.1f, clip_end = 1000.0f;
    int width = 64, height = 64;
    float aperture = 0.0f, focus = 10.0f, ratio = 1.0f, rotation = 0.0f;
    int blades = 0;

    // A view frame of (nearly) zero area, e.g. orthographic scale 0: every
    // pixel would see along one ray. Cycles shows the world there.
    bool degenerate_frame() const {
        const Vec3 a = frame[0] - frame[3], b = frame[2] - frame[3];
        const float area = length(cross(a, b));
        float size = 0.0f;
        for (const Vec3& f : frame) size = std::max(size, length(f));
        return !(std::isfinite(area) && area > 1e-12f * size * size);
    }

    // A point on the lens in camera space (z = 0), scaled by the aperture radius.
    Vec3 lens_sample(float u1, float u2, float u3) const {
        float x, y;
        if (blades >= 3) {  // uniform in the polygon: a triangle fan, picked by u3
            const int k = std::min(int(u3 * blades), blades - 1);
            const float a0 = rotation + 2.0f * kPi * k / blades, a1 = a0 + 2.0f * kPi / blades;
            float s = u1, t = u2;
            if (s + t > 1.0f) {
                s = 1.0f - s;
                t = 1.0f - t;
            }
            x = s * std::cos(a0) + t * std::cos(a1);
            y = s * std::sin(a0) + t * std::sin(a1);
        } else {
            LocalLight::concentric_disk(u1, u2, x, y);
        }
        return Vec3{x / ratio * aperture, y * aperture, 0.0f};
    }

    // (u, v) in [0,1]^2 with v = 0 at the top row. Returns the world ray and the
    // [tmin, tmax) interval between the clipping planes.
    // With depth of field, `rng` gives the lens sample (none is drawn without it).
    Ray generate(float u, float v, float& tmin, float& tmax, Rng* rng = nullptr) const {
        Vec3 top = frame[3] + (frame[0] - frame[3]) * u;
        Vec3 bottom = frame[2] + (frame[1] - frame[2]) * u;
        Vec3 p = top + (bottom - top) * v;  // camera space, on the frame plane
        Ray r;
        const bool dof = aperture > 0.0f && rng != nullptr;
        Vec3 lens{0.0f, 0.0f, 0.0f};
        if (dof) {
            float u1, u2;
            rng->dims2(u1, u2);
            lens = lens_sample(u1, u2, blades >= 3 ? rng->uniform() : 0.0f);
        }
        if (ortho) {
            Vec3 oc{p.x, p.y, 0.0f};
            Vec3 dc{0.0f, 0.0f, -1.0f};
            if (dof) {
                dc = normalize(Vec3{0.0f, 0.0f, -focus} - lens);
                oc = oc + lens;
            }
            r.o = to_world.point(oc);
            r.d = normalize(to_world.vector(dc));
            tmin = clip_start / -dc.z;
            tmax = tmin + (clip_end - clip_start);
        } else {
            Vec3 dc = normalize(p);
            // Blender clips against planes at depth clip_start / clip_end.
            const float cos_theta = -dc.z;
            Vec3 oc{0.0f, 0.0f, 0.0f};
            if (dof) {
                const Vec3 focal = dc * (focus / cos_theta);  // on the plane z = -focus
                dc = normalize(focal - lens);
                oc = lens;
            }
            r.o = to_world.point(oc);
            r.d = normalize(to_world.vector(dc));
            tmin = clip_start / cos_theta;
            tmax = clip_end / cos_theta;
        }
        return r;
    }
};

}  // namespace nimbus
