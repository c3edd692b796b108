#include "volume.h"
#include <atomic>
#include <cmath>
#include <map>
#include <mutex>
#include <chrono>
#include <tuple>
#include <stdexcept>

namespace nimbus {

Coefficients principled_coefficients(const PrincipledVolume& p) {
    Coefficients c;
    float d = std::max(p.density, 0.0f);
    for (int i = 0; i < 3; ++i) {
        float col = std::max(p.color[i], 0.0f);
        float absorb = std::max(1.0f - col, 0.0f) *
                       std::max(1.0f - std::sqrt(std::max(p.absorption_color[i], 0.0f)), 0.0f);
        c.sigma_s[i] = col * d;
        c.sigma_t[i] = (col + absorb) * d;
    }
    // Henyey-Greenstein is undefined at |g| = 1; Cycles clamps likewise.
    c.g = std::min(std::max(p.anisotropy, -0.999f), 0.999f);
    return c;
}

namespace {

// Piecewise fit of the blackbody colour in Rec.709 that Cycles uses (same
// breakpoints and coefficients, so emission matches it): R and G are
// a/T + b*T + c, B is a cubic in T, on 7 temperature bands.
struct BlackbodyBand {
    float t_min;
    float r[3], g[3], b[4];
};
constexpr BlackbodyBand kBlackbody[7] = {
    {800.0f, {1.61919106e+03f, -2.05010916e-03f, 5.02995757e+00f}, {-4.88999748e+02f, 6.04330754e-04f, -7.55807526e-02f},
     {5.96945309e-11f, -4.85742887e-08f, -9.70622247e-05f, -4.07936148e-03f}},
    {965.0f, {2.48845471e+03f, -1.11330907e-03f, 3.22621544e+00f}, {-7.55994277e+02f, 3.16730098e-04f, 4.78306139e-01f},
     {2.40430366e-11f, 5.55021075e-08f, -1.98503712e-04f, 2.89312858e-02f}},
    {1167.0f, {3.34143193e+03f, -4.86551192e-04f, 1.76486769e+00f}, {-1.02363977e+03f, 1.20223470e-04f, 9.36662319e-01f},
     {-1.40949732e-11f, 1.89878968e-07f, -3.56632824e-04f, 9.10767778e-02f}},
    {1449.0f, {4.09461742e+03f, -1.27446582e-04f, 7.25731635e-01f}, {-1.26571316e+03f, 4.87340896e-06f, 1.27054498e+00f},
     {-3.61460868e-11f, 2.84822009e-07f, -4.93211319e-04f, 1.56723440e-01f}},
    {1902.0f, {4.67028036e+03f, 2.91258199e-05f, 1.26703442e-01f}, {-1.42529332e+03f, -4.01150431e-05f, 1.43972784e+00f},
     {-1.97075738e-11f, 1.75359352e-07f, -2.50542825e-04f, -2.22783266e-02f}},
    {3315.0f, {4.59509185e+03f, 2.87495649e-05f, 1.50345020e-01f}, {-1.17554822e+03f, -2.16378048e-05f, 1.30408023e+00f},
     {-1.61997957e-13f, -1.64216008e-08f, 3.86216271e-04f, -7.38077418e-01f}},
    {6365.0f, {3.78717450e+03f, 9.35907826e-06f, 3.99075871e-01f}, {-5.00799571e+02f, -4.59832026e-06f, 1.09098763e+00f},
     {6.72650283e-13f, -2.73078809e-08f, 4.24098264e-04f, -7.52335691e-01f}},
};

}  // namespace

RGB blackbody_rec709(float t) {
    if (t >= 12000.0f) return RGB(0.8262954810464208f, 0.9945080501520986f, 1.566307710274283f);
    if (t < 800.0f) return RGB(5.413294490189271f, -0.20319390035873933f, -0.0822535242887164f);
    int i = 6;
    while (t < kBlackbody[i].t_min) --i;
    const BlackbodyBand& k = kBlackbody[i];
    const float inv = 1.0f / t;
    return RGB(k.r[0] * inv + k.r[1] * t + k.r[2], k.g[0] * inv + k.g[1] * t + k.g[2],
               ((k.b[0] * t + k.b[1]) * t + k.b[2]) * t + k.b[3]);
}

RGB blackbody_emission(float T, float intensity, const RGB& tint) {
    const float T4 = (T * T) * (T * T);
    const float sigma = 5.670373e-8f * 1e-6f / kPi;  // Stefan-Boltzmann, Cycles' units
    const float scale = sigma * (1.0f + intensity * (T4 - 1.0f));
    return scale > 0.0f ? tint * blackbody_rec709(T) * scale : RGB(0.0f);
}

namespace {

// The per-voxel pair a Color Attribute medium interpolates: S = c a and G = k - k max(1 - c a, 0).
struct ColourPair {
    RGB s, g;
};
inline ColourPair operator+(const ColourPair& a, const ColourPair& b) { return {a.s + b.s, a.g + b.g}; }
inline ColourPair operator-(const ColourPair& a, const ColourPair& b) { return {a.s - b.s, a.g - b.g}; }
inline ColourPair operator*(const ColourPair& a, float w) { return {a.s * w, a.g * w}; }

}  // namespace

void VolumeReader::colour_at(Vec3 p, RGB& st, RGB& ss) const {
    const Volume& v = *v_;
    const Vec3 q = v.colour_map.point(p);
    auto pair = [&](const RGB& a) {
        ColourPair r;
        for (int c = 0; c < 3; ++c) {
            const float ca = v.colour_c[c] * a[c];
            r.s[c] = ca;
            r.g[c] = v.colour_k[c] - v.colour_k[c] * std::max(1.0f - ca, 0.0f);
        }
        return r;
    };
    const ColourPair sg = cv_ ? cv_->trilinear_of(q, [&](const nanovdb::Vec3f& a) { return pair(RGB(a[0], a[1], a[2])); })
                              : cs_->trilinear_of(q, [&](float a) { return pair(RGB(a)); });
    ss = sg.s * v.colour_scale;
    st = (sg.s + (v.colour_k - sg.g)) * v.colour_scale;
}

RGB VolumeReader::emission(Vec3 p) const {
    const Volume& v = *v_;
    if (v.emitter.kind == Emitter::Domain) return v.in_box(p) ? v.emitter.radiance : RGB(0.0f);
    // Cycles reads attributes with one-tap stochastic trilinear lookups, so in
    // expectation it interpolates the emission of the voxels, not the temperature
    // (T^4 is far from linear): emission per voxel, interpolated.
    return d_->trilinear_of(p, [&](float T) { return v.emitter.at(T); });
}

bool MajorantCache::Key::operator<(const Key& o) const {
    return std::tie(source, box[0], box[1], box[2], box[3], box[4], box[5], sigma_max, world_scale, visit_cost,
                    max_depth, control, choose, fine) < std::tie(o.source, o.box[0], o.box[1], o.box[2], o.box[3],
                                                                 o.box[4], o.box[5], o.sigma_max, o.world_scale,
                                                                 o.visit_cost, o.max_depth, o.control, o.choose,
                                                                 o.fine);
}

namespace {
std::atomic<uint64_t> g_structure_builds{0};

// Structures alive anywhere in the process (weakly held), so that a scene built again after
// an edit (a material, a light, another frame) finds those its grids already have. The key
// fully determines the structure, so a structure found here is the one a build would make.
// The key names its grid by address: each entry also holds the grid weakly and is alive
// only while both are, so that a new grid at a freed grid's address can never find a
// structure that outlived the grid it was built for.
struct SharedStructures {
    struct Entry {
        std::weak_ptr<const Majorants> structure;
        std::weak_ptr<const Grid> grid;  // (empty for a box)
        bool boxed = false;
        bool dead() const { return structure.expired() || (!boxed && grid.expired()); }
        std::shared_ptr<const Majorants> lock() const { return dead() ? nullptr : structure.lock(); }
    };
    std::mutex mutex;
    std::map<MajorantCache::Key, Entry> alive;
};
SharedStructures& shared_structures() {
    static SharedStructures* s = new SharedStructures;  // never destroyed: scenes may outlive statics
    return *s;
}

// The cost model's rate, rounded to the nearest power of two (in log terms): an edit that
// changes extinction by less than about a factor of 1.4 keeps the structure (none is built),
// and a fresh build makes the same one (the choice depends on the rounded rate only).
double rate_bucket(double rate) {
    if (!(rate > 0.0) || !std::isfinite(rate)) return rate;
    return std::exp2(std::round(std::log2(rate)));
}
}  // namespace

uint64_t majorant_builds() { return g_structure_builds.load(std::memory_order_relaxed); }

void finalize_volume(Volume& v, const Affine& index_to_world, int max_depth, float visit_cost, Tuning tuning,
                     MajorantCache& cache, const BuildProgress* progress, bool any_tuning, bool thinning) {
    v.index_to_world = index_to_world;
    double det = v.index_to_world.det3();
    if (!(std::abs(det) > 1e-30) || !std::isfinite(det))
        throw std::runtime_error("volume '" + v.name + "' has a degenerate (zero-scale) transform");
    v.world_to_index = v.index_to_world.inverse();
    v.voxel_length = float(std::cbrt(std::abs(det)));
    if (v.emits()) v.emitter.rate /= v.voxel_length;  // given per voxel, kept per world unit
    MajorantParams p;
    p.max_depth = max_depth;
    p.visit_cost = visit_cost;
    // An emitter's "majorant" is its collision rate wherever it may emit. The cost model
    // reads only the rate per voxel (sigma_max x world_scale), rounded (rate_bucket).
    const double rate = double(v.emits() ? v.emitter.rate : v.coeff.sigma_t.max()) * double(v.voxel_length);
    p.sigma_max = float(rate_bucket(rate));
    p.world_scale = 1.0f;
    // A control needs coefficients known without lookups (no colour grid); emitters have none.
    // Auto tracks a chromatic medium with spectral decomposition, which always uses the control.
    const bool can = !v.emits() && !v.colored();
    p.control = can && (tuning == Tuning::Control || (tuning == Tuning::Choose && !v.coeff.grey()));
    p.choose = can && tuning == Tuning::Choose && v.coeff.grey();
    p.progress = progress;  // the build checks for cancel as it goes
    p.fine = thinning;
    MajorantCache::Key key{v.grid.get(), {v.box.lo[0], v.box.lo[1], v.box.lo[2], v.box.hi[0], v.box.hi[1], v.box.hi[2]},
                           p.sigma_max, p.world_scale, p.visit_cost, p.max_depth, p.control, p.choose, p.fine};
    auto t0 = std::chrono::steady_clock::now();
    auto it = cache.built.find(key);
    if (it != cache.built.end()) {
        v.majorants = it->second;
    } else {
        SharedStructures& shared = shared_structures();
        {
            std::lock_guard<std::mutex> lock(shared.mutex);
            auto f = shared.alive.find(key);
            if (f != shared.alive.end()) v.majorants = f->second.lock();
            for (auto e = shared.alive.begin(); any_tuning && !v.majorants && e != shared.alive.end(); ++e) {
                MajorantCache::Key k = e->first;
                // The same in all but what its cell size was tuned for (extinction, control).
                k.sigma_max = key.sigma_max, k.control = key.control, k.choose = key.choose;
                if (!(k < key) && !(key < k)) v.majorants = e->second.lock();
            }
        }
        if (!v.majorants) {
            // (Built outside the lock: builds of other scenes run meanwhile.)
            v.majorants = v.grid ? std::make_shared<const Majorants>(*v.grid, p)
                                 : std::make_shared<const Majorants>(v.box, 1.0f, p);
            g_structure_builds.fetch_add(1, std::memory_order_relaxed);
            std::lock_guard<std::mutex> lock(shared.mutex);
            for (auto e = shared.alive.begin(); e != shared.alive.end();)  // forget the dead
                e = e->second.dead() ? shared.alive.erase(e) : std::next(e);
            shared.alive[key] = SharedStructures::Entry{v.majorants, v.grid, !v.grid};
        }
        cache.built[key] = v.majorants;
    }
    {
        // The data box: its volume in voxels, its sides in world units (the index axes'
        // lengths), and its mean chord.
        double box = 1.0, side[3];
        for (int a = 0; a < 3; ++a) {
            Vec3 e(0.0f, 0.0f, 0.0f);
            e[a] = 1.0f;
            const Vec3 w = v.index_to_world.vector(e);
            const double extent = std::max(0.0, double(v.majorants->data_hi()[a]) - double(v.majorants->data_lo()[a]));
            box *= extent;
            side[a] = extent * std::sqrt(double(dot(w, w)));
        }
        const double vol = side[0] * side[1] * side[2];
        const double half_surface = side[0] * side[1] + side[1] * side[2] + side[2] * side[0];
        v.mean_chord = half_surface > 0.0 && vol > 0.0 ? float(2.0 * vol / half_surface) : v.voxel_length;
        const double mean_max = box > 0.0 ? v.majorants->sum_max_volume() / box : 0.0;
        v.depth_across = double(v.coeff.sigma_t.max()) * mean_max * double(v.mean_chord);
        if (v.everywhere) {  // no chord: rays run through it to infinity
            v.mean_chord = kWorldEnd;
            v.depth_across = v.coeff.sigma_t.max() > 0.0f ? double(kInf) : 0.0;
        }
    }
    // The emission at the grid's largest value (a domain's 1), for rate_at.
    if (v.emits()) v.emitter.peak = v.emitter.at(v.majorants->global().dmax).max_abs();
    v.build_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace nimbus
