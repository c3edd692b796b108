// Random numbers as a pure function of (seed, pixel, sample): every camera sample
// owns an independent PCG32 stream, so images do not depend on the thread count
// or on the order in which tiles are rendered.
//
// With the Sobol sampler on, the path's structured decisions (pixel and lens position,
// channel, each vertex's first free-path draw or reservoir segment's first tentative
// collision, each shadow ray's first tentative collision, light and phase directions, roulette)
// take their numbers from the pixel's own Owen-scrambled Sobol sequence instead, one
// dimension (or pair) after the other: the samples of a pixel then cover each of those
// dimensions (and each pair jointly) evenly, rather than at random. Each dimension pair
// has its own scramble and its own shuffle of the sample index (hash-based nested
// uniform scrambling, Burley 2020), so pairs are independent of each other; the first
// 2^m samples of a pixel are a (0, m, 2)-net in every pair. Everything else (the
// trackers' other draws) stays on the PCG stream.
#pragma once
#include <algorithm>
#include <cstdint>

namespace nimbus {

inline uint64_t splitmix64(uint64_t x) {
    x += 0x9E3779B97F4A7C15ull;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
    return x ^ (x >> 31);
}

namespace sobol {

inline uint32_t reverse_bits(uint32_t x) {
    x = __builtin_bswap32(x);  // the bytes (one instruction), then the bits within each
    x = ((x >> 1) & 0x55555555u) | ((x & 0x55555555u) << 1);
    x = ((x >> 2) & 0x33333333u) | ((x & 0x33333333u) << 2);
    return ((x >> 4) & 0x0F0F0F0Fu) | ((x & 0x0F0F0F0Fu) << 4);
}
// A bijection of 32-bit words in which each bit depends only on itself and the bits below
// it (an add and products with even constants carry upwards only): applied to bit-reversed
// numbers it is a nested uniform (Owen) scramble of their binary digits.
inline uint32_t permute_upwards(uint32_t x, uint32_t seed) {
    x += seed;
    x ^= x * 0x6c50b47cu;
    x ^= x * 0xb82f1e52u;
    x ^= x * 0xc7afe638u;
    x ^= x * 0x8d22f6e6u;
    return x;
}
// Owen scramble of a [0, 1) fixed-point number (bit 31 = 1/2).
inline uint32_t owen(uint32_t x, uint32_t seed) { return reverse_bits(permute_upwards(reverse_bits(x), seed)); }
// The first two dimensions of the Sobol sequence: the van der Corput sequence (dimension 0:
// reverse_bits of the index), and the dimension whose direction numbers are v_0 = 1/2,
// v_{k+1} = v_k ^ (v_k >> 1).
// dim1 is linear over the index's bits (XOR of the direction numbers of its set bits): four
// tables of 256, one per byte of the index, make it four lookups.
struct Dim1Tables {
    uint32_t t[4][256];
    Dim1Tables() {
        uint32_t v[32];
        v[0] = 1u << 31;
        for (int k = 1; k < 32; ++k) v[k] = v[k - 1] ^ (v[k - 1] >> 1);
        for (int b = 0; b < 4; ++b)
            for (int x = 0; x < 256; ++x) {
                uint32_t r = 0;
                for (int k = 0; k < 8; ++k)
                    if (x >> k & 1) r ^= v[8 * b + k];
                t[b][x] = r;
            }
    }
};
inline uint32_t dim1(uint32_t i) {
    static const Dim1Tables tables;
    const auto& t = tables.t;
    return t[0][i & 255] ^ t[1][(i >> 8) & 255] ^ t[2][(i >> 16) & 255] ^ t[3][i >> 24];
}
inline float to_unit(uint32_t x) { return float(x >> 8) * (1.0f / 16777216.0f); }  // [0, 1)

// Sample `index` of pair `pair` of the sequence of a pixel (its key): both in [0, 1); b only
// if asked for (a 1D decision takes a alone). rev_index is reverse_bits(index) (a sample's
// decisions share it).
inline void pair_at(uint64_t key, uint32_t pair, uint32_t rev_index, float& a, float* b) {
    const uint64_t k = splitmix64(key + pair);
    // Shuffling the index by an Owen scramble keeps aligned power-of-two runs of samples
    // together, so every prefix of 2^m samples is still a net.
    const uint32_t i = reverse_bits(permute_upwards(rev_index, uint32_t(k)));  // owen(index, k)
    // owen(dimension 0 of i, .): dimension 0 is the bit reversal, which the scramble's own first
    // reversal undoes.
    a = to_unit(reverse_bits(permute_upwards(i, uint32_t(k >> 32))));
    if (b) *b = to_unit(owen(dim1(i), uint32_t(splitmix64(k))));
}

}  // namespace sobol

class Rng {
public:
    // Pairs of structured dimensions per path with the Sobol sampler; later ones are random.
    static constexpr uint32_t kSobolPairs = 24;

