#include "tracking.h"

namespace nimbus {

// ------------------------------------------------------------------ segment stream

SegmentStream::SegmentStream(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, bool emitters)
    : t_(tmin) {
    if (vols.size() <= size_t(kInlineTracks)) {
        tracks_ = reinterpret_cast<Track*>(local_);
    } else {
        heap_.reset(new unsigned char[vols.size() * sizeof(Track) + alignof(Track)]);
        void* p = heap_.get();
        size_t space = vols.size() * sizeof(Track) + alignof(Track);
        tracks_ = static_cast<Track*>(std::align(alignof(Track), vols.size() * sizeof(Track), p, space));
    }
    for (size_t i = 0; i < vols.size(); ++i) {
        const Volume& v = vols[i];
        if (v.emits() && !emitters) continue;
        const VolumeRay r(v, ray);
        // Volume objects end at the ray's clip; the world volume goes on (to kWorldEnd).
        const float end = v.everywhere ? std::min(tmax, kWorldEnd) : std::min(tmax, ray.clip);
        if (!(end > tmin)) continue;
        Track* tr = new (&tracks_[n_]) Track(v, int(i), r, tmin, end);
        bool keep;
        if (v.everywhere) {  // one piece, the whole ray
            tr->c0 = tmin, tr->c1 = end, tr->cb = DensityBounds{1.0f, 1.0f}, tr->cell_used = false;  // density 1
            keep = true;
        } else {
            if (!tr->walker.done() && v.boundary) casts_ += v.boundary->inside(ray.o, ray.d, tmin, end, tr->inside);
            keep = !tr->walker.done() && (!v.boundary || tr->inside.size() > 0);
        }
        if (!keep) tr->~Track();  // the ray misses it: no track
        else ++n_;
    }
}

// The next piece of the track: the walker's next cell, or for a mesh domain the next
// overlap of its cells with the stretches inside the mesh.
bool SegmentStream::Track::next(Stats& stats) {
    if (vol->everywhere) {
        if (cell_used) return false;
        s0 = c0, s1 = c1, b = cb, cell_used = true;
        return true;
    }
    if (!vol->boundary) return walker.next(s0, s1, b, stats);
    for (;;) {
        if (stretch >= inside.size()) return false;
        if (cell_used) {
            if (!walker.next(c0, c1, cb, stats)) return false;
            cell_used = false;
        }
        const Stretch& st = inside[stretch];
        if (c1 <= st.t0) {  // the cell ends before the stretch
            cell_used = true;
            continue;
        }
        if (c0 >= st.t1) {  // the stretch ends before the cell
            ++stretch;
            continue;
        }
        s0 = std::max(c0, st.t0), s1 = std::min(c1, st.t1), b = cb;
        if (c1 <= st.t1) cell_used = true;
        else ++stretch;
        return true;
    }
}

SegmentStream::~SegmentStream() {
    for (int i = 0; i < n_; ++i) tracks_[i].~Track();
}

bool SegmentStream::next(Segment& seg, Stats& stats) {
    stats.mesh_casts += uint64_t(casts_);
    casts_ = 0;
    for (;;) {
        // Fetch a current segment for every track that needs one.
        float start = kInf;
        for (Track& tr : tracks()) {
            while (tr.alive && tr.s1 <= t_) tr.alive = tr.next(stats);
            if (tr.alive) start = std::min(start, std::max(tr.s0, t_));
        }
        if (start == kInf) return false;
        float end = kInf;
        seg.part.clear();
        for (Track& tr : tracks()) {
            if (!tr.alive) continue;
            if (tr.s0 > start) {
                end = std::min(end, tr.s0);
                continue;
            }
            end = std::min(end, tr.s1);
            if (tr.b.dmax > 0.0f) seg.part.push_back(Segment::Part{tr.vol, tr.index, &tr.ray, &tr.reader, tr.b});
        }
        seg.t0 = start;
        seg.t1 = end;
        t_ = end;
        if (seg.size() > 0 && end > start) return true;  // empty pieces are skipped
    }
}

// ------------------------------------------------------------------ event choice

namespace {

// |mu| reduced over channels as the rule says; w is the path weight.
inline float event_measure(EventRule rule, const RGB& mu, const RGB& w, int c) {
    switch (rule) {
        case EventRule::Analog: return std::max(mu[c < 0 ? 0 : c], 0.0f);
        case EventRule::Max: return c >= 0 ? std::abs(mu[c]) : std::max(std::abs(mu[0]), std::max(std::abs(mu[1]), std::abs(mu[2])));
        case EventRule::Average: return c >= 0 ? std::abs(mu[c]) : (std::abs(mu[0]) + std::abs(mu[1]) + std::abs(mu[2])) / 3.0f;
        case EventRule::History:
        case EventRule::Mis:
            return (std::abs(w[0] * mu[0]) + std::abs(w[1] * mu[1]) + std::abs(w[2] * mu[2])) / 3.0f;
    }
    return 0.0f;
}

constexpr float kDivergedWeight = 1e20f;

// Records the largest |weight|; returns false when the weights diverged (then
// the path is ended with zero weight and counted: weighted trackers with
// non-bounding majorants can grow without bound, which is what the stability
// tests measure, and a NaN or Inf must never reach a pixel).
inline bool note_weight(RGB& w, Stats& stats) {
    const float m = w.max_abs();
    if (!(m <= kDivergedWeight)) {
        ++stats.diverged;
        w = RGB(0.0f);
        return false;
    }
    if (m > stats.max_weight) stats.max_weight = m;
    return true;
}

}  // namespace

// ------------------------------------------------------------------ ray marching

namespace {

// Biased fixed-step baseline (Cycles' "Biased" mode): optical depth by the
// midpoint rule on jittered steps of `step` voxels, free path by inverting it.
FreePath march_free_path(const std::vector<Volume>& vols, const FreePathConfig& cfg, const Ray& ray, float tmin,
                         float tmax, int c, const RGB& w, Rng& rng, Stats& stats, RGB* emitted) {
    const float target = -std::log(1.0f - rng.uniform());
    const float jitter = rng.uniform();
    const int ch = c < 0 ? 0 : c;
    float tau = 0.0f;
    FreePath out;
    Segment seg;
    SegmentStream stream(vols, ray, tmin, tmax, emitted != nullptr);
    Mix mix;
    while (stream.next(seg, stats)) {
        const int n = seg.size();
        double h = kInf;
        for (int i = 0; i < n; ++i) h = std::min(h, double(cfg.step) * seg.part[i].vol->voxel_length);
        mix.e.resize(n);
        // Step k starts at t0 + k h, in double: `a += h` in float stalls once h is below the resolution of t.
        const double t0 = seg.t0, len = double(seg.t1) - t0;
        const int64_t steps = std::max<int64_t>(1, int64_t(std::ceil(len / h)));
        for (int64_t k = 0; k < steps; ++k) {
            const double a = t0 + double(k) * h, b = std::min(a + h, double(seg.t1));
            const float tm = float(a + double(jitter) * (b - a));
            const float dt = float(b - a);
            for (int i = 0; i < n; ++i) {
                Mix::Entry& e = mix.e[i];
                e.vol = seg.part[i].vol;
                e.rd = seg.part[i].rd;
                e.index = seg.part[i].index;
                const Volume& v = *e.vol;
                const Vec3 pa = seg.part[i].ray->at(tm);
                e.x = v.emits() ? 0.0f : mix.read(i, pa, stats);
                if (v.emits()) e.em = e.rd->emission(pa);
                ++stats.lookups;
            }
            const RGB mu_t = mix.mu_t();
            const float mu = mu_t[ch];
            const bool hit = tau + mu * dt >= target && mu > 0.0f;
            const float t_hit = hit ? float(a + double((target - tau) / mu)) : 0.0f;
            if (emitted) *emitted += w * mix.emission() * (hit ? float(double(t_hit) - a) : dt);
            if (hit) {
                out.t = t_hit;
                ++stats.real_collisions;
                const RGB mu_s = mix.mu_s();
                const float ms = mu_s[ch];
                if (rng.uniform() * mu >= ms) {
                    out.type = FreePath::Absorb;
                    return out;
                }
                out.type = FreePath::Scatter;
                float u = rng.uniform() * ms;
                out.volume = mix.e[n - 1].index;
                for (int i = 0; i < n; ++i) {
                    u -= mix.mu_s_of(i)[ch];
                    if (u < 0.0f) {
                        out.volume = mix.e[i].index;
                        break;
                    }
                }
                return out;
            }
            tau += mu * dt;
        }
    }
    return out;
}

}  // namespace

// ------------------------------------------------------------------ free paths

FreePath sample_free_path(const std::vector<Volume>& vols, const FreePathConfig& cfg, const Ray& ray, float tmin,
                          float tmax, int c, RGB& w, Rng& rng, Stats& stats, RGB* emitted) {
    if (cfg.ray_marching) return march_free_path(vols, cfg, ray, tmin, tmax, c, w, rng, stats, emitted);
    FreePath out;
    const EventRule rule = cfg.rule;
    const bool weighted = rule != EventRule::Analog;
    // Weight factors of homogeneous cells passed in closed form, kept in double
    // until the weight is next used (many cells with nearly equal factors would
    // bias a float product).
    double pend[3] = {1.0, 1.0, 1.0};
    bool pending = false;
    auto flush = [&] {
        if (!pending) return;
        for (int k = 0; k < 3; ++k) w[k] = float(double(w[k]) * pend[k]), pend[k] = 1.0;
        pending = false;
    };
    auto collide = [&](float t, const Mix& mix, float mu_bar) {
        flush();
        // Emission before the event: the path reached t with weight w.
        if (emitted && !mix.control) *emitted += w * mix.emission() * (1.0f / mu_bar);
        // Coefficients relative to mu_bar (the event probabilities and weights
        // only need ratios; this keeps them finite at any density).
        const float inv = 1.0f / mu_bar;
        const RGB m_t = mix.mu_t() * inv, m_s = mix.mu_s() * inv;
        const RGB m_a = m_t - m_s;
        const RGB m_n = RGB(1.0f) - m_t;
        const float pa = event_measure(rule, m_a, w, c), ps = event_measure(rule, m_s, w, c),
                    pn = event_measure(rule, m_n, w, c);
        const float sum = pa + ps + pn;
        if (!(sum > 0.0f)) {  // nothing can happen here (e.g. zero weights): pass through
            ++stats.null_collisions;
            return true;
        }
        const float u = rng.uniform() * sum;
        if (u < pn) {
            ++stats.null_collisions;
            if (weighted) {
                w = w * (m_n * (sum / pn));  // 1 / P_n = sum / pn
                if (!note_weight(w, stats)) {
                    out.type = FreePath::Absorb;
                    out.t = t;
                    return false;
                }
            }
            return true;
        }
        ++stats.real_collisions;
        out.t = t;
        if (u < pn + pa) {
            out.type = FreePath::Absorb;
            if (weighted) {
                w = w * (m_a * (sum / pa));
                note_weight(w, stats);
            }
            return false;
        }
        out.type = FreePath::Scatter;
        // Which volume scatters (overlapping volumes may differ in phase function).
        const int n = mix.size();
        int pick = 0;
        float q = 1.0f;
        if (n > 1) {
            float total = 0.0f;
            for (int i = 0; i < n; ++i) total += event_measure(rule, mix.mu_s_of(i), w, c);
            float v = rng.uniform() * total;
            pick = n - 1;
            for (int i = 0; i < n; ++i) {
                const float m = event_measure(rule, mix.mu_s_of(i), w, c);
                if (v < m) {
                    pick = i;
                    break;
                }
                v -= m;
            }
            const float mp = event_measure(rule, mix.mu_s_of(pick), w, c);
            q = total > 0.0f ? mp / total : 1.0f;
        }
        out.volume = mix.e[pick].index;
        if (weighted) {
            w = w * (mix.mu_s_of(pick) * inv * (sum / (ps * q)));
            note_weight(w, stats);
        }
        return false;
    };
    // A homogeneous stretch of length len (below float resolution, see track), in closed form.
    RGB* cell_emitted = emitted;  // (spectral MIS weighs what a stretch emits: see below)
    auto cell = [&](float t, const CellMedium& m, double len) {
        const RGB mu_t = m.mu_t(), mu_s = m.mu_s();
        const int n = m.size();
        if (c >= 0) {
            // Channel c stands for all (grey media, or the only channel with weight):
            // analog free-flight sampling, weights untouched.
            const double rate = std::max(mu_t[c], 0.0f);
            if (cell_emitted) *cell_emitted += w * m.emission() * float(expected_length(rate, len));
            const double x = sample_exp_d(rng, rate);
            if (!(x < len)) return true;
            ++stats.real_collisions;
            out.t = t;
            const float ms = std::min(std::max(mu_s[c], 0.0f), mu_t[c]);
            if (rng.uniform() * mu_t[c] >= ms) {
                out.type = FreePath::Absorb;
                return false;
            }
            out.type = FreePath::Scatter;
            float total = 0.0f;
            for (int i = 0; i < n; ++i) total += std::max(m.mu_s_of(i)[c], 0.0f);
            float v = rng.uniform() * total;
            out.volume = m.index(n - 1);
            for (int i = 0; i < n; ++i) {
                v -= std::max(m.mu_s_of(i)[c], 0.0f);
                if (v < 0.0f) {
                    out.volume = m.index(i);
                    break;
                }
            }
            return false;
        }
        // All channels: the distance from a mixture of the channels' exponentials,
        // q_k ~ |w_k| (one-sample MIS, balance heuristic), so weights stay bounded
        // and a channel without extinction passes with probability >= q_k.
        double we[3], q[3], wsum = 0.0, mt[3];  // the weight now, q ~ |weight|
        for (int k = 0; k < 3; ++k) {
            we[k] = double(w[k]) * pend[k];
            wsum += (q[k] = std::abs(we[k]));
            mt[k] = std::max(double(mu_t[k]), 0.0);
        }
        if (!(wsum > 0.0)) return true;  // no weight left: nothing to estimate
        if (cell_emitted) {
            const RGB E = m.emission();
            for (int k = 0; k < 3; ++k) (*cell_emitted)[k] += float(we[k] * E[k] * expected_length(mt[k], len));
        }
        for (int k = 0; k < 3; ++k) q[k] /= wsum;
        const double uc = double(rng.uniform());
        const int j = uc < q[0] ? 0 : (uc < q[0] + q[1] || q[2] == 0.0 ? 1 : 2);
        const double x = sample_exp_d(rng, mt[j]);
        if (!(x < len)) {
            double tr[3], pass = 0.0, mx = 0.0;
            for (int k = 0; k < 3; ++k) pass += q[k] * (tr[k] = std::exp(-mt[k] * len));
            for (int k = 0; k < 3; ++k) {
                pend[k] *= tr[k] / pass;
                mx = std::max(mx, std::abs(we[k] * tr[k] / pass));
            }
            pending = true;
            if (!(mx <= kDivergedWeight)) {
                flush();
                note_weight(w, stats);  // counts it and zeroes the weight
                out.type = FreePath::Absorb;
                out.t = t;
                return false;
            }
            return true;
        }
        flush();
        ++stats.real_collisions;
        out.t = t;
        double tr[3], pdf = 0.0, A = 0.0, S = 0.0;
        for (int k = 0; k < 3; ++k) {
            tr[k] = std::exp(-mt[k] * x);
            pdf += q[k] * mt[k] * tr[k];
            A += q[k] * tr[k] * std::max(double(mu_t[k]) - mu_s[k], 0.0);
            S += q[k] * tr[k] * std::max(double(mu_s[k]), 0.0);
        }
        if (!(A + S > 0.0) || !(pdf > 0.0)) {
            out.type = FreePath::Absorb;
            w = RGB(0.0f);
            return false;
        }
        if (double(rng.uniform()) * (A + S) < A) {
            out.type = FreePath::Absorb;
            for (int k = 0; k < 3; ++k)
                w[k] = float(double(w[k]) * tr[k] * std::max(double(mu_t[k]) - mu_s[k], 0.0) / (pdf * (A / (A + S))));
            note_weight(w, stats);
            return false;
        }
        out.type = FreePath::Scatter;
        // The scattering volume, chosen by its share of the weighted scattering.
        auto measure = [&](int i) {
            const RGB s = m.mu_s_of(i);
            double r = 0.0;
            for (int k = 0; k < 3; ++k) r += q[k] * tr[k] * std::max(double(s[k]), 0.0);
            return r;
        };
        int pick = n - 1;
        double total = 0.0;
        for (int i = 0; i < n; ++i) total += measure(i);
        double v = double(rng.uniform()) * total;
        for (int i = 0; i < n; ++i) {
            const double mi = measure(i);
            if (v < mi) {
                pick = i;
                break;
            }
            v -= mi;
        }
        const double qv = total > 0.0 ? measure(pick) / total : 1.0;
        out.volume = m.index(pick);
        const RGB sp = m.mu_s_of(pick);
        for (int k = 0; k < 3; ++k)
            w[k] = float(double(w[k]) * tr[k] * std::max(double(sp[k]), 0.0) / (pdf * (S / (A + S)) * qv));
        note_weight(w, stats);
        return false;
    };
    if (rule == EventRule::Mis && c < 0 && cfg.control == ControlMode::None) {
        // Spectral MIS (spectral_mis.h): track with the hero's majorant and events; every
        // channel's weight is the balance heuristic over the channels' techniques, applied
        // when the free path ends. A stretch in closed form (dense media) is sampled as the
        // weighted trackers do, its weights and emission times the path's factor so far.
        SpectralMis mis;
        ChannelDepth chan;
        if (!mis.start(w, rng)) return out;  // no weight: nothing to estimate
        const int j = mis.hero();
        auto collide_mis = [&](float t, const Mix& mix, float) {
            flush();
            const RGB d = chan.depth, rate = chan.rate;
            chan.depth = RGB(0.0f);
            if (emitted) *emitted += w * mis.emission_weight(d, rate) * mix.emission();
            const RGB mt = mix.mu_t(), ms = mix.mu_s();
            const SpectralMis::Measures m = SpectralMis::measures(rate, mt, ms);
            if (!(m.total[j] > 0.0f)) {  // nothing can happen here for the hero (no extinction, no majorant)
                ++stats.null_collisions;
                return true;
            }
            const float u = rng.uniform() * m.total[j];
            if (u < m.n[j]) {
                ++stats.null_collisions;
                mis.event(d, rate, rate - mt, m.total);
                return true;
            }
            ++stats.real_collisions;
            out.t = t;
            if (u < m.n[j] + m.a[j]) {
                out.type = FreePath::Absorb;
                mis.event(d, rate, mt - ms, m.total);
                return false;
            }
            out.type = FreePath::Scatter;
            int pick = mix.size() - 1;  // the scattering volume, by its share of the hero's mu_s
            float v = rng.uniform() * ms[j];
            for (int i = 0; i < mix.size(); ++i) {
                const float si = mix.mu_s_of(i)[j];
                if (v < si) {
                    pick = i;
                    break;
                }
                v -= si;
            }
            out.volume = mix.e[pick].index;
            mis.event(d, rate, mix.mu_s_of(pick), m.total);  // P(volume i) = |mu_s,i| / total, per technique
            return false;
        };
        auto cell_mis = [&](float t, const CellMedium& m, double len) {
            RGB e(0.0f);
            cell_emitted = emitted ? &e : nullptr;
            const bool go_on = cell(t, m, len);
            cell_emitted = emitted;
            if (emitted) *emitted += e * mis.factor();
            return go_on;
        };
        track<true>(vols, ray, tmin, tmax, j, ControlMode::None, cfg.majorant_scale, rng, stats, collide_mis,
                    [](const RGB&) { return true; }, cell_mis, emitted != nullptr, 0.0f, &chan);
        flush();
        if (out.type == FreePath::Escape) mis.pass(chan.depth);
        w = w * mis.factor();
        if (!note_weight(w, stats) && out.type == FreePath::Scatter) out.type = FreePath::Absorb;
        return out;
    }
    track(vols, ray, tmin, tmax, c, cfg.control, cfg.majorant_scale, rng, stats, collide,
          [](const RGB&) { return true; }, cell, emitted != nullptr, 0.0f, nullptr, /*thin=*/true);
    flush();
    return out;
}

// ------------------------------------------------------------------ transmittance

namespace {

// A transmittance estimate per channel. Once a homogeneous float cell was
// passed in closed form (see track), factors are collected in double until
// roulette needs the value or the ray ends: a ray may pass thousands of such
// cells with nearly equal factors, and rounding each product to float would
// bias it systematically. Elsewhere the hot loop stays in float.
struct Estimate3 {
    float v[3] = {1.0f, 1.0f, 1.0f};
    double pend[3] = {1.0, 1.0, 1.0};
    bool pending = false;
    void merge() {
        if (!pending) return;
        for (int k = 0; k < 3; ++k) v[k] = float(double(v[k]) * pend[k]), pend[k] = 1.0;
        pending = false;
    }
    float max_abs() const { return std::max(std::abs(v[0]), std::max(std::abs(v[1]), std::abs(v[2]))); }
    void zero() {
        v[0] = v[1] = v[2] = 0.0f;
        pend[0] = pend[1] = pend[2] = 1.0;
        pending = false;
    }
    RGB rgb() {
        merge();
        return RGB(v[0], v[1], v[2]);
    }
};

// Unbiased Russian roulette once the estimate is small: survive with 1/2.
inline bool roulette(Estimate3& T, int c, Rng& rng, Stats& stats) {
    float m;
    if (T.pending) {  // judged on the estimate with its pending factors
        double d = 0.0;
        for (int k = 0; k < 3; ++k)
            if (c < 0 || k == c) d = std::max(d, std::abs(double(T.v[k]) * T.pend[k]));
        m = float(d);
        if (m >= kShadowRouletteBelow && m <= kDivergedWeight) return true;
        T.merge();
    }
    m = c >= 0 ? std::abs(T.v[c]) : T.max_abs();
    if (!(m <= kDivergedWeight)) {  // non-bounding majorants: ratio weights may grow
        ++stats.diverged;
        T.zero();
        return false;
    }
    if (m <= 0.0f) return false;
    if (m < kShadowRouletteBelow) {
        if (rng.uniform() < 0.5f) {
            T.zero();
            return false;
        }
        for (float& x : T.v) x *= 2.0f;
    }
    return true;
}

RGB march_transmittance(const std::vector<Volume>& vols, float step, const Ray& ray, float tmin, float tmax,
                        Rng& rng, Stats& stats) {
    const float jitter = rng.uniform();
    RGB tau(0.0f);
    Segment seg;
    SegmentStream stream(vols, ray, tmin, tmax);
    while (stream.next(seg, stats)) {
        const int n = seg.size();
        double h = kInf;
        for (int i = 0; i < n; ++i) h = std::min(h, double(step) * seg.part[i].vol->voxel_length);
        const double t0 = seg.t0, len = double(seg.t1) - t0;
        const int64_t steps = std::max<int64_t>(1, int64_t(std::ceil(len / h)));  // see march_free_path
        for (int64_t k = 0; k < steps; ++k) {
            const double a = t0 + double(k) * h, b = std::min(a + h, double(seg.t1));
            const float tm = float(a + double(jitter) * (b - a));
            for (int i = 0; i < n; ++i) {
                const Volume& v = *seg.part[i].vol;
                const VolumeReader& rd = *seg.part[i].rd;
                RGB mt, ms;
                read_coefficients(v, rd, seg.part[i].ray->at(tm), mt, ms, stats);
                tau += mt * float(b - a);
            }
        }
    }
    return exp_neg(tau);
}

}  // namespace

namespace {

RGB transmittance_all(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                      const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats) {
    if (est == ShadowEstimator::RayMarching) return march_transmittance(vols, step, ray, tmin, tmax, rng, stats);
    if (est == ShadowEstimator::UnbiasedRayMarching) return unbiased_march_transmittance(vols, ray, tmin, tmax, c, rng, stats);
    if (est == ShadowEstimator::Telescoping) return telescoping_transmittance(vols, ray, tmin, tmax, c, rng, stats);
    Estimate3 T;
    auto no_segment_hook = [](const RGB&) { return true; };
    // Ratio tracking's weight at a tentative collision (also on the residual).
    auto ratio_step = [&](float, const Mix& mix, float mu_bar) {
        ++stats.null_collisions;
        const RGB mu_t = mix.mu_t();
        const float inv = 1.0f / mu_bar;
        if (T.pending) {  // inside a run of float cells: stay in double
            for (int k = 0; k < 3; ++k) T.pend[k] *= 1.0 - double(mu_t[k]) * inv;
        } else {
            for (int k = 0; k < 3; ++k) T.v[k] *= 1.0f - mu_t[k] * inv;
        }
        return roulette(T, c, rng, stats);
    };
    // A homogeneous stretch (see track): ratio tracking's expected product over
    // its Poisson number of tentative collisions is exp(-mu_t len), exactly.
    auto ratio_cell = [&](float, const CellMedium& m, double len) {
        const RGB mu_t = m.mu_t();
        for (int k = 0; k < 3; ++k) T.pend[k] *= std::exp(-std::max(double(mu_t[k]), 0.0) * len);
        T.pending = true;
        return roulette(T, c, rng, stats);
    };
    switch (est) {
        case ShadowEstimator::TrackLength: {
            // Delta tracking to the light; T = 0 at a real collision. Tracking all
            // channels at once, a collision is real for all of them with the
            // smallest channel's probability; the others keep the weight
            // (mu_bar - mu_t) / (mu_bar (1 - p)) <= 1, so each stays unbiased
            // (with p = 0, e.g. a channel without extinction, that is ratio tracking).
            auto collide = [&](float, const Mix& mix, float mu_bar) {
                const RGB mu_t = mix.mu_t();
                const float p_real = std::min(std::max(c >= 0 ? mu_t[c] : mu_t.min(), 0.0f) / mu_bar, 1.0f);
                if (rng.uniform() < p_real) {
                    ++stats.real_collisions;
                    T.zero();
                    return false;
                }
                ++stats.null_collisions;
                if (c < 0) {
                    const float inv = 1.0f / mu_bar, k = 1.0f / (1.0f - p_real);
                    if (T.pending) {  // inside a run of float cells: stay in double
                        for (int j = 0; j < 3; ++j) T.pend[j] *= (1.0 - double(mu_t[j]) * inv) * k;
                    } else {
                        for (int j = 0; j < 3; ++j) T.v[j] *= (1.0f - mu_t[j] * inv) * k;
                    }
                    return roulette(T, c, rng, stats);
                }
                return true;
            };
            // Homogeneous stretch: real with the smallest channel's rate r, else
            // each channel keeps its expected weight exp(-(mu_t - r) len).
            auto cell = [&](float, const CellMedium& m, double len) {
                const RGB mu_t = m.mu_t();
                const double rate = std::max(double(c >= 0 ? mu_t[c] : mu_t.min()), 0.0);
                if (sample_exp_d(rng, rate) < len) {
                    ++stats.real_collisions;
                    T.zero();
                    return false;
                }
                if (c < 0) {
                    for (int k = 0; k < 3; ++k) T.pend[k] *= std::exp(-(std::max(double(mu_t[k]), 0.0) - rate) * len);
                    T.pending = true;
                    return roulette(T, c, rng, stats);
                }
                return true;
            };
            track(vols, ray, tmin, tmax, c, ControlMode::None, majorant_scale, rng, stats, collide, no_segment_hook,
                  cell);
            return T.rgb();
        }
        case ShadowEstimator::Ratio:
            track(vols, ray, tmin, tmax, c, ControlMode::None, majorant_scale, rng, stats, ratio_step,
                  no_segment_hook, ratio_cell);
            return T.rgb();
        case ShadowEstimator::ResidualRatio:
            // Control in closed form per segment, ratio tracking of the residual.
            track(vols, ray, tmin, tmax, c, ControlMode::ClosedForm, majorant_scale, rng, stats, ratio_step,
                  [&](const RGB& tau) {
                      // The closed form is exact; roulette once it made the estimate small
                      // (as ratio tracking does), so that a ray stops in a dense core
                      // instead of tracking the residual to the far side for a weight of
                      // e^-20. track hands over the control at least every kFlushDepth.
                      T.merge();
                      for (int k = 0; k < 3; ++k) T.v[k] *= std::exp(-tau[k]);
                      return roulette(T, c, rng, stats);
                  },
                  ratio_cell);
            return T.rgb();
        default: break;
    }
    return T.rgb();
}

}  // namespace

RGB transmittance(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                  const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats) {
    ++stats.shadow_rays;
    const uint64_t lookups0 = stats.lookups;
    RGB T = transmittance_all(vols, est, majorant_scale, step, ray, tmin, tmax, c, rng, stats);
    stats.shadow_lookups += stats.lookups - lookups0;
    // Tracking one channel, the others were stepped with its majorant and mean
    // nothing: the tracked channel stands for all (grey) or is the only one used.
    return c >= 0 ? RGB(T[c]) : T;
}

// ------------------------------------------------------------------ reservoir segments

SegmentSample sample_segment(const std::vector<Volume>& vols, float majorant_scale, const Ray& ray, float tmin,
                             float tmax, int c, RGB& w, Rng& rng, Stats& stats, RGB* emitted) {
    SegmentSample out;
    Estimate3 T;
    double total = 0.0;  // sum of the candidates' measures s_i
    double chosen_s = 0.0;
    RGB chosen(0.0f);
    // The measure of a candidate: its contribution at the path's weight (channel c, or all).
    auto measure = [&](const RGB& v) {
        if (c >= 0) return std::abs(double(w[c]) * double(v[c]));
        return std::abs(double(w[0]) * v[0]) + std::abs(double(w[1]) * v[1]) + std::abs(double(w[2]) * v[2]);
    };
    // Offers a candidate of weight v; if it is kept, place(t) sets its point and returns the
    // weight there (a point candidate: v itself).
    auto offer = [&](const RGB& v, int volume, auto&& place) {
        const double s = measure(v);
        if (!(s > 0.0)) return;
        total += s;
        if (double(rng.uniform()) * total < s) chosen_s = s, out.volume = volume, chosen = place(out.t);
    };
    auto collide = [&](float t, const Mix& mix, float mu_bar) {
        ++stats.null_collisions;
        const float inv = 1.0f / mu_bar;
        const RGB Tv = T.rgb();
        if (emitted) *emitted += w * Tv * mix.emission() * inv;
        // Each overlapping volume is a candidate of its own (its own phase function).
        for (int i = 0; i < mix.size(); ++i) {
            const RGB v = Tv * mix.mu_s_of(i) * inv;
            offer(v, mix.e[i].index, [&](float& at) { return at = t, v; });
        }
        const RGB mu_t = mix.mu_t();
        for (int k = 0; k < 3; ++k) T.v[k] *= 1.0f - mu_t[k] * inv;
        return roulette(T, c, rng, stats);
    };
    // The integral over [0, len) of exp(-r s), and exp(-r len), per channel.
    auto decay = [](const RGB& mu, double len, RGB& f, RGB& d) {
        for (int k = 0; k < 3; ++k) {
            const double r = std::max(double(mu[k]), 0.0);
            f[k] = float(expected_length(r, len));
            d[k] = float(std::exp(-r * len));
        }
    };
    // A homogeneous stretch of the residual (see track): its candidates' expected weight in
    // closed form, as one candidate at its start (every point of it reads the same).
    auto cell = [&](float t, const CellMedium& m, double len) {
        RGB f, d;
        decay(m.mu_t(), len, f, d);
        const RGB Tv = T.rgb();
        if (emitted) *emitted += w * Tv * m.emission() * f;
        for (int i = 0; i < m.size(); ++i) {
            const RGB v = Tv * m.mu_s_of(i) * f;
            offer(v, m.index(i), [&](float& at) { return at = t, v; });
        }
        for (int k = 0; k < 3; ++k) T.v[k] *= d[k];
        return roulette(T, c, rng, stats);
    };
    // A piece [a, b) of the control (extinction mu_c; each volume's scattering in parts): per
    // volume one candidate, the integral of T mu_s over the piece; kept, its point is drawn
    // with density p(t) ~ exp(-r (t - a)) (r: the tracked channel's rate, or the channels'
    // mean) and its weight is T(t) mu_s / p(t). The transmittance itself is exact there.
    auto piece = [&](double a, double b, const RGB& mu_c, const ControlPart* parts, int n) {
        const double len = b - a;
        RGB f, d;
        decay(mu_c, len, f, d);
        const RGB Tv = T.rgb();
        const double r = std::max(double(c >= 0 ? mu_c[c] : (mu_c[0] + mu_c[1] + mu_c[2]) / 3.0f), 0.0);
        for (int i = 0; i < n; ++i) {
            const RGB mu_sc = parts[i].mu_s;
            offer(Tv * mu_sc * f, parts[i].index, [&](float& at) {
                const double u = double(rng.uniform());
                double s, p;
                if (r * len > 1e-6) {
                    const double mass = -std::expm1(-r * len);
                    s = -std::log1p(-u * mass) / r;
                    p = r * std::exp(-r * s) / mass;
                } else {
                    s = u * len, p = 1.0 / len;
                }
                s = std::min(std::max(s, 0.0), len);
                at = float(a + s);
                RGB v;
                for (int k = 0; k < 3; ++k)
                    v[k] = float(double(Tv[k]) * std::exp(-std::max(double(mu_c[k]), 0.0) * s) * double(mu_sc[k]) / p);
                return v;
            });
        }
        for (int k = 0; k < 3; ++k) T.v[k] *= d[k];
        return (c >= 0 ? std::abs(T.v[c]) : T.max_abs()) > 0.0f;
    };
    // At least kCandidates residual tentative collisions per mean chord of a volume where the
    // medium varies: in a thin medium the majorant alone would give a segment a candidate
    // only now and then, and W's relative variance falls as one over their number. Per
    // chord, not per voxel: a finer grid of the same medium needs no more (measured on the
    // benchmark's fog: 2 to 4 per chord are best; 0.25 per voxel, about 11 per chord there,
    // spent twice the lookups for 10 % less variance).
    constexpr float kCandidates = 4.0f;
    track(vols, ray, tmin, tmax, c, ControlMode::ClosedForm, majorant_scale, rng, stats, collide, piece, cell,
          emitted != nullptr, kCandidates);
    out.through = w * T.rgb();
    if (chosen_s > 0.0) {
        ++stats.real_collisions;
        w = w * (chosen * float(total / chosen_s));
        out.scattered = note_weight(w, stats);
    }
    return out;
}

}  // namespace nimbus
