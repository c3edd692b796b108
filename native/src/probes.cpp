#include "probes.h"
#include "integrator.h"
#include "phase.h"
#include "session.h"
#include <algorithm>
#include <chrono>
#include <stdexcept>

namespace nimbus {

ShadowEstimator parse_estimator(const std::string& name) {
    // Every estimator by the name the plan reports it under (shadow_name).
    std::string names;
    for (ShadowEstimator e : {ShadowEstimator::Ratio, ShadowEstimator::TrackLength, ShadowEstimator::ResidualRatio,
                              ShadowEstimator::RayMarching, ShadowEstimator::UnbiasedRayMarching,
                              ShadowEstimator::Telescoping}) {
        if (name == shadow_name(e)) return e;
        names += (names.empty() ? "" : ", ") + shadow_name(e);
    }
    throw std::runtime_error("unknown estimator '" + name + "' (" + names + ")");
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

void sample_environment(const Scene& scene, int n, uint64_t seed, float* dir, float* radiance, float* pdf) {
    if (!scene.environment) throw std::runtime_error("sample_environment needs an environment map");
    for (int i = 0; i < n; ++i) {
        Rng rng(seed, 0, uint64_t(i));
        float u1, u2, p = 0.0f;
        rng.dims2(u1, u2);
        Vec3 d(0.0f, 0.0f, 0.0f);
        if (!scene.environment->sample(u1, u2, d, p)) p = 0.0f;
        const RGB L = scene.environment->eval(d);
        for (int k = 0; k < 3; ++k) dir[i * 3 + k] = d[k], radiance[i * 3 + k] = L[k];
        pdf[i] = p;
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
    // As the tracker meets them: the tentative collisions of delta-tracked walks (up to 8 real
    // collisions each, the majorant walker's bounds; HG scattering with the volume's g), and
    // with a sun, the tentative collisions of each real collision's ratio-tracked shadow ray,
    // recorded untimed, then read again in order with one reader per ray, timed.
    const float sig = v.coeff.sigma_t.max();
    const bool shadows = !scene.suns.empty();
    const Vec3 to_sun = shadows ? v.world_to_index.vector(scene.suns[0].to_light) : Vec3(0.0f, 0.0f, 0.0f);
    struct Recorded {
        std::vector<Vec3> pts;
        std::vector<uint32_t> ray_end;  // end of each ray's points in pts
    };
    // p in the volume's index space, dw a unit world direction (t in world units).
    auto track = [&](Recorded& rec, size_t cap, Vec3 p, Vec3 dw, float tmin, float tmax, Stats& st) {
        VolumeReader rd(v);
        // Tentative collisions of p + t d on [t0, t1) until the first real one (ratio: none is
        // real; all are recorded); true and p at the real collision if one was found.
        auto walk = [&](Vec3& q0, Vec3 d, float a, float b, bool ratio) {
            MajorantWalker w(v.maj(), q0, d, a, b);
            float t0, t1;
            DensityBounds bd;
            double depth = -std::log(1.0 - double(rng.uniform()));
            const size_t first = rec.pts.size();
            bool real = false;
            while (!real && rec.pts.size() < cap && w.next(t0, t1, bd, st)) {
                const double mu = double(sig) * bd.dmax;
                if (!(mu > 0)) continue;
                double t = t0 + depth / mu;
                for (; t < t1 && rec.pts.size() < cap; t += -std::log(1.0 - double(rng.uniform())) / mu) {
                    const Vec3 q = q0 + d * float(t);
                    rec.pts.push_back(q);
                    if (!ratio && rng.uniform() * bd.dmax < rd.density(q)) {
                        real = true, q0 = q;
                        break;
                    }
                }
                depth = (t - t1) * mu;
            }
            if (rec.pts.size() > first) rec.ray_end.push_back(uint32_t(rec.pts.size()));
            return real;
        };
        Vec3 d = v.world_to_index.vector(dw);
        for (int bounce = 0; bounce < 8 && rec.pts.size() < cap; ++bounce) {
            if (!walk(p, d, bounce ? 0.0f : tmin, bounce ? 1e30f : tmax, false)) break;
            if (shadows) {
                Vec3 q = p;
                walk(q, to_sun, 0.0f, 1e30f, true);
            }
            dw = hg_sample(dw, v.coeff.g, rng.uniform(), rng.uniform());
            d = v.world_to_index.vector(dw);
        }
    };
    auto replay = [&](const Recorded& rec) {
        auto t0 = clock::now();
        size_t k = 0;
        for (uint32_t e : rec.ray_end) {
            VolumeReader r(v);
            for (; k < e; ++k) acc += r.density(rec.pts[k]);
        }
        return std::chrono::duration<double, std::nano>(clock::now() - t0).count() / double(std::max<size_t>(1, rec.pts.size()));
    };
    {
        // From uniformly random points in the box: no two walks near each other (the worst case).
        Recorded rec;
        rec.pts.reserve(size_t(n));
        Stats st;
        for (int tries = 0; int(rec.pts.size()) < n && tries < 64 * n; ++tries) {
            const Vec3 dw = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
            track(rec, size_t(n), random_point(), dw, 0.0f, 1e30f, st);
        }
        if (!rec.pts.empty()) out.lookup_track_ns = replay(rec), out.track_lookups = rec.pts.size();
    }
    if (scene.camera.width > 0 && scene.camera.height > 0 && !scene.camera.degenerate_frame()) {
        // From the camera, one path per pixel at the pixel's centre, pixels in the render's
        // order (its tiles, rows within a tile): neighbouring paths meet the same leaves, as
        // in a render.
        const Camera& cam = scene.camera;
        Recorded rec;
        Stats st;
        for (const Tile& tl : render_tiles(cam, scene.settings.tile_size)) {
            if (int(rec.pts.size()) >= n) break;
            for (int y = tl.y; y < tl.y + tl.h; ++y)
                for (int x = tl.x; x < tl.x + tl.w; ++x) {
                    float tmin, tmax;
                    const Ray r = cam.generate((x + 0.5f) / cam.width, (y + 0.5f) / cam.height, tmin, tmax);
                    track(rec, size_t(n), v.world_to_index.point(r.o), r.d, tmin, tmax, st);
                }
        }
        if (!rec.pts.empty()) out.lookup_render_ns = replay(rec), out.render_lookups = rec.pts.size();
    }
    sink = acc;
    (void)sink;
    // Cell steps: the walk of whole random lines through the structure, less the cost of
    // setting up a walker per ray (measured apart on the same rays): the marginal step.
    const int rays = std::max(1, n / 100);
    std::vector<Vec3> ro(size_t(rays) * 2);
    for (int i = 0; i < rays; ++i) {
        ro[2 * i] = random_point();
        ro[2 * i + 1] = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
    }
    int alive = 0;
    auto ts = clock::now();
    for (int i = 0; i < rays; ++i) {
        MajorantWalker w(v.maj(), ro[2 * i], ro[2 * i + 1], -1e30f, 1e30f);
        alive += w.done() ? 0 : 1;
    }
    const double setup = std::chrono::duration<double, std::nano>(clock::now() - ts).count();
    Stats st;
    double depth = 0;
    auto t0 = clock::now();
    for (int i = 0; i < rays; ++i) {
        // What a tracker does in a cell without an event: its optical depth, summed, cell by
        // cell (its quiet stretches, walk_cells).
        MajorantWalker w(v.maj(), ro[2 * i], ro[2 * i + 1], -1e30f, 1e30f);
        w.walk_cells([&](float a, float b, DensityBounds bb) {
            depth += double(bb.dmax - bb.dmin) * (double(b) - double(a));
            return true;
        }, st);
    }
    const double total = std::chrono::duration<double, std::nano>(clock::now() - t0).count();
    sink = float(alive) + float(depth);
    out.visits = st.node_visits;
    out.ray_setup_ns = setup / rays;
    out.visit_ns = std::max(0.0, total - setup) / double(std::max<uint64_t>(1, out.visits));
    return out;
}

}  // namespace nimbus
