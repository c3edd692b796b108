// Spectral MIS over the colour channels for free paths (Miller, Georgiev & Jarosz 2019,
// "A null-scattering path integral formulation of light transport"; docs/methods.md).
//
// A free path picks a hero channel j with probability q_j ~ |w_j| and tracks with j's own
// majorant (tentative collisions at rate mu_bar_j, events with j's analog probabilities).
// Every channel k then weighs the free path by the balance heuristic over the channels'
// techniques, f_k / sum_h q_h p_h, where p_h is the path's pdf had channel h been the hero
// and f_k the path's contribution in k's own null-scattering formulation (null coefficient
// mu_bar_k - mu_t,k). The weight of channel k stays at most sum |w| / |w_k| times its own
// analog estimate: bounded, as history-aware spectral tracking's. With one majorant for all
// channels it is history-aware spectral tracking (the same events, pdfs and weights); what
// it adds is that a channel with less extinction is tracked with fewer tentative
// collisions: a free path costs sum_k q_k mu_bar_k lookups per unit length, not max_k.
//
// The state is the products of each technique's pdf (P) and each channel's contribution (F)
// over the free path's tentative collisions, rescaled after every step (only ratios matter).
#pragma once
#include <algorithm>
#include <cmath>
#include "rng.h"
#include "vecmath.h"

namespace nimbus {

// Per-channel majorant optical depth since the previous tentative collision, and the
// majorant rates at the current one: kept by track() when a free path asks for them.
struct ChannelDepth {
    RGB depth{0.0f};
    RGB rate{0.0f};
};

class SpectralMis {
public:
    // Picks the hero by |w| (false if every weight is zero: nothing to track).
    bool start(const RGB& w, Rng& rng) {
        double s = 0.0;
        for (int k = 0; k < 3; ++k) s += (q_[k] = std::abs(double(w[k])));
        if (!(s > 0.0) || !std::isfinite(s)) return false;
        for (int k = 0; k < 3; ++k) q_[k] /= s, P_[k] = F_[k] = 1.0;
        const float u = rng.uniform();
        hero_ = u < q_[0] ? 0 : (u < q_[0] + q_[1] || q_[2] == 0.0 ? 1 : 2);
        // The free path's first distance takes the rest of u (a structured number under Sobol).
        const double lo = hero_ == 0 ? 0.0 : (hero_ == 1 ? q_[0] : q_[0] + q_[1]);
        rng.hand_on(u, float(lo), float(q_[hero_]));
        return true;
    }
    int hero() const { return hero_; }

    // The collision estimator's weight of emission at a tentative collision (before its
    // event), per channel: f_k / sum_h q_h p_h of the path ending there, so that
    // sum w_k weight_k L_e,k over the tentative collisions estimates the emitted radiance.
    RGB emission_weight(const RGB& d, const RGB& rate) const {
        double den = 0.0, e[3];
        decay(d, e);
        for (int h = 0; h < 3; ++h) den += q_[h] * P_[h] * double(rate[h]) * e[h];
        RGB r(0.0f);
        if (!(den > 0.0)) return r;
        for (int k = 0; k < 3; ++k) r[k] = float(F_[k] * e[k] / den);
        return r;
    }

    // The three event measures of the hero at a tentative collision: |mu_n|, |mu_a|, |mu_s|
    // (their sum is the hero's rate where the majorant bounds; absolute values keep every
    // event possible under a non-bounding majorant, so the estimate stays unbiased).
    struct Measures {
        RGB n, a, s, total;
    };
    static Measures measures(const RGB& rate, const RGB& mu_t, const RGB& mu_s) {
        Measures m;
        for (int k = 0; k < 3; ++k) {
            m.n[k] = std::abs(rate[k] - mu_t[k]);
            m.a[k] = std::abs(mu_t[k] - mu_s[k]);
            m.s[k] = std::abs(mu_s[k]);
            m.total[k] = m.n[k] + m.a[k] + m.s[k];
        }
        return m;
    }

    // Records an event at a tentative collision: d the depth since the previous one, rate
    // the majorants here, v the event's signed coefficient per channel (the null
    // coefficient, mu_a, or the scattering volume's mu_s) and |v| / total its probability
    // under each technique (for a scattering volume among several: its share of mu_s times
    // the scatter probability, which is |mu_s,i| / total again).
    void event(const RGB& d, const RGB& rate, const RGB& v, const RGB& total) {
        double e[3];
        decay(d, e);
        for (int h = 0; h < 3; ++h) {
            const double tot = double(total[h]);
            P_[h] *= tot > 0.0 ? double(rate[h]) * e[h] * std::abs(double(v[h])) / tot : 0.0;
            F_[h] *= e[h] * double(v[h]);
        }
        rescale();
    }
    // The free path left the ray's media: the depth since the last tentative collision, passed.
    void pass(const RGB& d) {
        double e[3];
        decay(d, e);
        for (int h = 0; h < 3; ++h) P_[h] *= e[h], F_[h] *= e[h];
        rescale();
    }
    // The free path's weight factor per channel, f_k / sum_h q_h p_h.
    RGB factor() const {
        double den = 0.0;
        for (int h = 0; h < 3; ++h) den += q_[h] * P_[h];
        RGB r(0.0f);
        if (!(den > 0.0)) return r;
        for (int k = 0; k < 3; ++k) r[k] = float(F_[k] / den);
        return r;
    }

private:
    // e^-d per channel, times the same e^min(d) for all (only ratios matter, and the largest
    // factor is then 1: no underflow for the channel with least depth).
    static void decay(const RGB& d, double e[3]) {
        const double dm = std::min(double(d[0]), std::min(double(d[1]), double(d[2])));
        for (int h = 0; h < 3; ++h) e[h] = std::exp(-(double(d[h]) - dm));
    }
    // Only ratios of the products matter: keep the largest pdf product at 1.
    void rescale() {
        const double m = std::max(P_[0], std::max(P_[1], P_[2]));
        if (!(m > 0.0) || !std::isfinite(m)) return;
        for (int h = 0; h < 3; ++h) P_[h] /= m, F_[h] /= m;
    }
    double q_[3] = {1.0, 0.0, 0.0}, P_[3] = {1.0, 1.0, 1.0}, F_[3] = {1.0, 1.0, 1.0};
    int hero_ = 0;
};

}  // namespace nimbus
