// Free-path sampling and transmittance estimation: one tentative-collision loop
// (`track`) serves every method; methods differ only in how they choose event
// probabilities (EventRule) and which majorant they step with (plain, or
// control + residual for decomposition tracking). See shared/docs/methods.md.
#pragma once
#include <vector>
#include "octree.h"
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
    VolumeRay() = default;
    VolumeRay(const Volume& v, const Ray& r) : o(v.world_to_array.point(r.o)), d(v.world_to_array.vector(r.d)) {}
    Vec3 at(float t) const { return o + d * t; }
};

// ------------------------------------------------------------------ segments

constexpr int kMaxOverlap = 16;  // volumes overlapping at one point

// The volumes present along one piece of a ray, with their density bounds there.
struct Segment {
    float t0, t1;
    int n = 0;
    struct Part {
        const Volume* vol;
        int index;
        const VolumeRay* ray;
        DensityBounds b;
    } part[kMaxOverlap];
};

// Merges the octree walkers of every volume the ray meets into one front-to-back
// stream of segments (overlapping volumes add their coefficients).
class SegmentStream {
public:
    // Emitters take part only if `emitters` (free paths collect emission, shadow rays do not).
    SegmentStream(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, bool emitters = false);
    bool next(Segment& seg, Stats& stats);

private:
    struct Track {
        const Volume* vol;
        int index;
        VolumeRay ray;
        OctreeWalker walker;
        float s0, s1;
        DensityBounds b;
        bool alive;
    };
    std::vector<Track> tracks_;
    float t_;
};

// Per-channel reduction of a scalar quantity: one channel c, or the max (c < 0).
inline float reduce_max(const RGB& v, int c) { return c >= 0 ? v[c] : v.max(); }

// Coefficients at a tentative collision: each part's density share x_i
// (density, residual density or control density), so that
// mu_t = sum sigma_t,i x_i and mu_s = sum sigma_s,i x_i.
struct Mix {
    int n = 0;
    bool control = false;  // a control collision (no lookups; emission is collected at the others)
    const Volume* vol[kMaxOverlap];
    int index[kMaxOverlap];
    float x[kMaxOverlap];
    RGB ct[kMaxOverlap], cs[kMaxOverlap];  // coefficients at the point, for volumes with a colour grid
    RGB sig_t(int i) const { return vol[i]->colored() ? ct[i] : vol[i]->coeff.sigma_t; }
    RGB sig_s(int i) const { return vol[i]->colored() ? cs[i] : vol[i]->coeff.sigma_s; }
    RGB mu_t() const {
        RGB r(0.0f);
        for (int i = 0; i < n; ++i) r += sig_t(i) * x[i];
        return r;
    }
    RGB mu_s() const {
        RGB r(0.0f);
        for (int i = 0; i < n; ++i) r += sig_s(i) * x[i];
        return r;
    }
    RGB mu_s_of(int i) const { return sig_s(i) * x[i]; }
    // Reads part i at pa: its coefficients there if they vary, and returns the density.
    float read(int i, Vec3 pa) {
        if (vol[i]->colored()) vol[i]->colour_at(pa, ct[i], cs[i]);
        return vol[i]->density(pa);
    }
    RGB em[kMaxOverlap];  // emitters' emission at the point
    RGB emission() const {
        RGB r(0.0f);
        for (int i = 0; i < n; ++i)
            if (vol[i]->emits()) r += em[i];
        return r;
    }
};

enum class ControlMode {
    None,        // step with mu_bar >= mu_t (delta, ratio, spectral, ...)
    Tracked,     // decomposition: control collisions sampled in closed form, residual tracked
    ClosedForm,  // residual ratio tracking: exp(-mu_c * length) per segment, residual tracked
};

inline float sample_exp(Rng& rng, float rate) { return -std::log(1.0f - rng.uniform()) / rate; }

