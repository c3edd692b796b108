#include "scene.h"
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>

namespace nimbus {
namespace {

// Below this optical depth across a volume (Volume::depth_across) a free path through it
// mostly leaves without a vertex: there auto scatters by reservoir (see plan_scene).
constexpr double kThinDepth = 3.0;

const std::pair<Method, const char*> kMethods[] = {
    {Method::Auto, "auto"},
    {Method::Delta, "delta"},
    {Method::Decomposition, "decomposition"},
    {Method::Spectral, "spectral"},
    {Method::SpectralDecomposition, "spectral-decomposition"},
    {Method::WeightedDelta, "weighted-delta"},
    {Method::RayMarching, "ray-marching"},
};

std::string join(const std::vector<std::string>& v) {
    std::string s;
    for (const auto& x : v) s += (s.empty() ? "" : ", ") + x;
    return s;
}

std::string percent(double x) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.0f%%", 100.0 * x);
    return buf;
}

}  // namespace

std::vector<std::string> method_names() {
    std::vector<std::string> out;
    for (auto& m : kMethods) out.push_back(m.second);
    return out;
}

std::string method_name(Method m) {
    for (auto& x : kMethods)
        if (x.first == m) return x.second;
    return "?";
}

Method parse_method(const std::string& name) {
    for (auto& x : kMethods)
        if (name == x.second) return x.first;
    throw std::runtime_error("unknown method '" + name + "' (available: " + join(method_names()) + ")");
}

std::string scheme_name(SpectralScheme s) {
    switch (s) {
        case SpectralScheme::Max: return "max";
        case SpectralScheme::Average: return "average";
        case SpectralScheme::History: return "history";
        case SpectralScheme::Mis: return "mis";
    }
    return "history";
}

SpectralScheme parse_scheme(const std::string& name) {
    if (name == "max") return SpectralScheme::Max;
    if (name == "average") return SpectralScheme::Average;
    if (name == "history") return SpectralScheme::History;
    if (name == "mis") return SpectralScheme::Mis;
    throw std::runtime_error("unknown spectral scheme '" + name + "' (available: max, average, history)");
}

std::string shadow_name(ShadowEstimator s) {
    switch (s) {
        case ShadowEstimator::TrackLength: return "track-length";
        case ShadowEstimator::Ratio: return "ratio";
        case ShadowEstimator::ResidualRatio: return "residual-ratio";
        case ShadowEstimator::RayMarching: return "ray-marching";
        case ShadowEstimator::UnbiasedRayMarching: return "unbiased-ray-marching";
        case ShadowEstimator::Telescoping: return "telescoping";
    }
    return "?";
}

ShadowChoice parse_shadow(const std::string& name) {
    if (name == "auto") return ShadowChoice::Auto;
    if (name == "track-length") return ShadowChoice::TrackLength;
    if (name == "ratio") return ShadowChoice::Ratio;
    if (name == "residual-ratio") return ShadowChoice::ResidualRatio;
    if (name == "unbiased-ray-marching") return ShadowChoice::UnbiasedRayMarching;
    if (name == "telescoping") return ShadowChoice::Telescoping;
    throw std::runtime_error("unknown shadow estimator '" + name +
                             "' (available: auto, track-length, ratio, residual-ratio, unbiased-ray-marching, telescoping)");
}