    Rng(uint64_t seed, uint64_t pixel, uint64_t sample, bool sobol = false) {
        uint64_t h = splitmix64(seed ^ splitmix64(pixel ^ splitmix64(sample + 0x632BE59BD9B4E019ull)));
        inc_ = (splitmix64(h + 1) << 1) | 1u;
        state_ = 0;
        next();
        state_ += h;
        next();
        sobol_ = sobol;
        key_ = splitmix64(seed ^ splitmix64(pixel + 0x1B873593ull));
        rev_index_ = sobol ? sobol::reverse_bits(uint32_t(sample)) : 0u;
    }
    uint32_t next() {
        uint64_t old = state_;
        state_ = old * 6364136223846793005ull + inc_;
        uint32_t xorshifted = uint32_t(((old >> 18u) ^ old) >> 27u);
        uint32_t rot = uint32_t(old >> 59u);
        return (xorshifted >> rot) | (xorshifted << ((-rot) & 31));
    }
    // Uniform in [0, 1). A value set by prime() is returned once first.
    float uniform() {
        if (primed_) {
            primed_ = false;
            return prime_;
        }
        return sobol::to_unit(next());
    }
    // The next structured dimension pair (a 1D decision takes the first of a pair): Sobol
    // with the sampler on (its first kSobolPairs pairs), else two uniforms.
    void dims2(float& a, float& b) {
        if (sobol_ && pair_ < kSobolPairs) {
            sobol::pair_at(key_, pair_++, rev_index_, a, &b);
            return;
        }
        a = uniform(), b = uniform();
    }
    float dim1() {
        if (sobol_ && pair_ < kSobolPairs) {
            float a;
            sobol::pair_at(key_, pair_++, rev_index_, a, nullptr);
            return a;
        }
        return uniform();
    }
    // An independent random stream derived from this one's state, which stays as it is: an
    // auxiliary estimate (the Mist pass) leaves the path's own numbers unchanged.
    Rng fork(uint64_t salt) const {
        Rng r = *this;
        const uint64_t h = splitmix64(state_ ^ splitmix64(inc_ + salt));
        r.inc_ = (splitmix64(h + 1) << 1) | 1u;
        r.state_ = h;
        r.next();
        r.sobol_ = false, r.primed_ = false;
        return r;
    }
    // A discrete choice made with u = uniform() (u in [lo, lo + width) picked its option) hands
    // the rest of that number on: the next uniform() returns (u - lo) / width, uniform and as
    // well stratified as u was (a structured number then serves both decisions).
    void hand_on(float u, float lo, float width) {
        const float v = width > 0.0f ? (u - lo) / width : 0.0f;
        prime(std::min(std::max(v, 0.0f), 0x1.fffffep-1f));
    }
    // For its lifetime, the next uniform() (a tracker's first draw: its first exponential) is
    // the path's next structured number, if that draw is made at all.
    class StructuredDraw {
    public:
        explicit StructuredDraw(Rng& rng) : rng_(rng) { rng_.prime(rng_.dim1()); }
        ~StructuredDraw() { rng_.unprime(); }
        StructuredDraw(const StructuredDraw&) = delete;
        StructuredDraw& operator=(const StructuredDraw&) = delete;

    private:
        Rng& rng_;
    };

private:
    // (StructuredDraw's.) The next uniform() returns u: a structured number for a draw made deep
    // inside a tracker without threading it through every one.
    void prime(float u) { prime_ = u, primed_ = true; }
    void unprime() { primed_ = false; }  // (if the draw was not made)

    uint64_t state_, inc_;
    uint64_t key_ = 0;
    uint32_t rev_index_ = 0, pair_ = 0;  // (Sobol) the sample index, bit-reversed
    float prime_ = 0.0f;
    bool primed_ = false, sobol_ = false;
};

}  // namespace nimbus
