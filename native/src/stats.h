// Exact event counters. Every claim about speed is checked against these, not
// against wall-clock time alone. Each worker thread owns one and they are summed.
#pragma once
#include <cstdint>
#include <cmath>
#include <algorithm>

namespace nimbus {

struct Stats {
    uint64_t lookups = 0;          // grid evaluations: one grid at one point (a vector read counts once)
    uint64_t shadow_lookups = 0;   // the part of `lookups` made by transmittance estimates
    uint64_t node_visits = 0;      // majorant cells entered by the traversal
    uint64_t mesh_casts = 0;       // Embree ray casts against mesh domains (two at most per ray and mesh)
    uint64_t real_collisions = 0;  // tentative collisions accepted as real
    uint64_t null_collisions = 0;  // tentative collisions rejected (fictitious)
    uint64_t paths = 0;            // camera samples traced
    uint64_t shadow_rays = 0;      // transmittance estimates
    uint64_t scatter_events = 0;
    uint64_t nonfinite = 0;        // samples dropped because they were NaN/Inf
    uint64_t empty_pixels = 0;     // rendered pixels without one finite sample (they read 0); set by Session::stats
    uint64_t diverged = 0;         // paths / shadow rays ended because a weight exceeded 1e20
    uint64_t adjoint_splits = 0;   // copies made by adjoint-driven splitting (beyond the path itself)
    uint64_t adjoint_ended = 0;    // paths ended by adjoint-driven roulette
    double max_weight = 0;         // largest |path weight| seen

    void add(const Stats& o) {
        lookups += o.lookups;
        shadow_lookups += o.shadow_lookups;
        node_visits += o.node_visits;
        mesh_casts += o.mesh_casts;
        real_collisions += o.real_collisions;
        null_collisions += o.null_collisions;
        paths += o.paths;
        shadow_rays += o.shadow_rays;
        scatter_events += o.scatter_events;
        nonfinite += o.nonfinite;
        empty_pixels += o.empty_pixels;
        diverged += o.diverged;
        adjoint_splits += o.adjoint_splits;
        adjoint_ended += o.adjoint_ended;
        max_weight = std::max(max_weight, o.max_weight);
    }
};

}  // namespace nimbus
