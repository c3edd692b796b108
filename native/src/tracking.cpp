#include "tracking.h"

namespace nimbus {

// ------------------------------------------------------------------ segment stream

SegmentStream::SegmentStream(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, bool emitters)
    : t_(tmin) {
    tracks_.reserve(vols.size());
    for (size_t i = 0; i < vols.size(); ++i) {
        const Volume& v = vols[i];
        if (v.emits() && !emitters) continue;
        VolumeRay r(v, ray);
        tracks_.push_back(Track{&v, int(i), r, OctreeWalker(v.octree, r.o, r.d, tmin, tmax), 0, 0, {}, true});
    }
}

bool SegmentStream::next(Segment& seg, Stats& stats) {
    for (;;) {
        // Fetch a current segment for every track that needs one.
        float start = kInf;
        for (Track& tr : tracks_) {
            while (tr.alive && tr.s1 <= t_) tr.alive = tr.walker.next(tr.s0, tr.s1, tr.b, stats);
            if (tr.alive) start = std::min(start, std::max(tr.s0, t_));
        }
        if (start == kInf) return false;
        float end = kInf;
        seg.n = 0;
        for (Track& tr : tracks_) {
            if (!tr.alive) continue;
            if (tr.s0 > start) {
                end = std::min(end, tr.s0);
                continue;
            }
            end = std::min(end, tr.s1);
            if (tr.b.dmax > 0.0f && seg.n < kMaxOverlap) {
                seg.part[seg.n++] = Segment::Part{tr.vol, tr.index, &tr.ray, tr.b};
            }
        }
        seg.t0 = start;
        seg.t1 = end;
        t_ = end;
        if (seg.n > 0 && end > start) return true;  // empty pieces are skipped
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
    float tau = 0.0f;
    FreePath out;
    Segment seg;
    SegmentStream stream(vols, ray, tmin, tmax, emitted != nullptr);
    Mix mix;
    while (stream.next(seg, stats)) {
        float h = kInf;
        for (int i = 0; i < seg.n; ++i) h = std::min(h, cfg.step * seg.part[i].vol->voxel_length);
        mix.n = seg.n;
        for (float a = seg.t0; a < seg.t1; a += h) {
            const float b = std::min(a + h, seg.t1);
            const float tm = a + jitter * (b - a);
            for (int i = 0; i < seg.n; ++i) {
                mix.vol[i] = seg.part[i].vol;
                mix.index[i] = seg.part[i].index;
                const Volume& v = *seg.part[i].vol;
                const Vec3 pa = seg.part[i].ray->at(tm);
                mix.x[i] = v.emits() ? 0.0f : mix.read(i, pa);
                if (v.emits()) mix.em[i] = v.emission(pa);
                ++stats.lookups;
            }
            const RGB mu_t = mix.mu_t();
            const float mu = mu_t[c < 0 ? 0 : c];
            const bool hit = tau + mu * (b - a) >= target && mu > 0.0f;
            if (emitted) *emitted += w * mix.emission() * ((hit ? a + (target - tau) / mu : b) - a);
            if (hit) {
                out.t = a + (target - tau) / mu;
                ++stats.real_collisions;
                const RGB mu_s = mix.mu_s();
                const float ms = mu_s[c < 0 ? 0 : c];
                if (rng.uniform() * mu >= ms) {
                    out.type = FreePath::Absorb;
                    return out;
                }
                out.type = FreePath::Scatter;
                float u = rng.uniform() * ms;
                out.volume = mix.index[mix.n - 1];
                for (int i = 0; i < mix.n; ++i) {
                    u -= mix.mu_s_of(i)[c < 0 ? 0 : c];
                    if (u < 0.0f) {
                        out.volume = mix.index[i];
                        break;
                    }
                }
                return out;
            }
            tau += mu * (b - a);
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
    track(vols, ray, tmin, tmax, c, cfg.control, cfg.majorant_scale, rng, stats,
          [&](float t, const Mix& mix, float mu_bar) {
              // Emission before the event: the path reached t with weight w.
              if (emitted && !mix.control) *emitted += w * mix.emission() * (1.0f / mu_bar);
              const RGB mu_t = mix.mu_t(), mu_s = mix.mu_s();
              const RGB mu_a = mu_t - mu_s;
              const RGB mu_n = RGB(mu_bar) - mu_t;
              const float pa = event_measure(rule, mu_a, w, c), ps = event_measure(rule, mu_s, w, c),
                          pn = event_measure(rule, mu_n, w, c);
              const float sum = pa + ps + pn;
              if (!(sum > 0.0f)) {  // nothing can happen here (e.g. zero weights): pass through
                  ++stats.null_collisions;
                  return true;
              }
              const float u = rng.uniform() * sum;
              const bool weighted = rule != EventRule::Analog;
              if (u < pn) {
                  ++stats.null_collisions;
                  if (weighted) {
                      const float k = sum / (mu_bar * pn);  // 1 / (mu_bar * P_n)
                      w = w * (mu_n * k);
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
                      w = w * (mu_a * (sum / (mu_bar * pa)));
                      note_weight(w, stats);
                  }
                  return false;
              }
              out.type = FreePath::Scatter;
              // Which volume scatters (overlapping volumes may differ in phase function).
              int pick = 0;
              float q = 1.0f;
              if (mix.n > 1) {
                  float m[kMaxOverlap], total = 0.0f;
                  for (int i = 0; i < mix.n; ++i) total += (m[i] = event_measure(rule, mix.mu_s_of(i), w, c));
                  float v = rng.uniform() * total;
                  pick = mix.n - 1;
                  for (int i = 0; i < mix.n; ++i) {
                      if (v < m[i]) {
                          pick = i;
                          break;
                      }
                      v -= m[i];
                  }
                  q = total > 0.0f ? m[pick] / total : 1.0f;
              }
              out.volume = mix.index[pick];
              if (weighted) {
                  w = w * (mix.mu_s_of(pick) * (sum / (mu_bar * ps * q)));
                  note_weight(w, stats);
              }
              return false;
          },
          [](float, const RGB&) { return true; }, emitted != nullptr);
    return out;
}

// ------------------------------------------------------------------ transmittance

namespace {

// Unbiased Russian roulette once the estimate is small: survive with 1/2.
inline bool roulette(RGB& T, int c, Rng& rng, Stats& stats) {
    const float m = c >= 0 ? std::abs(T[c]) : T.max_abs();
    if (!(m <= kDivergedWeight)) {  // non-bounding majorants: ratio weights may grow
        ++stats.diverged;
        T = RGB(0.0f);
        return false;
    }
    if (m <= 0.0f) return false;
    if (m < 0.1f) {
        if (rng.uniform() < 0.5f) {
            T = RGB(0.0f);
            return false;
        }
        T *= 2.0f;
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
        float h = kInf;
        for (int i = 0; i < seg.n; ++i) h = std::min(h, step * seg.part[i].vol->voxel_length);
        for (float a = seg.t0; a < seg.t1; a += h) {
            const float b = std::min(a + h, seg.t1);
            const float tm = a + jitter * (b - a);
            for (int i = 0; i < seg.n; ++i) {
                const Volume& v = *seg.part[i].vol;
                const Vec3 pa = seg.part[i].ray->at(tm);
                RGB st = v.coeff.sigma_t, ss;
                if (v.colored()) v.colour_at(pa, st, ss);
                tau += st * (v.density(pa) * (b - a));
                ++stats.lookups;
            }
        }
    }
    return RGB(std::exp(-tau[0]), std::exp(-tau[1]), std::exp(-tau[2]));
}

}  // namespace

namespace {

RGB transmittance_all(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                      const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats) {
    if (est == ShadowEstimator::RayMarching) return march_transmittance(vols, step, ray, tmin, tmax, rng, stats);
    RGB T(1.0f);
    auto no_segment_hook = [](float, const RGB&) { return true; };
    // Ratio tracking's weight at a tentative collision (also on the residual).
    auto ratio_step = [&](float, const Mix& mix, float mu_bar) {
        ++stats.null_collisions;
        T = T * ((RGB(mu_bar) - mix.mu_t()) * (1.0f / mu_bar));
        return roulette(T, c, rng, stats);
    };
    switch (est) {
        case ShadowEstimator::TrackLength:
            // Delta tracking to the light; T = 0 at a real collision. Tracking all
            // channels at once, a collision is real for all of them with the
            // smallest channel's probability; the others keep the weight
            // (mu_bar - mu_t) / (mu_bar (1 - p)) <= 1, so each stays unbiased.
            track(vols, ray, tmin, tmax, c, ControlMode::None, majorant_scale, rng, stats,
                  [&](float, const Mix& mix, float mu_bar) {
                      const RGB mu_t = mix.mu_t();
                      const float p_real = std::min(std::max(c >= 0 ? mu_t[c] : mu_t.min(), 0.0f) / mu_bar, 1.0f);
                      if (rng.uniform() < p_real) {
                          ++stats.real_collisions;
                          T = RGB(0.0f);
                          return false;
                      }
                      ++stats.null_collisions;
                      if (c < 0 && p_real > 0.0f) {
                          T = T * ((RGB(mu_bar) - mu_t) * (1.0f / (mu_bar * (1.0f - p_real))));
                          return roulette(T, c, rng, stats);
                      }
                      return true;
                  },
                  no_segment_hook);
            return T;
        case ShadowEstimator::Ratio:
            track(vols, ray, tmin, tmax, c, ControlMode::None, majorant_scale, rng, stats, ratio_step,
                  no_segment_hook);
            return T;
        case ShadowEstimator::ResidualRatio:
            // Control in closed form per segment, ratio tracking of the residual.
            track(vols, ray, tmin, tmax, c, ControlMode::ClosedForm, majorant_scale, rng, stats, ratio_step,
                  [&](float len, const RGB& mu_c) {
                      // Exact: no roulette here, it would only add variance to a closed form.
                      T = T * RGB(std::exp(-mu_c[0] * len), std::exp(-mu_c[1] * len), std::exp(-mu_c[2] * len));
                      // Non-bounding majorants make ratio weights signed: test |T|.
                      return (c >= 0 ? std::abs(T[c]) : T.max_abs()) > 0.0f;
                  });
            return T;
        default: break;
    }
    return T;
}

}  // namespace

RGB transmittance(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                  const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats) {
    ++stats.shadow_rays;
    RGB T = transmittance_all(vols, est, majorant_scale, step, ray, tmin, tmax, c, rng, stats);
    // Tracking one channel, the others were stepped with its majorant and mean
    // nothing: the tracked channel stands for all (grey) or is the only one used.
    return c >= 0 ? RGB(T[c]) : T;
}

}  // namespace nimbus
