#include "probes.h"
#include "integrator.h"
#include <algorithm>
#include <chrono>
#include <stdexcept>

namespace nimbus {

ShadowEstimator parse_estimator(const std::string& name) {
    if (name == "ratio") return ShadowEstimator::Ratio;
    if (name == "track-length") return ShadowEstimator::TrackLength;
    if (name == "residual-ratio") return ShadowEstimator::ResidualRatio;
    if (name == "ray-marching") return ShadowEstimator::RayMarching;
    throw std::runtime_error("unknown estimator '" + name +
                             "' (ratio, track-length, residual-ratio, ray-marching)");
}

void estimate_transmittance(const Scene& scene, const Ray& ray, float tmin, float tmax, ShadowEstimator est,
                            int channel, int n, uint64_t seed, float* out, Stats& stats) {
    if (channel < -1 || channel > 2) throw std::runtime_error("channel must be -1 (all), 0, 1 or 2");
    const Settings& st = scene.settings;
    for (int i = 0; i < n; ++i) {
        Rng rng(seed, 0, uint64_t(i));
        RGB T = transmittance(scene.volumes, est, st.majorant_scale, st.step, ray, tmin, tmax, channel, rng, stats);
        for (int k = 0; k < 3; ++k) out[i * 3 + k] = T[k];
    }
}

void sample_free_paths(const Scene& scene, const Ray& ray, float tmin, float tmax, int n, uint64_t seed, int* event,
                       float* t, float* weight, Stats& stats) {
    for (int i = 0; i < n; ++i) {
        Rng rng(seed, 0, uint64_t(i));
        RGB w;
        const int c = path_channel(scene, rng, w);  // as the path tracer starts its paths
        FreePath fp = sample_free_path(scene.volumes, scene.plan.free_path, ray, tmin, tmax, c, w, rng, stats);
        event[i] = int(fp.type);
        t[i] = fp.t;
        for (int k = 0; k < 3; ++k) weight[i * 3 + k] = w[k];
    }
}

UnitCosts unit_costs(const Scene& scene, int n, uint64_t seed) {
    if (scene.volumes.empty()) throw std::runtime_error("unit_costs needs a volume");
    if (n < 1) throw std::runtime_error("unit_costs needs n >= 1");
    const Volume& v = scene.volumes[0];
    UnitCosts out;
    Rng rng(seed, 1, 2);
    // The box lookups and rays are drawn in: the grid's active box (index space).
    IndexBox box = v.grid ? v.grid->active : v.box;
    if (box.empty()) box = IndexBox{{0, 0, 0}, {1, 1, 1}};
    float lo[3], ext[3];
    for (int a = 0; a < 3; ++a) lo[a] = float(box.lo[a]), ext[a] = float(box.hi[a] - box.lo[a] + 1);
    auto random_point = [&] {
        return Vec3(lo[0] + rng.uniform() * ext[0], lo[1] + rng.uniform() * ext[1], lo[2] + rng.uniform() * ext[2]);
    };
    using clock = std::chrono::steady_clock;
    volatile float sink = 0;
    float acc = 0;
    {
        // Uniformly random points: out of cache on a production grid, the honest worst case.
        std::vector<Vec3> pts(static_cast<size_t>(n));
        for (auto& p : pts) p = random_point();
        VolumeReader rd(v);
        auto t0 = clock::now();
        for (const Vec3& p : pts) acc += rd.density(p);
        out.lookup_ns = std::chrono::duration<double, std::nano>(clock::now() - t0).count() / n;
    }
    {
        // Along random rays, one reader per ray, steps of one voxel on average (exponential):
        // the coherent access a tracker makes.
        const int per_ray = 256, rays = std::max(1, n / per_ray);
        std::vector<float> steps(size_t(per_ray) * 4);
        uint64_t count = 0;
        double ns = 0;
        for (int r = 0; r < rays; ++r) {
            Vec3 o = random_point();
            Vec3 d = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
            for (float& x : steps) x = -std::log(1.0f - rng.uniform());
            auto t0 = clock::now();
            VolumeReader rd(v);
            Vec3 p = o;
            for (int i = 0; i < per_ray; ++i) {
                p = p + d * steps[i];
                acc += rd.density(p);
            }
            ns += std::chrono::duration<double, std::nano>(clock::now() - t0).count();
            count += per_ray;
        }
        out.lookup_ray_ns = ns / double(std::max<uint64_t>(1, count));
    }
    sink = acc;
    (void)sink;
    Stats st;
    const int rays = std::max(1, n / 100);
    auto t0 = clock::now();
    for (int i = 0; i < rays; ++i) {
        Vec3 o = random_point();
        Vec3 d = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
        MajorantWalker w(v.maj(), o, d, -1e30f, 1e30f);
        float a, b;
        DensityBounds bb;
        while (w.next(a, b, bb, st)) {
        }
    }
    out.visits = st.node_visits;
    out.visit_ns =
        std::chrono::duration<double, std::nano>(clock::now() - t0).count() / std::max<uint64_t>(1, out.visits);
    return out;
}

}  // namespace nimbus
