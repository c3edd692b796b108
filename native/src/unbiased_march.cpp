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

}  // namespace

RGB unbiased_march_transmittance(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, int c,
                                 Rng& rng, Stats& stats) {
    SmallVec<Piece, 32> pieces;
    RGB tau_c(0.0f);
    double R = 0.0;  // the residual majorant's optical depth
    {
        SegmentStream stream(vols, ray, tmin, tmax);
        Segment seg;
        while (stream.next(seg, stats)) {
            RGB ctl(0.0f), bound(0.0f), exact(0.0f);
            for (int i = 0; i < seg.size(); ++i) {
                const Segment::Part& p = seg.part[i];
                if (p.vol->emits()) continue;
                // A colour grid varies the coefficients: no control there (coeff bounds them).
                const float base = p.vol->colored() ? 0.0f : p.b.dmin;
                ctl += p.vol->coeff.sigma_t * base;
                if (p.vol->homogeneous()) exact += p.vol->coeff.sigma_t * base;
                bound += p.vol->coeff.sigma_t * (p.b.dmax - base);
            }
            ctl = clamp_rate(ctl);
            const double len = double(seg.t1) - double(seg.t0);
            tau_c += ctl * float(len);
            const float r = std::min(reduce_max(clamp_rate(bound), c), kMaxRate);
            if (r > 0.0f && len > 0.0) {
                pieces.push_back({double(seg.t0), double(seg.t1), ctl, clamp_rate(exact), r});
                R += double(r) * len;
            }
        }
    }
    RGB T0;
    for (int k = 0; k < 3; ++k) T0[k] = std::exp(-tau_c[k]);
    if (!(R > 0.0) || pieces.size() == 0) return T0;  // all control: exact, no lookups
    if (!std::isfinite(R) || T0.max_abs() == 0.0f) return T0 * 0.0f;  // opaque along the control alone
    // T <= T0 (the residual only attenuates): where the control alone makes it small, roulette
    // first, so that dense rays are not marched for a negligible weight.
    float weight = 1.0f;
    const float t0max = reduce_max(T0, c);
    if (t0max < 0.1f) {
        const float p = std::max(10.0f * t0max, 1e-3f);
        if (!(rng.uniform() < p)) return T0 * 0.0f;
        weight = 1.0f / p;
    }

    std::vector<PointReader> readers;
    readers.reserve(vols.size());
    for (const Volume& v : vols)
        // (Homogeneous volumes are all control, known per piece: a read at a point of their box
        // outside their mesh would count them where they are not.)
        if (!v.emits() && !v.homogeneous()) readers.push_back({&v, VolumeRay(v, ray), VolumeReader(v)});
    auto mu_t_at = [&](double t) {
        RGB mu(0.0f);
        for (const PointReader& pr : readers) {
            const Vec3 p = pr.ray.at(float(t));
            if (!pr.vol->maj().in_data(p)) continue;
            // (A mesh's sampled fields count only inside it; the pieces know no more than that
            // some volume is there.)
            if (pr.vol->boundary && !pr.vol->boundary->contains(ray.o + ray.d * float(t), stats.mesh_casts))
                continue;
            RGB mt, ms;
            read_coefficients(*pr.vol, pr.rd, p, mt, ms, stats);
            mu += mt;
        }
        return clamp_rate(mu);
    };
    const int M = int(std::min<double>(kMaxComb, std::max(1.0, std::ceil(R * kCombPerDepth))));
    // One comb estimate of tau_r per channel; `spread` gets the spread of its points' values
    // (a sample estimate of the comb's standard deviation, for the roulette).
    auto comb = [&](float& spread) {
        const double u = double(rng.uniform()), step = R / double(M);
        RGB sum(0.0f);
        double s1 = 0.0, s2 = 0.0;
        int i = 0;
        double cum = 0.0, piece_depth = double(pieces[0].r) * (pieces[0].t1 - pieces[0].t0);
        for (int m = 0; m < M; ++m) {
            const double s = (double(m) + u) * step;
            while (i + 1 < pieces.size() && s >= cum + piece_depth) {
                cum += piece_depth;
                ++i;
                piece_depth = double(pieces[i].r) * (pieces[i].t1 - pieces[i].t0);
            }
            const Piece& pc = pieces[i];
            const double t = std::min(pc.t0 + (s - cum) / double(pc.r), pc.t1);
            const RGB x = (mu_t_at(t) + pc.exact - pc.ctl) * float(1.0 / double(pc.r));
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
    RGB T;
    for (int k = 0; k < 3; ++k) T[k] = T0[k] * std::exp(-X0[k]);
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
        prev = reduce_max(RGB(std::abs(Y[0]), std::abs(Y[1]), std::abs(Y[2])), c);
        if (term.is_zero()) break;
    }
    return sum * weight;
}

}  // namespace nimbus
