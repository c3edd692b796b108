// Volumetric path tracer: delta-tracked free paths, next-event estimation to
// suns and the world at every scattering vertex, phase-function sampling.
#pragma once
#include "scene.h"

namespace nimbus {

// Radiance estimate of one camera sample through (u, v) on the image plane.
RGB trace_camera_sample(const Scene& scene, float u, float v, Rng& rng, Stats& stats);

}  // namespace nimbus
