// Blender's camera as the add-on exports it: the camera's world matrix (scale
// removed) and the four corners of its view frame in camera space, as
// Camera.view_frame() returns them (top-right, bottom-right, bottom-left,
// top-left). The frame already accounts for sensor fit, shift and aspect, so
// framing matches Blender exactly without re-deriving those rules here.
#pragma once
#include "tracking.h"

namespace nimbus {

struct Camera {
    bool ortho = false;
    Affine to_world;
    Vec3 frame[4];
    float clip_start = 0.1f, clip_end = 1000.0f;
    int width = 64, height = 64;

    // (u, v) in [0,1]^2 with v = 0 at the top row. Returns the world ray and the
    // [tmin, tmax) interval between the clipping planes.
    Ray generate(float u, float v, float& tmin, float& tmax) const {
        Vec3 top = frame[3] + (frame[0] - frame[3]) * u;
        Vec3 bottom = frame[2] + (frame[1] - frame[2]) * u;
        Vec3 p = top + (bottom - top) * v;  // camera space, on the frame plane
        Ray r;
        if (ortho) {
            Vec3 oc{p.x, p.y, 0.0f};
            r.o = to_world.point(oc);
            r.d = normalize(to_world.vector(Vec3{0, 0, -1}));
            tmin = clip_start;
            tmax = clip_end;
        } else {
            Vec3 dc = normalize(p);
            r.o = to_world.point(Vec3{0, 0, 0});
            r.d = normalize(to_world.vector(dc));
            // Blender clips against planes at depth clip_start / clip_end.
            float cos_theta = -dc.z;
            tmin = clip_start / cos_theta;
            tmax = clip_end / cos_theta;
        }
        return r;
    }
};

}  // namespace nimbus
