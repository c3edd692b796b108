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
    std::vector<Vec3> pts(static_cast<size_t>(n));
    for (auto& p : pts)
        p = Vec3(rng.uniform() * (v.grid.dims[0] - 1), rng.uniform() * (v.grid.dims[1] - 1),
                 rng.uniform() * (v.grid.dims[2] - 1));
    volatile float sink = 0;
    auto t0 = std::chrono::steady_clock::now();
    float acc = 0;
    for (const Vec3& p : pts) acc += v.density(p);
    auto t1 = std::chrono::steady_clock::now();
    sink = acc;
    (void)sink;
    out.lookup_ns = std::chrono::duration<double, std::nano>(t1 - t0).count() / n;
    Stats st;
    const int rays = std::max(1, n / 100);
    const float* ext = v.octree.extent();
    t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < rays; ++i) {
        Vec3 o(rng.uniform() * ext[0], rng.uniform() * ext[1], rng.uniform() * ext[2]);
        Vec3 d = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
        OctreeWalker w(v.octree, o, d, -1e30f, 1e30f);
        float a, b;
        DensityBounds bb;
        while (w.next(a, b, bb, st)) {
        }
    }
    t1 = std::chrono::steady_clock::now();
    out.visits = st.node_visits;
    out.visit_ns = std::chrono::duration<double, std::nano>(t1 - t0).count() / std::max<uint64_t>(1, out.visits);
    return out;
}

}  // namespace nimbus
