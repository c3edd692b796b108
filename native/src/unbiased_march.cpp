// Unbiased ray-marching transmittance (after Kettunen, d'Eon, Pantaleoni and Novák 2021, in
// a simple form; docs/methods.md). With tau = tau_c + tau_r, the control's optical depth
// tau_c in closed form and the residual tau_r = integral of mu_t - mu_c:
//   T = exp(-tau_c - X0) * sum_k (X0 - tau_r)^k / k!
// for any X0 independent of the terms. X0 and the terms' factors X0 - X_k use independent
// comb estimates X_k of tau_r: M points, equidistant in the residual majorant's optical
// depth with one random offset, each weighted by mu_r / mu_bar_r. The series is cut by
// roulette, order k kept with a probability q_k chosen from what is already known, and its
// term divided by it, so the sum stays unbiased. Where the comb is exact (a medium equal to
// its control, or constant between the comb's points) every X0 - X_k is 0: zero variance.
#include "tracking.h"

namespace nimbus {
namespace {

struct Piece {
    double t0, t1;
    RGB ctl;    // the control's extinction along the piece
    RGB exact;  // the part of it from homogeneous volumes (mesh domains, the world), left out of the comb's reads
    float r;  // the residual majorant (tracked channel, or the largest): the comb's density
};

struct PointReader {
    const Volume* vol;
    VolumeRay ray;
    VolumeReader rd;
};

constexpr double kCombPerDepth = 4.0;  // comb points per unit of residual majorant optical depth
constexpr int kMaxComb = 4096;
constexpr int kMaxOrder = 64;

// The extinction along a ray read at points, from every volume that has a grid (homogeneous
// volumes are all control, known per piece: a read at a point of their box outside their
// mesh would count them where they are not).
class PointReads {
public:
    PointReads(const std::vector<Volume>& vols, const Ray& ray, Stats& stats) : ray_(ray), stats_(stats) {
        readers_.reserve(vols.size());
        for (const Volume& v : vols)
            if (!v.emits() && !v.homogeneous()) readers_.push_back({&v, VolumeRay(v, ray), VolumeReader(v)});
    }
    RGB mu_t_at(double t) {
        RGB mu(0.0f);
        for (const PointReader& pr : readers_) {
            const Vec3 p = pr.ray.at(float(t));
            if (!pr.vol->maj().in_data(p)) continue;
            // (A mesh's sampled fields count only inside it; the pieces know no more than that
            // some volume is there.)
            if (pr.vol->boundary && !pr.vol->boundary->contains(ray_.o + ray_.d * float(t), stats_.mesh_casts))
                continue;
            RGB mt, ms;
            read_coefficients(*pr.vol, pr.rd, p, mt, ms, stats_);
            mu += mt;
        }
        return clamp_rate(mu);
    }
    // The residual's density at the point of residual majorant depth s into `pieces` (their
    // depth R), relative to the residual majorant: (mu_t - mu_c) / mu_bar_r. `i` and `cum`
    // carry the piece reached (points are visited in increasing s).
    RGB residual_at(const SmallVec<Piece, 32>& pieces, double s, int& i, double& cum) {
        double depth = double(pieces[i].r) * (pieces[i].t1 - pieces[i].t0);
        while (i + 1 < pieces.size() && s >= cum + depth) {
            cum += depth;
            ++i;
            depth = double(pieces[i].r) * (pieces[i].t1 - pieces[i].t0);
        }
        const Piece& pc = pieces[i];
        const double t = std::min(pc.t0 + (s - cum) / double(pc.r), pc.t1);
        return (mu_t_at(t) + pc.exact - pc.ctl) * float(1.0 / double(pc.r));
    }

private:
    std::vector<PointReader> readers_;
    const Ray& ray_;
    Stats& stats_;
};

// A stretch's control and residual extinction, gathered from the volumes' bounds there.
struct Rates {
    RGB ctl{0.0f}, exact{0.0f}, bound{0.0f};  // control, its part from homogeneous volumes, residual majorant
    void add(const Volume& v, DensityBounds b) {
        // A colour grid varies the coefficients: no control there (coeff bounds them).
        const float base = v.colored() ? 0.0f : b.dmin;
        ctl += v.coeff.sigma_t * base;
        if (v.homogeneous()) exact += v.coeff.sigma_t * base;
        bound += v.coeff.sigma_t * (b.dmax - base);
    }
    // Adds the stretch [t0, t1) to tau_c and, where it has a residual, a piece (its residual
    // majorant r, tracked channel or the largest) with its depth to R.
    void into(double t0, double t1, int c, SmallVec<Piece, 32>& pieces, RGB& tau_c, double& R) const {
        const RGB cr = clamp_rate(ctl);
        const double len = t1 - t0;
        tau_c += cr * float(len);
        const float r = std::min(reduce_max(clamp_rate(bound), c), kMaxRate);
        if (r > 0.0f && len > 0.0) {
            pieces.push_back({t0, t1, cr, clamp_rate(exact), r});
            R += double(r) * len;
        }
    }
};

// One segment's control and residual (Rates::into), its emitters left out.
void gather(const Segment& seg, int c, SmallVec<Piece, 32>& pieces, RGB& tau_c, double& R) {
    Rates rates;
    for (int i = 0; i < seg.size(); ++i)
        if (!seg.part[i].vol->emits()) rates.add(*seg.part[i].vol, seg.part[i].b);
    rates.into(double(seg.t0), double(seg.t1), c, pieces, tau_c, R);
}

// The largest |channel| of T (channel c only if c >= 0): what roulette judges.
float magnitude(const RGB& T, int c) { return reduce_max(RGB(std::abs(T[0]), std::abs(T[1]), std::abs(T[2])), c); }

}  // namespace

RGB unbiased_march_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c,
                                 Rng& rng, Stats& stats) {
    SmallVec<Piece, 32> pieces;
    RGB tau_c(0.0f);
    double R = 0.0;  // the residual majorant's optical depth
    {
        SegmentStream stream(vols, ray, tmin, tmax);
        Segment seg;
        while (stream.next(seg, stats)) gather(seg, c, pieces, tau_c, R);
    }
    const RGB T0 = exp_neg(tau_c);
    if (!(R > 0.0) || pieces.size() == 0) return T0;  // all control: exact, no lookups
    if (!std::isfinite(R) || T0.max_abs() == 0.0f) return T0 * 0.0f;  // opaque along the control alone
    // T <= T0 (the residual only attenuates): where the control alone makes it small, roulette
    // first, so that dense rays are not marched for a negligible weight.
    float weight = 1.0f;
    const float t0max = reduce_max(T0, c);
    if (t0max < kShadowRouletteBelow) {
        const float p = std::max(10.0f * t0max, 1e-3f);
        if (!(rng.uniform() < p)) return T0 * 0.0f;
        weight = 1.0f / p;
    }

    PointReads reads(vols, ray, stats);
    const int M = int(std::min<double>(kMaxComb, std::max(1.0, std::ceil(R * kCombPerDepth))));
    // One comb estimate of tau_r per channel; `spread` gets the spread of its points' values
    // (a sample estimate of the comb's standard deviation, for the roulette).
    auto comb = [&](float& spread) {
        const double u = double(rng.uniform()), step = R / double(M);
        RGB sum(0.0f);
        double s1 = 0.0, s2 = 0.0;
        int i = 0;
        double cum = 0.0;
        for (int m = 0; m < M; ++m) {
            const RGB x = reads.residual_at(pieces, (double(m) + u) * step, i, cum);
            sum += x;
            const double v = double(reduce_max(x, c));
            s1 += v, s2 += v * v;
        }
        const double mean = s1 / M, var = std::max(0.0, s2 / M - mean * mean);
        spread = float(step * std::sqrt(var * M));  // about the sd of the estimate, unstratified
        return sum * float(step);
    };
    float spread0;
    const RGB X0 = comb(spread0);
    const RGB T = T0 * exp_neg(X0);
    RGB term = T, sum = T;
    float prev = spread0;  // the size of the last factor (|X0 - X_k|), or the comb's spread at first
    for (int k = 1; k <= kMaxOrder; ++k) {
        // Keep order k with a probability from what is known: the comb's spread, then the last
        // factor. Small factors make the higher terms negligible and rarely drawn.
        const float q = std::min(1.0f, std::max(2.0f * prev / float(k), 0.02f / float(k)));
        if (!(rng.uniform() < q)) break;
        float spread;
        const RGB Y = X0 - comb(spread);
        term = term * Y * (1.0f / (float(k) * q));
        sum += term;
        prev = magnitude(Y, c);
        if (term.is_zero()) break;
    }
    return sum * weight;
}

