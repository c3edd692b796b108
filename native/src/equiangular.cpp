#include "equiangular.h"
#include "integrator.h"
#include <cmath>
#include "phase.h"

namespace nimbus {

Equiangular::Equiangular(const Ray& ray, Vec3 c, float a, float b) : a_(a), b_(b) {
    const Vec3 oc = c - ray.o;
    delta_ = double(dot(oc, ray.d));
    const Vec3 foot = oc - ray.d * float(delta_);
    // A light on the ray's line: keep the density finite (the integrand is too, for a light of
    // any size; a true point on the line is an infinitely bright spot either way).
    const double span = std::isfinite(b) ? double(b) - double(a) : std::abs(delta_ - double(a)) + 1.0;
    dist_ = std::max(double(length(foot)), 1e-6 * std::max(span, 1e-3));
    th_a_ = std::atan((double(a) - delta_) / dist_);
    th_b_ = std::atan((double(b) - delta_) / dist_);
    valid_ = b > a && std::isfinite(th_a_) && std::isfinite(th_b_) && th_b_ > th_a_ && std::isfinite(dist_);
}

float Equiangular::sample(float u) const {
    const double t = delta_ + dist_ * std::tan(th_a_ + double(u) * (th_b_ - th_a_));
    return std::min(std::max(float(t), a_), b_);
}

float Equiangular::pdf(float t) const {
    if (!valid_ || !(t >= a_ && t <= b_)) return 0.0f;
    const double x = double(t) - delta_;
    return float(dist_ / ((th_b_ - th_a_) * (dist_ * dist_ + x * x)));
}

bool scattering_range(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, float& a, float& b) {
    float lo = kInf, hi = -kInf;
    for (const Volume& v : vols) {
        if (v.emits() || !(v.maj().global().dmax > 0.0f)) continue;
        if (v.everywhere) {  // the world volume: the whole ray (to infinity, for an equiangular point)
            lo = std::min(lo, tmin), hi = std::max(hi, tmax);
            continue;
        }
        const VolumeRay r(v, ray);
        float tn = tmin, tf = std::min(tmax, ray.clip);
        if (!v.maj().clip_to_data(r.o, r.d, tn, tf)) continue;
        lo = std::min(lo, tn);
        hi = std::max(hi, tf);
    }
    if (!(lo < hi)) return false;
    a = lo, b = hi;
    return true;
}

namespace {

// Calls f(volume, mu_t, mu_s) for every medium (not an emitter) present at world point x.
template <class F>
void for_each_medium_at(const std::vector<Volume>& vols, Vec3 x, Stats& stats, F&& f) {
    for (const Volume& v : vols) {
        if (v.emits()) continue;
        const Vec3 p = v.world_to_index.point(x);
        if (!v.everywhere && !v.maj().in_data(p)) continue;
        if (v.boundary && !v.boundary->contains(x, stats.mesh_casts)) continue;  // in the mesh's box, not in it
        RGB mt, ms;
        read_coefficients(v, VolumeReader(v), p, mt, ms, stats);
        f(v, mt, ms);
    }
}

}  // namespace

void medium_at(const std::vector<Volume>& vols, Vec3 x, PointMedium& m, Stats& stats) {
    m.mu_t = m.mu_s = RGB(0.0f);
    m.parts.clear();
    for_each_medium_at(vols, x, stats, [&](const Volume& v, const RGB& mt, const RGB& ms) {
        m.mu_t = clamp_rate(m.mu_t + mt);
        m.mu_s = clamp_rate(m.mu_s + ms);
        if (!ms.is_zero()) m.parts.push_back({&v, ms});
    });
}

int object_at(const std::vector<Volume>& vols, Vec3 x, float u, Stats& stats) {
    SmallVec<std::pair<int, float>, kInlineOverlap> parts;
    float total = 0.0f;
    for_each_medium_at(vols, x, stats, [&](const Volume& v, const RGB& mt, const RGB&) {
        const float m = mt.avg();
        if (m > 0.0f && std::isfinite(m)) parts.push_back({v.object, m}), total += m;
    });
    float r = u * total;
    for (int i = 0; i < parts.size(); ++i) {
        if (r < parts[i].second) return parts[i].first;
        r -= parts[i].second;
    }
    return parts.size() > 0 ? parts[parts.size() - 1].first : -1;
}

RGB equiangular_direct(const Scene& scene, const Ray& ray, float tmin, float a, float b, int c, const RGB& w,
                       Rng& rng, Stats& stats) {
    // One light, picked by its power: its technique's density is then P(k) p_e(t).
    const std::vector<float>& pick = scene.plan.equiangular_pick;
    float u = rng.dim1();
    size_t k = 0;
    for (; k + 1 < pick.size() && !(u < pick[k]); ++k) u -= pick[k];
    while (k > 0 && !(pick[k] > 0.0f)) --k;  // (rounding at the end of the list)
    const float P = pick.empty() ? 0.0f : pick[k];
    if (!(P > 0.0f)) return RGB(0.0f);
    const LocalLight& light = scene.lights[k];
    const Equiangular eq(ray, light.pos, a, b);
    if (!eq.valid()) return RGB(0.0f);
    const float t = eq.sample(rng.dim1());
    const float p = P * eq.pdf(t);
    if (!(p > 0.0f)) return RGB(0.0f);
    const Vec3 x = ray.o + ray.d * t;
    PointMedium m;
    medium_at(scene.volumes, x, m, stats);
    if (m.parts.size() == 0) return RGB(0.0f);  // no scattering there: nothing to estimate, no rays
    Vec3 wl;
    float dist;
    RGB weight;
    if (!light.sample(x, rng, wl, dist, weight)) return RGB(0.0f);
    RGB phase_ms(0.0f);  // sum over volumes of mu_s,i phase_i
    for (int i = 0; i < m.parts.size(); ++i)
        phase_ms += m.parts[i].mu_s * hg_eval(dot(ray.d, wl), m.parts[i].vol->coeff.g);
    const float q = reduce_max(m.mu_t, c);
    const RGB f = w * phase_ms * weight * (light.volume_factor / (p + q));  // w_e / p = 1 / (p + q)
    if (f.is_zero()) return RGB(0.0f);
    const Settings& st = scene.settings;
    const RGB T_seg =
        transmittance(scene.volumes, scene.plan.shadow, st.majorant_scale, st.step, ray, tmin, t, c, rng, stats);
    if (T_seg.is_zero()) return RGB(0.0f);
    const RGB T_light = visibility(scene, Ray{x, wl}, 0.0f, dist, c, rng, stats);
    return f * T_seg * T_light;
}

float free_path_weight(const Ray& ray, float a, float b, Vec3 light_pos, float pick, float t, float q) {
    const float p = pick > 0.0f ? pick * Equiangular(ray, light_pos, a, b).pdf(t) : 0.0f;
    return q > 0.0f || p > 0.0f ? q / (p + q) : 1.0f;
}

}  // namespace nimbus
