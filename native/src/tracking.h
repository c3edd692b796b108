// Free-path sampling and transmittance estimation: one tentative-collision loop
// (`track`) serves every method; methods differ only in how they choose event
// probabilities (EventRule) and which majorant they step with (plain, or
// control + residual for decomposition tracking). See docs/methods.md.
#pragma once
#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <new>
#include <type_traits>
#include <vector>
#include "majorant.h"
#include "rng.h"
#include "spectral_mis.h"
#include "stats.h"
#include "volume.h"

namespace nimbus {

struct Ray {
    Vec3 o, d;  // d is unit length in world space; t is world distance
    // Volume objects are seen up to here (a camera ray's clip end); the world volume beyond,
    // as Cycles tracks it to the background.
    float clip = kInf;
};

// A ray expressed in one volume's index coordinates (t is still world distance).
struct VolumeRay {
    Vec3 o, d;
    double o_max = 0, inv_d_max = 0;  // max |o_i| and 1 / max |d_i| (see track's float resolution)
    VolumeRay() = default;
    VolumeRay(const Volume& v, const Ray& r) : o(v.world_to_index.point(r.o)), d(v.world_to_index.vector(r.d)) {
        o_max = std::max(std::abs(o.x), std::max(std::abs(o.y), std::abs(o.z)));
        const double dm = std::max(std::abs(d.x), std::max(std::abs(d.y), std::abs(d.z)));
        inv_d_max = dm > 0.0 ? 1.0 / dm : 0.0;
    }
    Vec3 at(float t) const { return o + d * t; }
};

// ------------------------------------------------------------------ segments

// A vector with room for N elements inline: no heap allocation in the common
// case, and it grows when more volumes overlap at one point (none is dropped).
// The inline room is raw storage, constructed only as elements are added: a tracker
// makes several of these per ray, and constructing all N each time (their RGBs are
// zeroed) was a measurable part of a render.
template <class T, int N>
class SmallVec {
    static_assert(std::is_trivially_destructible_v<T>, "SmallVec holds plain data");

public:
    SmallVec() = default;
    SmallVec(const SmallVec& o) { *this = o; }
    SmallVec& operator=(const SmallVec& o) {
        if (this != &o) {
            n_ = 0;
            reserve(o.n_);
            std::uninitialized_copy(o.data_, o.data_ + o.n_, data_);
            n_ = o.n_;
        }
        return *this;
    }
    int size() const { return n_; }
    void clear() { n_ = 0; }
    // New elements are value-initialized, as std::vector's.
    void resize(int n) {
        reserve(n);
        for (int i = n_; i < n; ++i) new (data_ + i) T();
        n_ = n;
    }
    void push_back(const T& v) {
        if (n_ == cap_) grow(n_ + 1);
        new (data_ + n_) T(v);
        ++n_;
    }
    T& operator[](int i) { return data_[i]; }
    const T& operator[](int i) const { return data_[i]; }

private:
    void reserve(int n) {
        if (n > cap_) grow(n);
    }
    void grow(int n) {
        const int cap = std::max(n, 2 * cap_);
        std::vector<T> h(static_cast<size_t>(cap));
        std::copy(data_, data_ + n_, h.begin());
        heap_.swap(h);
        data_ = heap_.data();
        cap_ = cap;
    }
    alignas(T) unsigned char local_[N * sizeof(T)];
    std::vector<T> heap_;
    T* data_ = reinterpret_cast<T*>(local_);
    int n_ = 0, cap_ = N;
};

#if defined(__GNUC__)
#define NIMBUS_INLINE __attribute__((always_inline))
#define NIMBUS_COLD __attribute__((noinline, cold))
#else
#define NIMBUS_INLINE
#define NIMBUS_COLD
#endif

constexpr int kInlineOverlap = 16;  // volumes overlapping at one point without a heap allocation
constexpr float kMaxRate = std::numeric_limits<float>::max();  // extinction beyond this (overflow) is opaque alike
constexpr float kFlushDepth = 1.0f;  // closed-form control optical depth collected before on_segment (see track)

// The volumes present along one piece of a ray, with their density bounds there.
struct Segment {
    float t0, t1;
    struct Part {
        const Volume* vol;
        int index;
        const VolumeRay* ray;
        const VolumeReader* rd;  // the ray's accessors into the volume's grids
        DensityBounds b;
    };
    SmallVec<Part, kInlineOverlap> part;
    int size() const { return part.size(); }
};

// Merges the majorant walkers of every volume the ray meets into one front-to-back
// stream of segments (overlapping volumes add their coefficients).
class SegmentStream {
public:
    // Emitters take part only if `emitters` (free paths collect emission, shadow rays do not).
    SegmentStream(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, bool emitters = false);
    ~SegmentStream();
    SegmentStream(const SegmentStream&) = delete;
    SegmentStream& operator=(const SegmentStream&) = delete;
    bool next(Segment& seg, Stats& stats);
    // One track that is not an emitter (nor cut by a mesh): its segments can be consumed
    // without a Segment.
    bool single() const {
        return n_ == 1 && !tracks_[0].vol->emits() && !tracks_[0].vol->boundary && !tracks_[0].vol->everywhere;
    }
    const Volume& single_volume() const { return *tracks_[0].vol; }
    int single_index() const { return tracks_[0].index; }
    // (single() only.) The next segment that quiet(t0, t1, bounds) does not consume: a
    // tracker skips the stretches without events in its predicate (no call per cell).
    template <class Quiet>
    NIMBUS_INLINE bool next_unquiet(Segment& seg, Stats& stats, Quiet&& quiet) {
        Track& tr = tracks_[0];
        bool got = false;
        if (tr.alive) {
            tr.walker.walk_cells([&](float a, float e, DensityBounds b) NIMBUS_INLINE {
                if (quiet(a, e, b)) return true;
                tr.s0 = a, tr.s1 = e, tr.b = b, got = true;
                return false;
            }, stats);
        }
        if (!got) {
            tr.alive = false;
            return false;
        }
        seg.part.clear();
        seg.part.push_back(Segment::Part{tr.vol, tr.index, &tr.ray, &tr.reader, tr.b});
        seg.t0 = tr.s0, seg.t1 = t_ = tr.s1;
        return true;
    }

private:
    struct Track {
        // (A constructor, not an aggregate: brace-initializing the aggregate zeroed all of
        // its kilobyte, readers included, once per ray.)
        Track(const Volume& v, int i, const VolumeRay& r, float tmin, float end)
            : vol(&v), index(i), ray(r), reader(v), walker(v.maj(), r.o, r.d, tmin, end) {}
        const Volume* vol;
        int index;
        VolumeRay ray;
        VolumeReader reader;
        MajorantWalker walker;
        float s0 = 0, s1 = 0;
        DensityBounds b;
        bool alive = true;
        // A mesh domain's stretches inside the mesh (the walker's cells are cut to them):
        // the current stretch, and the walker's current cell and whether it is used up.
        struct Stretch {
            float t0, t1;
        };
        SmallVec<Stretch, 4> inside;
        int stretch = 0;
        float c0 = 0, c1 = 0;
        DensityBounds cb;
        bool cell_used = true;
        bool next(Stats& stats);
    };
    // The tracks live in place (segments point into them): inline for a few volumes,
    // so that a ray costs no heap allocation, else in a heap block sized once.
    static constexpr int kInlineTracks = 4;
    alignas(Track) unsigned char local_[kInlineTracks * sizeof(Track)];
    std::unique_ptr<unsigned char[]> heap_;
    Track* tracks_ = nullptr;
    int n_ = 0;
    struct Range {
        Track *b, *e;
        Track* begin() const { return b; }
        Track* end() const { return e; }
    };
    Range tracks() { return {tracks_, tracks_ + n_}; }
    float t_;
    int casts_ = 0;  // mesh casts made by the constructor, counted at the first next()
};

// Per-channel reduction of a scalar quantity: one channel c, or the max (c < 0).
inline float reduce_max(const RGB& v, int c) { return c >= 0 ? v[c] : v.max(); }
inline RGB clamp_rate(RGB v) {
    for (int k = 0; k < 3; ++k) v[k] = std::min(v[k], kMaxRate);
    return v;
}

// Coefficients at a tentative collision: each part's density share x_i
// (density, residual density or control density), so that
// mu_t = sum sigma_t,i x_i and mu_s = sum sigma_s,i x_i (with `clamp`, at
// most the largest float: sigma x density may overflow, and such a medium is
// opaque; track sets it only for segments whose bounds overflow, as the
// clamp costs a few percent in the hot loop).
struct Mix {
    struct Entry {
        const Volume* vol;
        const VolumeReader* rd;
        int index;
        float x;
        RGB ct, cs;  // coefficients at the point, for volumes with a colour grid
        RGB em;      // emitters' emission at the point
    };
    SmallVec<Entry, kInlineOverlap> e;
    bool control = false;  // a control collision (no lookups; emission is collected at the others)
    bool clamp = true;
    int size() const { return e.size(); }
    RGB sig_t(int i) const { return e[i].vol->colored() ? e[i].ct : e[i].vol->coeff.sigma_t; }
    RGB sig_s(int i) const { return e[i].vol->colored() ? e[i].cs : e[i].vol->coeff.sigma_s; }
    NIMBUS_INLINE RGB mu_t() const {
        RGB r(0.0f);
        for (int i = 0; i < size(); ++i) r += sig_t(i) * e[i].x;
        return clamp ? clamp_rate(r) : r;
    }
    NIMBUS_INLINE RGB mu_s() const {
        RGB r(0.0f);
        for (int i = 0; i < size(); ++i) r += sig_s(i) * e[i].x;
        return clamp ? clamp_rate(r) : r;
    }
    RGB mu_s_of(int i) const { return clamp ? clamp_rate(sig_s(i) * e[i].x) : sig_s(i) * e[i].x; }
    // Reads part i at pa: its coefficients there if they vary (a colour grid lookup,
    // counted), and returns the density (one lookup, counted by the caller).
    NIMBUS_INLINE float read(int i, Vec3 pa, Stats& stats) {
        if (e[i].vol->colored()) {
            e[i].rd->colour_at(pa, e[i].ct, e[i].cs);
            ++stats.lookups;
        }
        return e[i].rd->density(pa);
    }
    RGB emission() const {
        RGB r(0.0f);
        for (int i = 0; i < size(); ++i)
            if (e[i].vol->emits()) r += e[i].em;
        return r;
    }
};

// mu_t and mu_s of one volume at index point p, counting its lookups: the density and, for
// a colour grid's volume, its colour (for estimators that read points, not tentative
// collisions: ray marching, equiangular points).
inline void read_coefficients(const Volume& v, const VolumeReader& rd, Vec3 p, RGB& mu_t, RGB& mu_s, Stats& stats) {
    RGB st = v.coeff.sigma_t, ss = v.coeff.sigma_s;
    if (v.colored()) {
        rd.colour_at(p, st, ss);
        ++stats.lookups;
    }
    const float d = rd.density(p);
    if (!v.homogeneous()) ++stats.lookups;  // (a mesh domain's or the world's value is known: no grid read)
    mu_t = clamp_rate(st * d), mu_s = clamp_rate(ss * d);
}

// The whole medium in a stretch of ray where it is constant (see track): the
// residual at the point plus, for decomposition tracking, the control.
struct CellMedium {
    const Mix& r;
    const Mix* c;  // control to add, or null
    int size() const { return r.size(); }
    int index(int i) const { return r.e[i].index; }
    RGB mu_s_of(int i) const { return clamp_rate(r.mu_s_of(i) + (c ? c->mu_s_of(i) : RGB(0.0f))); }
    RGB mu_t() const { return clamp_rate(r.mu_t() + (c ? c->mu_t() : RGB(0.0f))); }
    RGB mu_s() const { return clamp_rate(r.mu_s() + (c ? c->mu_s() : RGB(0.0f))); }
    RGB emission() const { return r.emission(); }
};

// One volume's part of the control along a piece of ray: its index and its scattering.
struct ControlPart {
    int index;
    RGB mu_s;
};

enum class ControlMode {
    None,        // step with mu_bar >= mu_t (delta, ratio, spectral, ...)
    Tracked,     // decomposition: control collisions sampled in closed form, residual tracked
    ClosedForm,  // residual ratio tracking: exp(-mu_c * length) per segment, residual tracked
};

inline float sample_exp(Rng& rng, float rate) { return -std::log(1.0f - rng.uniform()) / rate; }
// Exponential distance in double: rates may be up to the largest float.
inline double sample_exp_d(Rng& rng, double rate) {
    return rate > 0.0 ? -std::log(1.0 - double(rng.uniform())) / rate : double(kInf);
}
// Expected length travelled in a stretch of length len at extinction rate (closed form).
inline double expected_length(double rate, double len) { return rate > 0.0 ? -std::expm1(-rate * len) / rate : len; }

// The loop shared by every estimator. Walks the segments, draws exponential
// tentative collisions with each segment's majorant(s) (the optical depth left to
// the next event is carried across segment borders, so a border costs no new draw),
// evaluates the
// coefficients there and calls collide(t, mix, mu_bar). With a control,
// control collisions need no lookup, and parts whose bounds are equal (constant
// density) are never looked up either; without one, every residual collision
// reads the grid. With `emitters`, emitting parts raise the
// residual majorant to their rate and are read at residual collisions (their
// value is the domain or temperature; they add no extinction).
//
// Positions along the segment are kept in double. Where the majorant is so
// large that tentative steps fall below the float resolution of t (a dense
// medium), two events round to the same t: every position in that float cell
// reads the same coefficients, so the rest of the cell is a homogeneous medium
// and cell(t, medium, length) passes it in closed form (returns false if it
// stopped there). That bounds the work per segment by its float cells, at any
// density, and stays exact for the medium as the lookups see it. chord_floor > 0 raises
// the residual majorant to at least that many tentative collisions per mean chord of each
// volume (Volume::mean_chord) where the residual is not zero (a reservoir's candidates: so
// many per ray through the volume, at any grid resolution). Returns false if a callback
// stopped it. thin: a free path, thinned by the volume's finer structure where it has one
// (of the transmittance estimators only residual ratio tracking thins; see below).
//
// kChannels (spectral MIS; no control, no chord floor): `chan` keeps every channel's own
// majorant (the one channel c's is tracked with) and its optical depth since the previous
// tentative collision; collide reads and clears it, and what is left at the end is the
// depth passed after the last one. A stretch passed in closed form (`cell`) is skipped.
template <bool kChannels = false, class Collide, class OnSegment, class Cell>
bool track(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c, ControlMode cm,
           float majorant_scale, Rng& rng, Stats& stats, Collide&& collide, OnSegment&& on_segment, Cell&& cell,
           bool emitters = false, float chord_floor = 0.0f, ChannelDepth* chan = nullptr, bool thin = false) {
    SegmentStream stream(vols, ray, tmin, tmax, emitters);
    Segment seg;
    Mix control, residual, fine_ctl;
    control.control = fine_ctl.control = true;
    const bool use_control = cm != ControlMode::None;
    // Optical depth to the next residual and control event (exponential draws).
    double depth_r = -std::log(1.0 - double(rng.uniform()));
    double depth_c = cm == ControlMode::Tracked ? -std::log(1.0 - double(rng.uniform())) : 0.0;
    // One volume along the ray (the common case): segments without an event are passed
    // right in the walker's loop, their optical depths subtracted (and, in closed form,
    // the control's summed and applied once, before the next event or at the end).
    const bool single = stream.single();
    RGB ctl_tau(0.0f);
    bool tau_pending = false;
    float sig_c = 0.0f;  // the tracked channel's extinction per unit density
    const Volume* sv = nullptr;
    int sv_index = -1;
    float sv_floor = 0.0f;  // chord_floor as a rate in the single volume
    if (single) {
        sv = &stream.single_volume();
        sv_index = stream.single_index();
        sv_floor = chord_floor / stream.single_volume().mean_chord;
        sig_c = reduce_max(sv->coeff.sigma_t, c);
    }
    // on_segment(t0, t1, mu_c, mu_s_c) instead of on_segment(tau): the control's pieces one by
    // one, in order between the residual events (a reservoir needs the transmittance at each).
    constexpr bool kPieces = std::is_invocable_v<OnSegment&, double, double, const RGB&, const ControlPart*, int>;
    bool stopped = false;  // (pieces) a piece's callback stopped the walk inside a quiet stretch
    struct NoParts {};
    // (pieces) each part's control scattering along the current segment
    std::conditional_t<kPieces, SmallVec<ControlPart, kInlineOverlap>, NoParts> ctl_parts;
    auto quiet = [&](float a, float e, DensityBounds b) NIMBUS_INLINE {
        // A closed-form control collected over many quiet cells reaches the callback (and a
        // shadow ray's roulette) once it is an optical depth of kFlushDepth: a ray through a
        // dense core then stops where its transmittance is negligible, not at the far side.
        if constexpr (!kPieces)
            if (tau_pending && reduce_max(ctl_tau, c) >= kFlushDepth) return false;
        const float base = use_control && !sv->colored() ? b.dmin : 0.0f;
        float mu_r = std::min(majorant_scale * std::min(sig_c * (b.dmax - base), kMaxRate), kMaxRate);
        if (chord_floor > 0.0f && b.dmax > base) mu_r = std::max(mu_r, sv_floor);
        const double len = double(e) - double(a);
        const double tr = double(mu_r) * len;
        if (mu_r > 0.0f && !(depth_r >= tr)) return false;
        double tc = 0.0;
        if (cm == ControlMode::Tracked) {
            tc = double(std::min(sig_c * base, kMaxRate)) * len;
            if (tc > 0.0 && !(depth_c >= tc)) return false;
        }
        if (mu_r > 0.0f) depth_r -= tr;
        depth_c -= tc;
        if constexpr (kChannels) {
            RGB rate;
            for (int k = 0; k < 3; ++k)
                rate[k] = std::min(majorant_scale * std::min(sv->coeff.sigma_t[k] * b.dmax, kMaxRate), kMaxRate);
            chan->depth += rate * float(len);
        }
        if (cm == ControlMode::ClosedForm && base > 0.0f) {
            if constexpr (kPieces) {
                const ControlPart part{sv_index, clamp_rate(sv->coeff.sigma_s * base)};
                if (!on_segment(double(a), double(e), clamp_rate(sv->coeff.sigma_t * base), &part, 1))
                    return stopped = true, false;
            } else {
                ctl_tau += clamp_rate(sv->coeff.sigma_t * base) * float(len);
                tau_pending = true;
            }
        }
        return true;
    };
    auto flush_tau = [&] {
        if constexpr (kPieces) {
            return true;
        } else {
            if (!tau_pending) return true;
            tau_pending = false;
            const RGB tau = ctl_tau;
            ctl_tau = RGB(0.0f);
            return on_segment(tau);
        }
    };
    for (;;) {
        if (!(single ? stream.next_unquiet(seg, stats, quiet) : stream.next(seg, stats))) break;
        if (stopped) return false;
        if (!flush_tau()) return false;
        RGB bound(0.0f), ctl(0.0f);
        if constexpr (kPieces) ctl_parts.clear();
        float emit_rate = 0.0f;
        const int n = seg.size();
        control.e.resize(n);
        residual.e.resize(n);
        for (int i = 0; i < n; ++i) {
            const Segment::Part& p = seg.part[i];
            Mix::Entry& ce = control.e[i];
            Mix::Entry& re = residual.e[i];
            ce.vol = re.vol = p.vol;
            ce.rd = re.rd = p.rd;
            ce.index = re.index = p.index;
            // Defined coefficients for colour-grid parts at control collisions (x = 0 there).
            ce.ct = p.vol->coeff.sigma_t;
            ce.cs = p.vol->coeff.sigma_s;
            ce.em = RGB(0.0f);
            if (p.vol->emits()) {
                emit_rate = std::max(emit_rate, p.vol->emitter.rate_at(p.b.dmax));
                ce.x = re.x = 0.0f;  // emitters add no extinction
                continue;
            }
            // A control needs coefficients known without lookups: none where a colour grid varies them.
            const float base = use_control && !p.vol->colored() ? p.b.dmin : 0.0f;
            bound += p.vol->coeff.sigma_t * (p.b.dmax - base);
            ctl += p.vol->coeff.sigma_t * base;
            if constexpr (kPieces)
                if (base > 0.0f) ctl_parts.push_back(ControlPart{p.index, clamp_rate(p.vol->coeff.sigma_s * base)});
            ce.x = base;
        }
        // Coefficients along the segment are at most these bounds: clamp them only if the bounds overflow.
        residual.clamp = control.clamp = !(std::max(bound.max(), ctl.max()) < kMaxRate);
        bound = clamp_rate(bound);
        ctl = clamp_rate(ctl);
        float mu_r = std::min(std::max(majorant_scale * reduce_max(bound, c), emit_rate), kMaxRate);
        if (chord_floor > 0.0f && bound.max() > 0.0f) {
            float floor = 0.0f;
            for (int i = 0; i < n; ++i) floor = std::max(floor, chord_floor / seg.part[i].vol->mean_chord);
            mu_r = std::max(mu_r, floor);
        }
        float mu_c = 0.0f;
        if (cm == ControlMode::Tracked) mu_c = reduce_max(ctl, c);
        // Thinning by the volume's finer structure (Majorants::fine), for one grid that is no
        // emitter, with bounds that neither overflow nor are scaled and no chord floor: a
        // residual tentative collision drawn at mu_r is kept with the finer bounds' share of
        // the cell's, and one that falls under the finer control is a control collision
        // without a lookup (decomposition). The events are those of tracking with the finer
        // bounds: the same estimator, with the finer structure's lookups.
        // Free paths thin (`thin`): their distribution stays the same, with fewer null
        // collisions. A ratio-tracked estimate's variance grows as its majorant tightens (at
        // the exact majorant it is all or nothing), by up to a factor exp(residual optical
        // depth). So plain ratio tracking does not thin (on the benchmark's fog, thinned
        // shadow rays cost 24 % more variance per sample for 6 % less time), while residual
        // ratio tracking (ClosedForm), whose control keeps the residual small, does (on the
        // cloud: 3 % more variance per sample for a third fewer lookups), reading no grid
        // where the finer cell holds one value.
        const Majorants* fine = nullptr;
        float fine_base = 0.0f, fine_width = 0.0f;  // the cell's control and residual bound
        bool fine_control = false;                  // collisions under the finer control: no lookup
        if (!kChannels && (thin || cm == ControlMode::ClosedForm) && n == 1 && !residual.clamp &&
            majorant_scale == 1.0f && chord_floor == 0.0f && mu_r > 0.0f && !seg.part[0].vol->emits() &&
            !seg.part[0].vol->nearest()) {
            const Segment::Part& p = seg.part[0];
            fine = p.vol->maj().fine();
            fine_base = use_control && !p.vol->colored() ? p.b.dmin : 0.0f;
            fine_width = p.b.dmax - fine_base;
            fine_control = fine && cm == ControlMode::Tracked && !p.vol->colored();
            if (fine_control) {
                fine_ctl.e.resize(1);
                fine_ctl.e[0] = control.e[0];
                fine_ctl.clamp = false;
            }
        }
        double piece = seg.t0;  // (pieces) where the control's next piece starts
        if constexpr (!kPieces)
            if (cm == ControlMode::ClosedForm && !on_segment(ctl * (seg.t1 - seg.t0))) return false;
        auto to_piece = [&](double e) NIMBUS_INLINE {
            if constexpr (kPieces) {
                if (cm == ControlMode::ClosedForm && e > piece && !ctl.is_zero() &&
                    !on_segment(piece, e, ctl, &ctl_parts[0], ctl_parts.size()))
                    return false;
                piece = std::max(piece, e);
            }
            (void)e;
            return true;
        };

        // Residual coefficients at t (lookups where a part varies). Inlined: it is the hot loop.
        // `at0`: part 0's bounds at t where tighter ones are known (the finer structure's cell);
        // the control subtracted stays the walked cell's.
        auto eval_residual = [&](float t, const DensityBounds* at0 = nullptr) NIMBUS_INLINE {
            for (int i = 0; i < n; ++i) {
                const Segment::Part& p = seg.part[i];
                const DensityBounds& b = i == 0 && at0 ? *at0 : p.b;
                Mix::Entry& re = residual.e[i];
                const float base = use_control && !p.vol->emits() && !p.vol->colored() ? p.b.dmin : 0.0f;
                // Without a control every tentative collision reads the grid (delta, ratio
                // and spectral tracking as defined); skipping the read where a cell's bounds
                // are equal is what the control does. Domains (boxes) are not grids.
                if (b.dmax > b.dmin || p.vol->colored() || (!use_control && !p.vol->nearest())) {
                    const Vec3 pa = p.ray->at(t);
                    if (p.vol->emits()) re.em = p.rd->emission(pa);
                    else re.x = residual.read(i, pa, stats) - base;
                    ++stats.lookups;
                } else {  // constant here: no lookup needed
                    if (p.vol->emits()) re.em = p.vol->emitter.at(b.dmax);
                    else re.x = b.dmax - base;
                }
            }
        };

        // Event positions in double (absolute t: one add and one conversion on the critical path).
        const double t0 = seg.t0, t1 = seg.t1;
        double sr = mu_r > 0.0f ? t0 + depth_r / double(mu_r) : double(kInf);
        double sc = mu_c > 0.0f ? t0 + depth_c / double(mu_c) : double(kInf);
        // The float resolution of the lookups along this segment, as a length of ray: within
        // it the points o + d t (array space, float) of every part round to within about one
        // ulp of each other, so the stretch reads one medium. It is at least the float
        // resolution of t itself (two events with the same float t are always within it).
        const double tabs = std::max(std::abs(t0), std::abs(t1));
        double res = std::ldexp(tabs, -23);  // at least the float resolution of t itself
        for (int i = 0; i < n; ++i) {
            const VolumeRay& r = *seg.part[i].ray;
            // |o + d t| <= max|o| + max|d| |t| per axis; one part in 2^24 of that, as ray length.
            res = std::max(res, (r.o_max * r.inv_d_max + tabs) * 0x1p-24);
        }
        if (!(res < t1 - t0)) res = 0.0;  // an unbounded or tiny segment: no stretches
        double last_s = -double(kInf);
        float mix_t = NAN;  // where `residual` was read
        // (kChannels) every channel's majorant along the segment, as mu_r is the tracked one's
        RGB chan_rate(0.0f);
        double chan_prev = t0;
        if constexpr (kChannels)
            for (int k = 0; k < 3; ++k)
                chan_rate[k] = std::min(std::max(majorant_scale * bound[k], emit_rate), kMaxRate);
        // Below the lookups' resolution: the rest of the stretch [last_s, last_s + res) is
        // homogeneous (it reads one medium), passed in closed form. Out of line and cold:
        // dense media only, kept out of the hot loop. Returns the stretch's end in `end`, or
        // false if the callback stopped. Without the stretch, a ray starting at t = 0 in a
        // medium far below its majorant would step through every float value from 1e-38 on.
        auto stalled = [&](float t, double s, double& end) NIMBUS_COLD {
            if (!(mix_t == t)) {
                eval_residual(t);
                mix_t = t;
            }
            end = std::min(t1, last_s + res);
            const CellMedium m{residual, cm == ControlMode::Tracked ? &control : nullptr};
            return cell(t, m, std::max(0.0, end - s));
        };
        for (;;) {
            const bool is_residual = sr <= sc;
            const double s = is_residual ? sr : sc;
            if (!(s < t1)) {
                if (!to_piece(t1)) return false;
                if constexpr (kChannels) chan->depth += chan_rate * float(double(t1) - chan_prev);
                // The optical depth left to each next event carries into the next segment.
                if (mu_r > 0.0f) depth_r = (sr - t1) * double(mu_r);
                if (mu_c > 0.0f) depth_c = (sc - t1) * double(mu_c);
                break;
            }
            const float t = float(s);
            if (s - last_s < res) {
                double end;
                if (!to_piece(s)) return false;
                if (!stalled(t, s, end)) return false;
                if (!to_piece(end)) return false;
                if constexpr (kChannels) chan->depth = RGB(0.0f), chan_prev = end;  // (see track's comment)
                sr = mu_r > 0.0f ? end + double(sample_exp(rng, mu_r)) : double(kInf);
                sc = mu_c > 0.0f ? end + double(sample_exp(rng, mu_c)) : double(kInf);
                last_s = -double(kInf);
                continue;
            }
            last_s = s;
            if (is_residual && fine) {
                const Segment::Part& p = seg.part[0];
                const float base = fine_base, width = fine_width;
                const DensityBounds fb = fine->bounds_at(p.ray->at(t));
                const float hi = std::min(fb.dmax, p.b.dmax) - base;
                const float lo = fine_control ? std::min(std::max(fb.dmin - base, 0.0f), hi) : 0.0f;
                const float u = rng.uniform() * width;
                if (!(u < hi)) {  // above the finer majorant: no event
                    ++stats.null_collisions;
                } else if (u < lo) {  // under the finer control: a control collision
                    fine_ctl.e[0].x = lo;
                    if (!to_piece(s)) return false;
                    if (!collide(t, fine_ctl, mu_r * (lo / width))) return false;
                } else {  // a tentative collision of the finer residual (its value known if exact)
                    eval_residual(t, &fb);
                    residual.e[0].x -= lo;
                    mix_t = NAN;  // (residual holds the finer residual, not the cell's)
                    if (!to_piece(s)) return false;
                    if (!collide(t, residual, mu_r * ((hi - lo) / width))) return false;
                }
                sr += double(sample_exp(rng, mu_r));
            } else if (is_residual) {
                eval_residual(t);
                mix_t = t;
                if constexpr (kChannels) {
                    chan->depth += chan_rate * float(s - chan_prev);
                    chan->rate = chan_rate;
                    chan_prev = s;
                }
                if (!to_piece(s)) return false;
                if (!collide(t, residual, mu_r)) return false;
                sr += double(sample_exp(rng, mu_r));
            } else {
                if (!collide(t, control, mu_c)) return false;
                sc += double(sample_exp(rng, mu_c));
            }
        }
    }
    return flush_tau();
}

// ------------------------------------------------------------------ free paths

enum class EventRule {
    Analog,   // delta tracking: P = mu/mu_bar on the tracked channel, weights untouched
    Max,      // spectral tracking, P ~ max over channels |mu|
    Average,  // spectral tracking, P ~ average |mu|
    History,  // spectral tracking, P ~ average |w mu| (also weighted delta tracking)
    Mis,      // spectral MIS: a hero channel's own majorant and events, balance heuristic over channels
              // (spectral_mis.h; all channels at once and no control, else as History)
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

// One segment of a path (a camera or scattered ray through the media) by residual ratio
// tracking with reservoir selection, as Cycles' volume integrator picks its scatter
// position. Candidates: every residual tentative collision t_i (rate mu_r, the majorant
// above the control) with weight v_i = T_i mu_s,r(t_i) / mu_r, T_i the transmittance
// estimate up to t_i; and every piece of the control between them, with its closed-form
// weight, the integral of T mu_s,c over the piece (a constant medium, e.g. exact cells, is
// all control: no lookups and no variance there). So E[sum v_i f(t_i)] = integral of
// T mu_s f. One candidate J is kept with probability proportional to s_i = |w v_i|
// (reservoir sampling in one pass; a piece's point is drawn within it when it is kept);
// the path weight w is then multiplied by W = v_J sum(s) / s_J, unbiased for scattering
// at t_J. Unlike a free path, every segment through a medium yields a scatter vertex
// (unless its weights are all zero), so direct light is sampled on every segment: thin
// media get light on every ray, not on the few that collide. `through` is w times the
// transmittance estimate of the whole segment (the weight of what lies beyond it);
// emission is collected as sum w T_i L_e / mu_bar.
struct SegmentSample {
    RGB through{0.0f};
    bool scattered = false;  // (false also when the weights diverged: w is then 0)
    float t = kInf;
    int volume = -1;  // the volume whose phase function scatters at t
};
SegmentSample sample_segment(const std::vector<Volume>& vols, float majorant_scale, const Ray& ray, float tmin,
                             float tmax, int c, RGB& w, Rng& rng, Stats& stats, RGB* emitted = nullptr);

// ------------------------------------------------------------------ transmittance

enum class ShadowEstimator { TrackLength, Ratio, ResidualRatio, RayMarching, UnbiasedRayMarching, Telescoping };

// Shadow rays' Russian roulette: below this estimate (its largest tracked channel) a ray goes
// on with probability 1/2 (ratio and residual ratio tracking, telescoping; unbiased ray
// marching below it on its control alone, with a probability of its own).
constexpr float kShadowRouletteBelow = 0.1f;

// Unbiased ray-marching transmittance (native/src/unbiased_march.cpp).
RGB unbiased_march_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c,
                                 Rng& rng, Stats& stats);
// Telescoping ray-marching transmittance (native/src/unbiased_march.cpp).
RGB telescoping_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c,
                              Rng& rng, Stats& stats);

// Transmittance estimate over [tmin, tmax) per channel (only channel c if c >= 0).
RGB transmittance(const std::vector<Volume>& vols, ShadowEstimator est, float majorant_scale, float step,
                  const Ray& ray, float tmin, float tmax, int c, Rng& rng, Stats& stats);

}  // namespace nimbus
