// Measurements on a built scene for tests and the benchmark, outside any
// render: many transmittance estimates or free paths along one ray, density
// lookups at given points, and the unit costs of lookups and node visits.
#pragma once
#include <string>
#include <vector>
#include "scene.h"

namespace nimbus {

ShadowEstimator parse_estimator(const std::string& name);

// n x 3 per-channel estimates into `out` (channel >= 0 tracks only that
// channel, as one-channel-per-path methods do). Sample i uses stream (seed, 0, i).
void estimate_transmittance(const Scene& scene, const Ray& ray, float tmin, float tmax, ShadowEstimator est,
                            int channel, int n, uint64_t seed, float* out, Stats& stats);

// Free paths with the scene's method, started as the path tracer starts them
// (one random channel weighted by 3 on chromatic media unless spectral):
// event (0 escape, 1 absorb, 2 scatter), distance and weight (n x 3) per sample.
void sample_free_paths(const Scene& scene, const Ray& ray, float tmin, float tmax, int n, uint64_t seed, int* event,
                       float* t, float* weight, Stats& stats);

// n directions drawn by the environment map's importance sampling (stream (seed, 0, i)):
// direction (n x 3), the map's radiance there (n x 3) and the pdf (n; solid angle).
void sample_environment(const Scene& scene, int n, uint64_t seed, float* dir, float* radiance, float* pdf);

struct UnitCosts {
    double lookup_ns = 0, visit_ns = 0;
    double lookup_ray_ns = 0;    // lookups along random rays at steps of about one voxel
    double lookup_track_ns = 0;  // lookups at the tentative collisions of delta-tracked walks from random points
    double lookup_render_ns = 0; // the same from the camera, a path per pixel in the render's order (0: no camera)
    double ray_setup_ns = 0;     // setting up a majorant walker for a ray
    uint64_t visits = 0, track_lookups = 0, render_lookups = 0;
};
// Nanoseconds per density lookup at uniformly random points in volume 0's active box,
// along random rays through it and at a tracker's tentative collisions (from random points,
// and from the scene's camera in the render's pixel order), per majorant
// cell step along random lines (the marginal cost: walker set-up is measured apart),
// and per walker set-up (single thread).
UnitCosts unit_costs(const Scene& scene, int n, uint64_t seed);

}  // namespace nimbus
