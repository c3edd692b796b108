// Random numbers as a pure function of (seed, pixel, sample): every camera sample
// owns an independent PCG32 stream, so images do not depend on the thread count
// or on the order in which tiles are rendered.
#pragma once
#include <cstdint>

namespace nimbus {

inline uint64_t splitmix64(uint64_t x) {
    x += 0x9E3779B97F4A7C15ull;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
    return x ^ (x >> 31);
}

class Rng {
public:
    Rng(uint64_t seed, uint64_t pixel, uint64_t sample) {
        uint64_t h = splitmix64(seed ^ splitmix64(pixel ^ splitmix64(sample + 0x632BE59BD9B4E019ull)));
        inc_ = (splitmix64(h + 1) << 1) | 1u;
        state_ = 0;
        next();
        state_ += h;
        next();
    }
    uint32_t next() {
        uint64_t old = state_;
        state_ = old * 6364136223846793005ull + inc_;
        uint32_t xorshifted = uint32_t(((old >> 18u) ^ old) >> 27u);
        uint32_t rot = uint32_t(old >> 59u);
        return (xorshifted >> rot) | (xorshifted << ((-rot) & 31));
    }
    // Uniform in [0, 1).
    float uniform() { return float(next() >> 8) * (1.0f / 16777216.0f); }

private:
    uint64_t state_, inc_;
};

}  // namespace nimbus
