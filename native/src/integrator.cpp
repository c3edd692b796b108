#include "integrator.h"
#include "phase.h"

namespace nimbus {
namespace {

// Light arriving at x from the suns and the world, seen through the medium,
// weighted by the phase function (next-event estimation). The world is
// sampled with the phase function itself, so its weight is just L * T.
RGB direct_light(const Scene& scene, const Volume& vol, Vec3 x, Vec3 wi, int c, Rng& rng, Stats& stats) {
    RGB L(0.0f);
    const float g = vol.coeff.g;
    for (const SunLight& sun : scene.suns) {
        if (sun.radiance.is_zero()) continue;
        Vec3 wl;
        float weight;  // phase / pdf, times the light's radiance below
        if (sun.cos_half < 1.0f) {
            wl = sample_cone(sun.to_light, sun.cos_half, rng.uniform(), rng.uniform());
            float pdf = 1.0f / (2.0f * kPi * (1.0f - sun.cos_half));
            weight = hg_eval(dot(wi, wl), g) / pdf;
        } else {
            wl = sun.to_light;
            weight = hg_eval(dot(wi, wl), g);
        }
        float T = ratio_transmittance(scene.volumes, Ray{x, wl}, 0.0f, kInf, c, rng, stats);
        if (T > 0.0f) L += sun.radiance * (weight * T);
    }
    if (!scene.world.is_zero()) {
        Vec3 wl = hg_sample(wi, g, rng.uniform(), rng.uniform());
        float T = ratio_transmittance(scene.volumes, Ray{x, wl}, 0.0f, kInf, c, rng, stats);
        if (T > 0.0f) L += scene.world * T;
    }
    return L;
}

RGB escaped_radiance(const Scene& scene, Vec3 d) {
    RGB L = scene.world;
    for (const SunLight& sun : scene.suns)
        if (sun.cos_half < 1.0f && dot(d, sun.to_light) >= sun.cos_half) L += sun.radiance;
    return L;
}

}  // namespace

RGB trace_camera_sample(const Scene& scene, float u, float v, Rng& rng, Stats& stats) {
    ++stats.paths;
    float tmin, tmax;
    Ray ray = scene.camera.generate(u, v, tmin, tmax);

    // Grey scenes track all channels at once; chromatic scenes (the delta
    // tracking baseline) track one channel per path, chosen uniformly, and
    // weight it by 3 so the expectation is unchanged.
    int c = 0;
    RGB w(1.0f);
    if (scene.chromatic) {
        c = std::min(int(rng.uniform() * 3.0f), 2);
        w = RGB(0.0f);
        w[c] = 3.0f;
    }
    const float w0 = w.max();
    stats.max_weight = std::max(stats.max_weight, double(w0));

    RGB L(0.0f);
    for (int vertex = 1;; ++vertex) {
        Collision hit = delta_track(scene.volumes, ray, tmin, tmax, c, rng, stats);
        if (hit.volume < 0) {
            // Rays leaving a scattering vertex were already counted by NEE.
            if (vertex == 1) L += w * escaped_radiance(scene, ray.d);
            break;
        }
        const Volume& vol = scene.volumes[hit.volume];
        // Real collision: instead of absorbing with probability 1 - albedo, the
        // path carries the albedo in its weight and Russian roulette (below)
        // ends it; every collision then contributes direct light.
        w *= vol.coeff.sigma_s[c] / vol.coeff.sigma_t[c];
        ++stats.scatter_events;
        Vec3 x = ray.o + ray.d * hit.t;
        L += w * direct_light(scene, vol, x, ray.d, c, rng, stats);
        // Cycles: volume_bounces = B allows B + 1 scattering vertices.
        if (vertex > scene.settings.max_bounces) break;
        if (vertex >= 3) {
            float q = std::min(1.0f, w.max() / w0);
            if (!(rng.uniform() < q)) break;
            w *= 1.0f / q;
        }
        ray = Ray{x, hg_sample(ray.d, vol.coeff.g, rng.uniform(), rng.uniform())};
        tmin = 0.0f;
        tmax = kInf;
    }
    return L;
}

}  // namespace nimbus