// Telescoping ray marching (Misso et al. 2022's debiasing of a biased estimator, as Cycles 5.0's
// shadow rays use it, here without its truncation and on the residual; docs/methods.md).
// The ray is cut into chunks of residual majorant depth R >= 1 (or what is left at its end).
// A chunk's factor is exp(-tau_c) times an estimate of exp(-tau_r): with k = round(R) and a
// level n drawn with P(n) = (1 - p) p^n, a comb of N k points (N = 2^n, one random offset)
// gives T_k, the mean over its N interleaved k-point combs of exp(-their tau_r estimates),
// plus for n >= 1 the difference between exp(-the whole comb's estimate) and the mean of
// exp(-its even and its odd halves' estimates), over P(n). The differences telescope: the
// mean is the limit of E[exp(-an N k point comb's estimate)], the exact exp(-tau_r). The
// halves make each difference second order in the comb's error, so for a medium that is
// Lipschitz along the ray (trilinear lookups; a mesh's walls add a bounded jump) they fall
// as 16^-n against P(n)'s 10^-n: finite variance, and N k points cost k (1 - p) / (1 - 2 p)
// on average (1.125 k).
namespace {
constexpr float kLevelP = 0.1f;  // P(n) = (1 - p) p^n
constexpr int kMaxLevel = 12;    // never reached in practice: P(n = 12) = 1e-12 (it takes the tail's probability)
constexpr double kChunkDepth = 1.0;
}  // namespace

