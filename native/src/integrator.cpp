#include "integrator.h"
#include "equiangular.h"
#include "phase.h"

namespace nimbus {
namespace {

// Russian roulette on a path's weight starts below this fraction of its first weight: there
// a path goes on with probability w / (floor w0) and then carries floor w0. (Rouletting by
// w / w0 itself, an analog walk's rule, ends reservoir paths at their weakest segments, often
// those at the lit edge of a medium: at equal samples it left fog, fire and the fog cube
// 2.5-5x noisier for 1.3-2x less time.)
constexpr float kRouletteFloor = 0.1f;

// The nearest holdout surface visible to this kind of ray along it in [tmin, tmax], or kInf.
float surface_hit(const Scene& scene, Scene::RayKind kind, const Ray& ray, float tmin, float tmax, Stats& stats) {
    const auto& o = scene.occluders[kind];
    return o ? o->first_hit(ray.o, ray.d, tmin, tmax, stats.mesh_casts) : kInf;
}

}  // namespace

RGB visibility(const Scene& scene, const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats) {
    if (surface_hit(scene, Scene::ShadowRay, ray, tmin, tmax, stats) < kInf) return RGB(0.0f);  // surfaces block light
    const Settings& st = scene.settings;
    const Rng::StructuredDraw first(rng);  // the estimate's first tentative collision
    return transmittance(scene.volumes, scene.plan.shadow, st.majorant_scale, st.step, ray, tmin, tmax, c, rng, stats);
}

namespace {

RGB shadow(const Scene& scene, const Ray& ray, int c, Rng& rng, Stats& stats) {
    return visibility(scene, ray, 0.0f, kInf, c, rng, stats);
}

// Light arriving at x from the suns, the local lights and the world, seen through the medium,
// weighted by the phase function (next-event estimation). A constant world is sampled with
// the phase function itself (its weight is just L * T); where the path goes on from x
// (`continues`), its next ray, phase-sampled too, is a second such sample where it leaves
// the media, and each counts half. An environment map: by two-sample MIS, the map's own
// importance sample here and the phase function's, which is the path's next ray where the
// path goes on (counted where that ray leaves the media, `escaped_env`) and a shadow ray of
// its own at the path's last vertex.
// With equiangular sampling (mis), the local lights' part carries the free-path vertex's MIS weight.
struct MisVertex {
    const Ray* ray;  // the segment the vertex lies on, its scattering range [a, b], and t
    float a, b, t;
    float q;  // the tracked channel's extinction at the vertex
};

RGB direct_light(const Scene& scene, const Volume& vol, Vec3 x, Vec3 wi, int c, Rng& rng, Stats& stats,
                 const MisVertex* mis, bool continues) {
    RGB L(0.0f);
    const float g = vol.coeff.g;
    for (const SunLight& sun : scene.suns) {
        if (sun.radiance.is_zero() || !sun.visible_volume) continue;
        Vec3 wl;
        float weight;  // phase / pdf
        if (sun.cos_half < 1.0f) {
            float u1, u2;
            rng.dims2(u1, u2);
            wl = sample_cone(sun.to_light, sun.cos_half, u1, u2);
            float pdf = 1.0f / (2.0f * kPi * (1.0f - sun.cos_half));
            weight = hg_eval(dot(wi, wl), g) / pdf;
        } else {
            wl = sun.to_light;
            weight = hg_eval(dot(wi, wl), g);
        }
        L += sun.radiance * shadow(scene, Ray{x, wl}, c, rng, stats) * (weight * sun.volume_factor);
    }
    for (size_t li = 0; li < scene.lights.size(); ++li) {
        const LocalLight& light = scene.lights[li];
        if (!light.visible_volume) continue;
        Vec3 wl;
        float dist;
        RGB weight;
        if (!light.sample(x, rng, wl, dist, weight)) continue;
        const Settings& st = scene.settings;
        const float f = mis ? free_path_weight(*mis->ray, mis->a, mis->b, light.pos, scene.plan.equiangular_pick[li],
                                               mis->t, mis->q)
                            : 1.0f;
        if (!(f > 0.0f)) continue;
        L += weight * visibility(scene, Ray{x, wl}, 0.0f, dist, c, rng, stats) *
             (hg_eval(dot(wi, wl), g) * light.volume_factor * f);
    }
    const EnvironmentMap* env = scene.environment.get();
    if (env) {
        // Two-sample MIS: the map's importance sample here, with the balance heuristic against
        // the phase function's. The phase function's sample is the path's next ray where the
        // path goes on (`continues`, counted where it leaves the media: escaped_env); at the
        // path's last vertex it is a shadow ray of its own, weighted the same way. (One-sample
        // MIS there, either technique by a coin, gave single scattering in the HDRI-lit cloud
        // 2.4x the variance for 19 % less time.)
        float u1, u2;
        rng.dims2(u1, u2);
        Vec3 wl;
        float p_map;
        if (env->sample(u1, u2, wl, p_map)) {
            const float phase = hg_eval(dot(wi, wl), g);
            const RGB Le = env->eval(wl);
            if (!Le.is_zero()) L += Le * shadow(scene, Ray{x, wl}, c, rng, stats) * (phase / (p_map + phase));
        }
        if (!continues) {
            rng.dims2(u1, u2);
            const Vec3 wp = hg_sample(wi, g, u1, u2);
            const float phase = hg_eval(dot(wi, wp), g);
            const RGB Le = env->eval(wp);
            if (!Le.is_zero()) L += Le * shadow(scene, Ray{x, wp}, c, rng, stats) * (phase / (env->pdf(wp) + phase));
        }
    } else if (!scene.world.is_zero()) {
        float u1, u2;
        rng.dims2(u1, u2);
        Vec3 wl = hg_sample(wi, g, u1, u2);
        L += scene.world * shadow(scene, Ray{x, wl}, c, rng, stats) * (continues ? 0.5f : 1.0f);
    }
    return L;
}

// The phase function's part of an environment map's two-sample MIS (see direct_light): the
// map seen by a scattered ray with phase pdf p that left the media with weight `through`.
RGB escaped_env(const EnvironmentMap& env, Vec3 d, float p, const RGB& through) {
    const RGB Le = env.eval(d);
    if (Le.is_zero()) return RGB(0.0f);
    return through * Le * (p / (env.pdf(d) + p));
}

// Blender's mist at distance d from the camera (World > Mist Pass).
float mist_at(const Settings& st, float d) {
    const float m = std::min(std::max((d - st.mist_start) / st.mist_depth, 0.0f), 1.0f);
    return st.mist_falloff == 1.0f ? m : st.mist_falloff == 2.0f ? m * m : std::sqrt(m);
}

// What a weight brings a pixel (the mean of its channels), for weights of either sign.
float mean_abs(const RGB& w) { return (std::abs(w[0]) + std::abs(w[1]) + std::abs(w[2])) * (1.0f / 3.0f); }

RGB escaped_radiance(const Scene& scene, Vec3 d) {
    RGB L = scene.environment ? scene.environment->eval(d) : scene.world;
    for (const SunLight& sun : scene.suns)
        if (sun.visible_camera && sun.cos_half < 1.0f && dot(d, sun.to_light) >= sun.cos_half) L += sun.radiance;
    return L;
}

}  // namespace

int path_channel(const Scene& scene, Rng& rng, RGB& w) {
    w = RGB(1.0f);
    if (!scene.chromatic) return 0;
    if (scene.plan.spectral) return -1;
    const int c = std::min(int(rng.dim1() * 3.0f), 2);
    w = RGB(0.0f);
    w[c] = 3.0f;
    return c;
}

PathSample trace_camera_sample(const Scene& scene, float u, float v, Rng& rng, Stats& stats,
                               const std::atomic<bool>* cancel, const AdjointCache* adjoint, AdjointPath* record) {
    ++stats.paths;
    float tmin, tmax;
    Ray ray = scene.camera.generate(u, v, tmin, tmax, &rng);
    // A holdout surface between the clipping planes ends the ray; volume objects end at the
    // clip end (or the surface), the world volume at the surface.
    const float hit = surface_hit(scene, Scene::CameraRay, ray, tmin, tmax, stats);
    const bool holdout = hit < kInf;
    if (holdout) tmax = hit;
    ray.clip = tmax;

    RGB w;
    const int c = path_channel(scene, rng, w);
    const float w0 = w.max_abs();

    PathSample out;
    RGB* const L = out.L;
    const bool emission = scene.emissive;
    // Lights in view, seen through the medium (their own pass: Emission, as in Cycles).
    for (const LocalLight& light : scene.lights) {
        float t;
        RGB Le;
        if (!light.visible_camera || !light.intersect(ray.o, ray.d, tmax, t, Le) || t < tmin) continue;
        const Settings& st = scene.settings;
        const RGB seen = w * Le *
                         transmittance(scene.volumes, scene.plan.shadow, st.majorant_scale, st.step, ray, tmin, t, c, rng, stats);
        L[kEmission] += seen;
        L[kCombined] += seen;
    }
    // The world volume runs on to the background (as in Cycles, where a ray that meets
    // nothing is tracked through it to infinity).
    if (scene.world_volume && !holdout) tmax = kInf;
    const bool reservoir = scene.plan.reservoir;
    const bool equiangular = scene.plan.equiangular;
    // The reservoir has no first collision: the Mist pass then takes one free path of its own,
    // with numbers of its own (the path's stay as they are).
    if (scene.settings.mist_pass && reservoir) {
        Rng mist_rng = rng.fork(0x6D697374ull);
        RGB wm = w;
        const FreePath fm = sample_free_path(scene.volumes, scene.plan.free_path, ray, tmin, tmax, c, wm, mist_rng, stats);
        if (fm.type != FreePath::Escape)
            out.mist = (1.0f - mist_at(scene.settings, fm.t)) * wm.avg();
    }
    // Cryptomatte's coverage: where the camera ray first meets a medium, on numbers of its own.
    if (scene.settings.cryptomatte) {
        Rng crypto_rng = rng.fork(0x63727970746Full);
        RGB wc = w;
        const FreePath fc = sample_free_path(scene.volumes, scene.plan.free_path, ray, tmin, tmax, c, wc, crypto_rng,
                                             stats);
        if (fc.type != FreePath::Escape) {
            out.crypto = object_at(scene.volumes, ray.o + ray.d * fc.t, crypto_rng.uniform(), stats);
            out.crypto_w = out.crypto >= 0 ? wc.avg() : 0.0f;
        }
    }
    PointMedium at;
    // Adjoint-driven roulette and splitting: the pixel's value, and the copies still to trace
    // (each from its own vertex on, with numbers of its own).
    const bool window = adjoint && adjoint->usable() && !record;
    const float pixel_value = window ? adjoint->pixel(u, v) : 0.0f;
    struct Branch {
        Ray ray;
        RGB w;
        int vertex;  // the vertex it left from (the loop's step makes it the next one)
        Rng rng;
        float phase_pdf;  // its direction's
    };
    float phase_pdf = 0.0f;  // the phase pdf of the current ray's direction (0: the camera ray)
    std::vector<Branch> pending;
    int branches = 1;
    // The next copy to trace, into the path's state; false when none is left.
    auto resume = [&](int& vertex) {
        if (pending.empty()) return false;
        Branch& b = pending.back();
        ray = b.ray, w = b.w, vertex = b.vertex, rng = b.rng, phase_pdf = b.phase_pdf;
        pending.pop_back();
        tmin = 0.0f;
        tmax = surface_hit(scene, Scene::ScatterRay, ray, 0.0f, kInf, stats);
        return true;
    };
    for (int vertex = 1;; ++vertex) {
        if (cancel && vertex > 1 && cancel->load(std::memory_order_relaxed)) break;
        // Equiangular MIS: the local lights' single scattering along this segment, from a point
        // of its own (before the free path changes w); the free-path vertex's share follows.
        float ea = 0.0f, eb = 0.0f;
        const bool eq = equiangular && scattering_range(scene.volumes, ray, tmin, tmax, ea, eb);
        if (eq) {
            const RGB direct = equiangular_direct(scene, ray, tmin, ea, eb, c, w, rng, stats);
            L[vertex == 1 ? kVolumeDirect : kVolumeIndirect] += direct;
            L[kCombined] += direct;
        }
        RGB emitted(0.0f);
        RGB through(0.0f);  // the weight of what the ray sees beyond the media
        bool scatters;
        int volume;
        float t;
        if (reservoir) {
            // The segment's scatter vertex by reservoir over its tentative collisions (every
            // segment through a medium has one); what passes through is seen with weight T.
            const Rng::StructuredDraw first(rng);  // the segment's first tentative collision (its distance)
            const SegmentSample ss = sample_segment(scene.volumes, scene.plan.free_path.majorant_scale, ray, tmin,
                                                    tmax, c, w, rng, stats, emission ? &emitted : nullptr);
            through = ss.through, scatters = ss.scattered, volume = ss.volume, t = ss.t;
        } else {
            const Rng::StructuredDraw first(rng);  // the free path's first draw (its distance)
            const FreePath fp = sample_free_path(scene.volumes, scene.plan.free_path, ray, tmin, tmax, c, w, rng,
                                                 stats, emission ? &emitted : nullptr);
            if (vertex == 1 && scene.settings.mist_pass && fp.type != FreePath::Escape)
                out.mist = (1.0f - mist_at(scene.settings, fp.t)) * w.avg();  // (the camera ray: d is a unit vector)
            if (fp.type == FreePath::Escape) through = w;
            scatters = fp.type == FreePath::Scatter, volume = fp.volume, t = fp.t;
        }
        L[vertex == 1 ? kEmission : kVolumeIndirect] += emitted;
        L[kCombined] += emitted;
        if (vertex == 1 && scatters && scene.settings.denoising_passes) {
            // Cycles' features of a camera ray's volume segment: the view direction as the
            // normal where it scatters, and as albedo the integral of T sigma_s along it, here
            // estimated by sigma_s / sigma_t at the scatter vertex (drawn with density T sigma_t;
            // the reservoir's vertex comes with its segment's chance (1 - T) of scattering).
            medium_at(scene.volumes, ray.o + ray.d * t, at, stats);
            RGB albedo(0.0f);
            for (int k = 0; k < 3; ++k) albedo[k] = at.mu_t[k] > 0.0f ? at.mu_s[k] / at.mu_t[k] : 0.0f;
            if (reservoir) albedo *= std::max(0.0f, 1.0f - through.max_abs() / std::max(1e-30f, w.max_abs()));
            L[kDenoisingAlbedo] = albedo;
            L[kDenoisingNormal] = RGB(0.0f, 0.0f, -1.0f);  // camera space, towards the viewer
        }
        // Rays leaving a scattering vertex were counted by NEE, but for the world's share that
        // the path's own phase-sampled ray carries (a surface in the way ends them black).
        if (vertex == 1 && !through.is_zero()) {
            // A holdout surface, or with Film Transparent the background: transparency, no colour.
            if (holdout || scene.settings.film_transparent) out.transparent += through.avg();
            else L[kCombined] += through * escaped_radiance(scene, ray.d);
        } else if (vertex > 1 && phase_pdf > 0.0f && tmax == kInf && !through.is_zero()) {
            const RGB seen = scene.environment ? escaped_env(*scene.environment, ray.d, phase_pdf, through)
                                               : through * scene.world * 0.5f;
            L[vertex == 2 ? kVolumeDirect : kVolumeIndirect] += seen;
            L[kCombined] += seen;
        }
        if (!scatters) {
            if (resume(vertex)) continue;
            break;
        }
        ++stats.scatter_events;
        if (record && vertex == 1) record->seen = L[kCombined].avg();
        const Volume& vol = scene.volumes[volume];
        Vec3 x = ray.o + ray.d * t;
        MisVertex mis{&ray, ea, eb, t, 0.0f};
        if (eq) {
            medium_at(scene.volumes, x, at, stats);
            mis.q = reduce_max(at.mu_t, c);
        }
        // (The path goes on from here unless this is its last vertex; roulette and the weight
        // window end paths only in a way that keeps the expectation of what follows.)
        const bool continues = vertex <= scene.settings.max_bounces;
        const RGB direct = w * direct_light(scene, vol, x, ray.d, c, rng, stats, eq ? &mis : nullptr, continues);
        L[vertex == 1 ? kVolumeDirect : kVolumeIndirect] += direct;
        L[kCombined] += direct;
        if (record) record->vertices.push_back({x, mean_abs(w), L[kCombined].avg()});
        // Cycles: volume_bounces = B allows B + 1 scattering vertices.
        if (vertex > scene.settings.max_bounces) {
            if (resume(vertex)) continue;
            break;
        }
        int copies = 1;
        if (window) {
            // The window on what this vertex will still bring its pixel, against the pixel.
            const float r = mean_abs(w) * adjoint->radiance(x) / pixel_value;
            const int room = std::min(AdjointCache::kMaxSplit, AdjointCache::kMaxBranches - branches + 1);
            const WindowStep step = weight_window(r, scene.settings.adjoint_window, rng.dim1(), room);
            if (step.copies == 0) {
                ++stats.adjoint_ended;
                if (resume(vertex)) continue;
                break;
            }
            copies = step.copies;
            w *= step.scale;
        } else {
            // Russian roulette on the weight, below a floor (spectral weights vary; delta's
            // stay 1; reservoir weights fall with each segment's albedo and optical depth).
            // (Drawn at every vertex, so that each decision keeps its Sobol dimensions.)
            const float q = std::min(1.0f, w.max_abs() / (kRouletteFloor * w0));
            if (!(rng.dim1() < q)) {
                if (resume(vertex)) continue;
                break;
            }
            w *= 1.0f / q;
        }
        // Each copy but this one leaves with a direction and numbers of its own.
        for (int k = 1; k < copies; ++k) {
            Rng own = rng.fork(0x73706C6974ull + uint64_t(branches) * 0x9E3779B9ull);
            float u1, u2;
            own.dims2(u1, u2);
            const Vec3 d = hg_sample(ray.d, vol.coeff.g, u1, u2);
            pending.push_back({Ray{x, d}, w, vertex, own, hg_eval(dot(ray.d, d), vol.coeff.g)});
            ++branches;
        }
        stats.adjoint_splits += uint64_t(copies - 1);
        float u1, u2;
        rng.dims2(u1, u2);
        const Vec3 d = hg_sample(ray.d, vol.coeff.g, u1, u2);
        phase_pdf = hg_eval(dot(ray.d, d), vol.coeff.g);
        ray = Ray{x, d};
        tmin = 0.0f;
        tmax = surface_hit(scene, Scene::ScatterRay, ray, 0.0f, kInf, stats);  // a surface ends the path (black)
    }
    if (record) {
        record->u = u, record->v = v, record->value = L[kCombined].avg();
        if (record->vertices.empty()) record->seen = record->value;
    }
    return out;
}

}  // namespace nimbus
