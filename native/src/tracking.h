// Free-path sampling and transmittance estimation. There is one tentative
// collision loop (`track`); the estimators differ only in what they do at each
// tentative collision (methods.md: the choice of event probabilities).
#pragma once
#include <vector>
#include "rng.h"
#include "stats.h"
#include "volume.h"

namespace nimbus {

struct Ray {
    Vec3 o, d;  // d is unit length in world space; t is world distance
};

// A ray expressed in one volume's array coordinates (t is still world distance).
struct VolumeRay {
    Vec3 o, d;
    VolumeRay(const Volume& v, const Ray& r) : o(v.world_to_array.point(r.o)), d(v.world_to_array.vector(r.d)) {}
    Vec3 at(float t) const { return o + d * t; }
};

// The loop shared by every estimator: walk majorant segments, draw exponential
// steps with mu_bar = k * dmax(segment) (restarting at each segment border,
// which is exact because the exponential is memoryless), look up the density at
// each tentative collision and hand (t, density, mu_bar) to `event`, which
// returns false to stop. Returns false if `event` stopped the walk.
template <class Event>
inline bool track(const Volume& v, const VolumeRay& r, float tmin, float tmax, float k, Rng& rng,
                  Stats& stats, Event&& event) {
    bool finished = true;
    v.majorants.traverse(r.o, r.d, tmin, tmax, stats, [&](float t0, float t1, const DensityBounds& b) {
        float mu_bar = k * b.dmax;
        if (!(mu_bar > 0.0f)) return true;  // empty segment: nothing can collide
        float t = t0;
        for (;;) {
            t -= std::log(1.0f - rng.uniform()) / mu_bar;
            if (t >= t1) return true;
            float dens = v.density(r.at(t));
            ++stats.lookups;
            if (!event(t, dens, mu_bar)) {
                finished = false;
                return false;
            }
        }
    });
    return finished;
}

struct Collision {
    float t = kInf;
    int volume = -1;
};

// Delta (Woodcock) tracking in channel c over every volume. Overlapping volumes
// add their coefficients, so the first collision is the earliest of the
// per-volume collisions; each volume is only tracked up to the best so far.
inline Collision delta_track(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax,
                             int c, Rng& rng, Stats& stats) {
    Collision hit;
    hit.t = tmax;
    for (size_t i = 0; i < vols.size(); ++i) {
        const Volume& v = vols[i];
        float k = v.coeff.sigma_t[c];
        if (!(k > 0.0f)) continue;
        VolumeRay r(v, ray);
        track(v, r, tmin, hit.t, k, rng, stats, [&](float t, float dens, float mu_bar) {
            if (rng.uniform() * mu_bar < k * dens) {
                ++stats.real_collisions;
                hit.t = t;
                hit.volume = int(i);
                return false;
            }
            ++stats.null_collisions;
            return true;
        });
    }
    if (hit.volume < 0) hit.t = kInf;
    return hit;
}

// Ratio tracking (Cramer 1978; Novák et al. 2014) of the transmittance in
// channel c over [tmin, tmax), with Russian roulette once it gets small.
inline float ratio_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax,
                                 int c, Rng& rng, Stats& stats) {
    ++stats.shadow_rays;
    float T = 1.0f;
    for (const Volume& v : vols) {
        float k = v.coeff.sigma_t[c];
        if (!(k > 0.0f)) continue;
        VolumeRay r(v, ray);
        bool alive = track(v, r, tmin, tmax, k, rng, stats, [&](float, float dens, float mu_bar) {
            T *= std::max(1.0f - k * dens / mu_bar, 0.0f);
            ++stats.null_collisions;
            if (T <= 0.0f) return false;
            if (T < 0.1f) {  // unbiased roulette: survive with probability 1/2
                if (rng.uniform() < 0.5f) {
                    T = 0.0f;
                    return false;
                }
                T *= 2.0f;
            }
            return true;
        });
        if (!alive) return 0.0f;
    }
    return T;
}

}  // namespace nimbus