RGB telescoping_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c,
                              Rng& rng, Stats& stats) {
    PointReads reads(vols, ray, stats);
    SmallVec<Piece, 32> pieces;
    SmallVec<RGB, 16> sub;
    RGB tau_c(0.0f);
    double R = 0.0;
    RGB T(1.0f);
    // The chunk's factor into T; false once T is 0 (or not finite).
    auto close = [&]() {
        T *= exp_neg(tau_c);
        // A chunk of residual depth R < 1 (the ray's last) is read with probability R only, its
        // factor then 1 + (estimate - 1) / R, else 1: about R reads, as ratio tracking's.
        const double q = std::min(1.0, R);
        if (pieces.size() > 0 && R > 0.0 && (q >= 1.0 || double(rng.uniform()) < q)) {
            if (!std::isfinite(R)) return false;
            const int k = int(std::min<double>(kMaxComb, std::max(1.0, std::round(R))));
            // The last level (its comb at most 2^20 points) takes the tail's probability.
            int last = kMaxLevel;
            while (last > 0 && (int64_t(k) << last) > (int64_t(1) << 20)) --last;
            int n = 0;
            while (n < last && rng.uniform() < kLevelP) ++n;
            const float pmf = n == last ? std::pow(kLevelP, float(n)) : (1.0f - kLevelP) * std::pow(kLevelP, float(n));
            const int N = 1 << n, M = N * k;
            const double u = double(rng.uniform()), step = R / double(M);
            sub.clear();
            sub.resize(N);
            RGB all(0.0f), half[2] = {RGB(0.0f), RGB(0.0f)};
            int i = 0;
            double cum = 0.0;
            for (int m = 0; m < M; ++m) {
                const RGB x = reads.residual_at(pieces, (double(m) + u) * step, i, cum);
                all += x, half[m & 1] += x, sub[m % N] += x;
            }
            RGB Tk(0.0f);
            for (int j = 0; j < N; ++j) Tk += exp_neg(sub[j] * float(double(N) * step));
            Tk = Tk * (1.0f / float(N));
            if (N > 1) {
                const RGB d = exp_neg(all * float(step)) -
                              (exp_neg(half[0] * float(2.0 * step)) + exp_neg(half[1] * float(2.0 * step))) * 0.5f;
                Tk += d * (1.0f / pmf);
            }
            if (q < 1.0) Tk = (Tk - RGB(1.0f)) * float(1.0 / q) + RGB(1.0f);
            T = T * Tk;
        }
        pieces.clear();
        R = 0.0;
        tau_c = RGB(0.0f);
        const float m = magnitude(T, c);
        return m > 0.0f && std::isfinite(m);
    };
    bool pending = false;  // since the last look at the roulette, the estimate has changed
    // Before the ray goes on: roulette once what is known of the estimate (the closed chunks
    // and the open one's control) is small, as ratio tracking's (none after the last segment,
    // where it would save nothing). false: the ray ends.
    auto go_on = [&]() {
        if (!pending) return true;
        pending = false;
        const float m = magnitude(T * exp_neg(tau_c), c);
        if (m >= kShadowRouletteBelow) return true;
        if (rng.uniform() < 0.5f) return false;
        T = T * 2.0f;
        return true;
    };
    // A chunk ends at a residual majorant depth of 1 (Cycles' rule: about one read per unit
    // of it) or when its pieces are many. false: the estimate is 0, the ray ends.
    auto gathered = [&]() {
        pending = true;
        return !(R >= kChunkDepth || pieces.size() >= 512) || close();
    };
    SegmentStream stream(vols, ray, tmin, tmax);
    Segment seg;
    if (stream.single()) {
        // One volume: its cells straight from the walker, in the tracker's inlined loop (a
        // segment each through the stream cost most of this estimator's time).
        const Volume& v = stream.single_volume();
        bool ended = false;
        auto quiet = [&](float a, float e, DensityBounds b) {
            if (!(e > a) || !(b.dmax > 0.0f)) return true;
            if (!go_on()) return !(ended = true);
            Rates rates;
            rates.add(v, b);
            rates.into(double(a), double(e), c, pieces, tau_c, R);
            if (!gathered()) return !(ended = true);
            return true;
        };
        while (!ended && stream.next_unquiet(seg, stats, quiet)) {
        }
        if (ended) return RGB(0.0f);
    } else {
        while (stream.next(seg, stats)) {
            if (!go_on()) return RGB(0.0f);
            gather(seg, c, pieces, tau_c, R);
            if (!gathered()) return RGB(0.0f);
        }
    }
    if (!close()) return RGB(0.0f);
    return T;
}

}  // namespace nimbus
