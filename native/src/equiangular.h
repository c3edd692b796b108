// Equiangular sampling of single scattering from local lights (Kulla & Fajardo 2012),
// combined with the free-path vertex by multiple importance sampling: Cycles' "Multiple
// Importance" volume sampling. See docs/methods.md.
//
// Along a segment [a, b] of a path through the media, light from a point, spot or area
// light scattered once towards the ray's origin is
//   I = integral T(t) mu_s(t) L_d(t) dt.
// The free-path vertex estimates it at its collision (density mu_t T), and a point drawn
// with the equiangular density p_e(t) towards the light's centre estimates it again (p_e
// times the light's pick probability, for one light per segment), with
// T(t) by the shadow estimator. Weights w_f(t) + w_e(t) = 1 at every t make the sum
// unbiased: w_e = p_e / (p_e + q), w_f = q / (p_e + q), with q(t) = mu_t(t) on the tracked
// channel (the free-path density without its transmittance, which is unknown in a
// heterogeneous medium; any weights summing to one are exact, these are the balance
// heuristic where the medium is thin, where equiangular sampling matters).
#pragma once
#include <vector>
#include "scene.h"
#include "tracking.h"

namespace nimbus {

// The equiangular density on [a, b] of a ray towards a point c.
class Equiangular {
public:
    Equiangular(const Ray& ray, Vec3 c, float a, float b);
    bool valid() const { return valid_; }
    float sample(float u) const;  // t in [a, b]
    float pdf(float t) const;

private:
    double delta_ = 0, dist_ = 1, th_a_ = 0, th_b_ = 0;
    float a_ = 0, b_ = 0;
    bool valid_ = false;
};

// The stretch [a, b] of the ray within [tmin, tmax] where some volume that scatters may
// be non-zero (the union of their data boxes); false if none.
bool scattering_range(const std::vector<Volume>& vols, const Ray& ray, float tmin, float tmax, float& a, float& b);

// The medium at world point x: mu_t and mu_s summed over the volumes, and the scattering
// of each (for its phase function). Lookups are counted.
struct PointMedium {
    RGB mu_t{0.0f}, mu_s{0.0f};
    struct Part {
        const Volume* vol;
        RGB mu_s;
    };
    SmallVec<Part, kInlineOverlap> parts;  // volumes with mu_s > 0 at x (no allocation for a few)
};
void medium_at(const std::vector<Volume>& vols, Vec3 x, PointMedium& m, Stats& stats);

// The description index (Volume::object) of one volume at world point x, picked with
// probability in proportion to its extinction there (u uniform in [0, 1)); -1 if none.
int object_at(const std::vector<Volume>& vols, Vec3 x, float u, Stats& stats);

// One path segment's equiangular estimate of the local lights' single scattering: one light,
// picked with probability plan.equiangular_pick (by power), and a point towards its centre;
// times the path weight w and its MIS weight. The segment starts at ray.o + tmin ray.d;
// [a, b] is its scattering_range.
RGB equiangular_direct(const Scene& scene, const Ray& ray, float tmin, float a, float b, int c, const RGB& w,
                       Rng& rng, Stats& stats);

// The free-path vertex's MIS weight w_f for the light at `light_pos` (picked with probability
// `pick`), at t on that segment; q: the medium's extinction there on the tracked channel.
float free_path_weight(const Ray& ray, float a, float b, Vec3 light_pos, float pick, float t, float q);

}  // namespace nimbus