void plan_scene(Scene& scene) {
    const Settings& st = scene.settings;
    Plan& plan = scene.plan;
    plan.volume_models.clear();

    // Equiangular points only where a local light reaches a medium that scatters: one point
    // per segment, for a light picked by its power (so many lights cost no more rays).
    bool scatters = false;
    double depth = 0.0;  // the largest optical depth of a scattering volume across its mean chord (below)
    for (const Volume& v : scene.volumes) {
        if (v.emits() || v.coeff.sigma_s.is_zero()) continue;
        scatters = true;
        depth = std::max(depth, v.depth_across);
    }
    plan.equiangular_pick.assign(scene.lights.size(), 0.0f);
    double total = 0.0;
    for (size_t i = 0; i < scene.lights.size(); ++i) {
        const LocalLight& l = scene.lights[i];
        const double p = l.visible_volume ? double(std::max(l.power.max(), 0.0f)) * std::max(l.volume_factor, 0.0f) : 0.0;
        plan.equiangular_pick[i] = float(std::isfinite(p) ? p : 0.0);
        total += plan.equiangular_pick[i];
    }
    plan.equiangular = st.equiangular && scatters && total > 0.0 && std::isfinite(total);
    for (float& p : plan.equiangular_pick) p = plan.equiangular ? float(p / total) : 0.0f;

    // Scatter vertices. The reservoir gives every segment through a medium a vertex (and its
    // direct light) and collects emission along the whole segment, at the price of walking
    // the segment to its end: it pays where the free path's vertices are few or noisy, not
    // in a dense grey medium, where a free path collides early. Measured at equal samples
    // (efficiency against the free path, 32 spp, 4-12 seeds, 2026-12-22): the emissive fire
    // 5.0x, the fog cube (homogeneous: the reservoir walks nothing there, one exact piece per
    // segment) 3.8x, the thin sun-lit fog (optical depth ~1.8 across) 2.8x, the chromatic
    // cloud 1.5x, a thin fog lit by a point light (~0.6) 1.24x; the dense cloud (~5.8) 0.96x
    // and its HDRI-lit twin (~9.7) 0.57x. (The procedural noise cloud, ~8.4 by its majorants,
    // is the exception left: 1.3x, but it stays with the free path.)
    bool all_homogeneous = scatters;
    for (const Volume& v : scene.volumes)
        if (!v.emits() && !v.coeff.sigma_s.is_zero()) all_homogeneous &= v.homogeneous();
    switch (st.scatter) {
        case ScatterChoice::FreePath: plan.reservoir = false; break;
        case ScatterChoice::Reservoir: plan.reservoir = true; break;
        case ScatterChoice::Auto:
            plan.reservoir = st.method == Method::Auto && (scene.emissive || scene.chromatic || all_homogeneous ||
                                                           (scatters && depth < kThinDepth));
            break;
    }

    // How much of each volume's majorant a per-node control covers: where it is
    // large, decomposition tracking skips most lookups. With a finer structure for
    // thinning, its bounds are the ones free paths meet (tighter than the walked cells');
    // under the reservoir free paths give no vertices, and the control serves the shadow
    // rays, which walk the coarser cells: their share then (measured: where the finer
    // cells' share alone chose decomposition, the fire and the point-lit fog rendered 6-7 %
    // slower for the same variance).
    auto bounds_of = [&](const Volume& v) -> const Majorants& {
        return v.maj().fine() && !plan.reservoir ? *v.maj().fine() : v.maj();
    };
    double sum_min = 0, sum_max = 0;
    for (const Volume& v : scene.volumes) {
        sum_min += bounds_of(v).sum_min_volume() * v.coeff.sigma_t.max() * std::pow(double(v.voxel_length), 3);
        sum_max += bounds_of(v).sum_max_volume() * v.coeff.sigma_t.max() * std::pow(double(v.voxel_length), 3);
    }
    const double control_share = sum_max > 0 ? sum_min / sum_max : 0.0;
    // Auto's structures are tuned for a control only where the cost model found that it pays
    // (its quiet cells cost more); decomposition then, if the control covers a real share.
    bool tuned = false;
    for (const Volume& v : scene.volumes) tuned |= v.maj().tuned_for_control();
    const bool control_pays = tuned && control_share >= kMinControlShare;

    Method m = st.method;
    if (m == Method::Auto) {
        // Spectral MIS has no control (it is spectral tracking with per-channel majorants): it
        // replaces spectral decomposition where free paths give the scatter vertices. Under
        // the reservoir (auto's choice on chromatic media) free paths serve only the mist and
        // Cryptomatte passes, and the control keeps the shadow rays' residual ratio tracking.
        const bool mis_paths = st.scheme == SpectralScheme::Mis && st.scatter == ScatterChoice::FreePath;
        if (scene.chromatic) m = mis_paths ? Method::Spectral : Method::SpectralDecomposition;
        else m = control_pays ? Method::Decomposition : Method::Delta;
    }
    plan.method = m;
    FreePathConfig& fp = plan.free_path;
    fp.majorant_scale = st.majorant_scale;
    fp.step = st.step;
    const EventRule spectral_rule = st.scheme == SpectralScheme::Max       ? EventRule::Max
                                    : st.scheme == SpectralScheme::Average ? EventRule::Average
                                    : st.scheme == SpectralScheme::Mis     ? EventRule::Mis
                                                                           : EventRule::History;
    switch (m) {
        case Method::Delta: fp.rule = EventRule::Analog; break;
        case Method::Decomposition:
            fp.rule = EventRule::Analog;
            fp.control = ControlMode::Tracked;
            break;
        case Method::Spectral: fp.rule = spectral_rule; break;
        case Method::SpectralDecomposition:
            fp.rule = spectral_rule;
            fp.control = ControlMode::Tracked;
            break;
        case Method::WeightedDelta: fp.rule = EventRule::History; break;
        case Method::RayMarching:
            fp.rule = EventRule::Analog;
            fp.ray_marching = true;
            break;
        case Method::Auto: break;
    }
    plan.spectral = scene.chromatic && (m == Method::Spectral || m == Method::SpectralDecomposition);

    switch (st.shadow) {
        case ShadowChoice::TrackLength: plan.shadow = ShadowEstimator::TrackLength; break;
        case ShadowChoice::Ratio: plan.shadow = ShadowEstimator::Ratio; break;
        case ShadowChoice::ResidualRatio: plan.shadow = ShadowEstimator::ResidualRatio; break;
        case ShadowChoice::UnbiasedRayMarching: plan.shadow = ShadowEstimator::UnbiasedRayMarching; break;
        case ShadowChoice::Telescoping: plan.shadow = ShadowEstimator::Telescoping; break;
        case ShadowChoice::Auto: {
            // A homogeneous medium (a mesh domain, the world volume) is all control: residual
            // ratio tracking passes it in closed form, where ratio tracking's estimate is 0 or
            // 1 (every tentative collision of an exact cell weighs 1 - mu / mu_bar = 0).
            bool homogeneous = false;
            for (const Volume& v : scene.volumes) homogeneous |= v.homogeneous() && !v.emits();
            plan.shadow = m == Method::RayMarching ? ShadowEstimator::RayMarching
                          : (fp.control == ControlMode::Tracked || homogeneous ? ShadowEstimator::ResidualRatio
                                                                               : ShadowEstimator::Ratio);
            break;
        }
    }

    for (const Volume& v : scene.volumes) {
        const double vmax = bounds_of(v).sum_max_volume(), vmin = bounds_of(v).sum_min_volume();
        const bool homogeneous = vmax > 0 && vmin >= 0.99 * vmax;
        std::string model = v.name + ": " + (homogeneous ? "homogeneous" : (v.coeff.grey() ? "grey" : "chromatic")) +
                            " -> " + method_name(m) + " (control " + percent(vmax > 0 ? vmin / vmax : 0) +
                            " of majorant, " + std::to_string(v.maj().cells()) + " cells of " +
                            std::to_string(v.maj().cell_size()) + "^3 voxels" +
                            (v.maj().fine() ? ", thinned by " + std::to_string(v.maj().fine()->cells()) + " of " +
                                                  std::to_string(v.maj().fine()->cell_size()) + "^3"
                                            : std::string()) +
                            ")";
        plan.volume_models.push_back(model);
    }

    // Combinations the theory says are biased.
    if (st.majorant_scale < 1.0f) {
        const bool analog = fp.rule == EventRule::Analog && !fp.ray_marching;
        if (analog)
            scene.warnings.push_back("method '" + method_name(m) + "' with majorant scale " +
                                     std::to_string(st.majorant_scale) +
                                     " < 1 is biased (non-bounding majorants); use weighted-delta");
        else if (m == Method::Spectral || m == Method::SpectralDecomposition)
            scene.warnings.push_back("spectral tracking with non-bounding majorants (scale " +
                                     std::to_string(st.majorant_scale) +
                                     ") is unbiased but its weights may diverge");
        if (plan.shadow == ShadowEstimator::TrackLength)
            scene.warnings.push_back("track-length shadow rays with majorant scale < 1 are biased; use ratio tracking");
    }
    if (m == Method::RayMarching)
        scene.warnings.push_back("ray marching is biased (step " + std::to_string(st.step) + " voxels)");
}

}  // namespace nimbus