// The loop shared by every estimator. Walks the segments, draws exponential
// tentative collisions with each segment's majorant(s) (restarting at segment
// borders, which is exact because the exponential is memoryless), evaluates the
// coefficients there and calls collide(t, mix, mu_bar). With a control,
// control collisions need no lookup, and parts whose bounds are equal (constant
// density) are never looked up either. With `emitters`, emitting parts raise the
// residual majorant to their rate and are read at residual collisions (their
// value is the mask or temperature; they add no extinction). Returns false if a
// callback stopped it.
template <class Collide, class OnSegment>
bool track(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c, ControlMode cm,
           float majorant_scale, Rng& rng, Stats& stats, Collide&& collide, OnSegment&& on_segment,
           bool emitters = false) {
    SegmentStream stream(vols, ray, tmin, tmax, emitters);
    Segment seg;
    Mix control, residual;
    control.control = true;
    while (stream.next(seg, stats)) {
        const bool use_control = cm != ControlMode::None;
        RGB bound(0.0f), ctl(0.0f);
        float emit_rate = 0.0f;
        control.n = residual.n = seg.n;
        for (int i = 0; i < seg.n; ++i) {
            const Segment::Part& p = seg.part[i];
            control.vol[i] = residual.vol[i] = p.vol;
            control.index[i] = residual.index[i] = p.index;
            // Defined coefficients for colour-grid parts at control collisions (x = 0 there).
            control.ct[i] = p.vol->coeff.sigma_t;
            control.cs[i] = p.vol->coeff.sigma_s;
            if (p.vol->emits()) {
                emit_rate = std::max(emit_rate, p.vol->emitter.rate);
                control.x[i] = residual.x[i] = 0.0f;  // emitters add no extinction
                control.em[i] = RGB(0.0f);
                continue;
            }
            // A control needs coefficients known without lookups: none where a colour grid varies them.
            const float base = use_control && !p.vol->colored() ? p.b.dmin : 0.0f;
            bound += p.vol->coeff.sigma_t * (p.b.dmax - base);
            ctl += p.vol->coeff.sigma_t * base;
            control.x[i] = base;
        }
        const float mu_r = std::max(majorant_scale * reduce_max(bound, c), emit_rate);
        float mu_c = 0.0f;
        if (cm == ControlMode::Tracked) mu_c = reduce_max(ctl, c);
        if (cm == ControlMode::ClosedForm && !on_segment(seg.t1 - seg.t0, ctl)) return false;

        float tr = mu_r > 0.0f ? seg.t0 + sample_exp(rng, mu_r) : kInf;
        float tc = mu_c > 0.0f ? seg.t0 + sample_exp(rng, mu_c) : kInf;
        for (;;) {
            if (tr <= tc) {
                if (!(tr < seg.t1)) break;
                for (int i = 0; i < seg.n; ++i) {
                    const Segment::Part& p = seg.part[i];
                    const float base = use_control && !p.vol->emits() && !p.vol->colored() ? p.b.dmin : 0.0f;
                    if (p.b.dmax > p.b.dmin || p.vol->colored()) {
                        const Vec3 pa = p.ray->at(tr);
                        if (p.vol->emits()) residual.em[i] = p.vol->emission(pa);
                        else residual.x[i] = residual.read(i, pa) - base;
                        ++stats.lookups;
                    } else {  // constant here: no lookup needed
                        if (p.vol->emits()) residual.em[i] = p.vol->emitter.at(p.b.dmax);
                        else residual.x[i] = p.b.dmax - base;
                    }
                }
                if (!collide(tr, residual, mu_r)) return false;
                tr += sample_exp(rng, mu_r);
            } else {
                if (!(tc < seg.t1)) break;
                if (!collide(tc, control, mu_c)) return false;
                tc += sample_exp(rng, mu_c);
            }
        }
    }
    return true;
}

// ------------------------------------------------------------------ free paths

enum class EventRule {
    Analog,   // delta tracking: P = mu/mu_bar on the tracked channel, weights untouched
    Max,      // spectral tracking, P ~ max over channels |mu|
    Average,  // spectral tracking, P ~ average |mu|
    History,  // spectral tracking, P ~ average |w mu| (also weighted delta tracking)
};

struct FreePathConfig {
    EventRule rule = EventRule::Analog;
    ControlMode control = ControlMode::None;  // None or Tracked
    float majorant_scale = 1.0f;
    bool ray_marching = false;
    float step = 1.0f;  // ray marching step in voxels
};

struct FreePath {
    enum Type { Escape, Absorb, Scatter } type = Escape;
    float t = kInf;
    int volume = -1;  // the volume whose phase function scatters
};

// Samples the next real collision along the ray and updates the path weight w
// (per channel). c >= 0 tracks channel c (its weight carries the others: grey
// media, or one channel per path); c < 0 tracks all channels at once.
// If `emitted` is given, emission along the way is added to it, weighted by the
// path weight (collision estimator: w * L_e / mu_bar at every residual tentative collision).
FreePath sample_free_path(const std::vector<Volume>& vols, const FreePathConfig& cfg, const Ray& ray, float tmin,
                          float tmax, int c, RGB& w, Rng& rng, Stats& stats, RGB* emitted = nullptr);

// ------------------------------------------------------------------ transmittance

enum class ShadowEstimator { TrackLength, Ratio, ResidualRatio, RayMarching };

// Transmittance estimate over [tmin, tmax) per channel (only channel c if c >= 0).
RGB transmittance(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                  const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats);

}  // namespace nimbus
