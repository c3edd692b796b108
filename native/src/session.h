// A render in progress: worker threads take tiles from a shared counter and
// publish each finished tile, so a caller (the Blender engine) can stream tiles
// into the render result while the render runs, and cancel it at any time.
#pragma once
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>
#include "integrator.h"

namespace nimbus {

struct Tile {
    int x, y, w, h;  // pixel rectangle; y counts from the top row
};
// The tiles of a render, in the order its workers take them (rows of tiles from the top;
// edges no smaller than 8 pixels).
std::vector<Tile> render_tiles(const Camera& cam, int tile_size);

// Cryptomatte's coverage of one pixel: the weight summed per volume description, in a few
// slots (Cryptomatte keeps the top ranks only; past kCryptoSlots objects in one pixel, a new
// one takes the slot of the smallest when it weighs more).
constexpr int kCryptoSlots = 8;
struct CryptoSlot {
    int32_t object = -1;
    float weight = 0.0f;
};
void add_coverage(CryptoSlot* slots, int32_t object, float weight);

// Samples a pixel takes before adaptive sampling may stop it (settings.adaptive_min_samples,
// or Cycles' automatic rule when that is 0).
int adaptive_min_samples(const Settings& st);

class Session {
public:
    // Adaptive sampling checks a pixel's convergence every this many samples (Cycles' step).
    static constexpr int kAdaptiveStep = 16;

    explicit Session(std::shared_ptr<const Scene> scene);
    ~Session();

    void start();
    // Workers see it within one camera sample (checked per sample and per path vertex).
    void cancel();
    // Wait until at least one tile finished (or the render ended, or timeout),
    // then return the finished tiles not returned before.
    std::vector<Tile> poll(double timeout_s);
    void wait();
    bool done() const { return done_; }
    bool cancelled() const { return cancelled_; }

    const Scene& scene() const { return *scene_; }
    const std::vector<Tile>& tiles() const { return tiles_; }
    // Mean radiance of a pixel rectangle in one pass over the pixel's finite
    // samples (NaN/Inf samples are dropped and not counted; a pixel without a
    // finite sample reads 0), RGBA rows top-down (Combined's alpha: 1 - the mean of
    // PathSample::transparent; the light passes' 1). A light pass the session does
    // not keep (settings.light_passes off) throws std::runtime_error.
    void read_pixels(const Tile& t, float* rgba, int pass = kCombined) const;
    // Cryptomatte (settings.cryptomatte): per pixel, kCryptoSlots pairs (description index,
    // coverage = weight / samples), by coverage, largest first; unused slots read (-1, 0).
    void read_cryptomatte(const Tile& t, float* pairs) const;
    bool has_cryptomatte() const { return !crypto_.empty(); }
    bool has_light_passes() const { return passes_ > 1; }
    Stats stats() const;
    std::vector<float> lookups_per_pixel() const;
    // Finite samples per pixel, the divisor of its mean (a farm's merge weights ranges by it).
    std::vector<uint32_t> samples_per_pixel() const;
    // Samples every pixel has received (progressive renders finish whole passes).
    int samples_done() const;
    double render_seconds() const;
    int tiles_finished() const { return tiles_finished_; }
    int threads() const { return nthreads_; }

private:
    void worker(int id);
    void render_tile(int tile, int s0, int s1, Stats& stats);
    void check_convergence(const Tile& t, int samples);
    // Adjoint-driven roulette and splitting (settings.adjoint_splitting): every worker traces
    // pre-pass paths before its first tile, the last one builds the cache; false if cancelled.
    bool prepass(Stats& stats);
    size_t tile_index(const Tile& t) const;  // the tile starting at t's corner (its lock), or tiles_.size()
    template <class T>
    std::vector<T> per_pixel(const std::vector<T>& values) const;  // a copy, tile by tile under its lock

    std::shared_ptr<const Scene> scene_;
    std::vector<Tile> tiles_;
    std::vector<float> accum_;    // RGB sums per pixel and pass (pass-major)
    std::vector<float> lookups_;  // density lookups per pixel
    std::vector<float> transparent_;  // sums of PathSample::transparent per pixel (alpha = 1 - mean)
    std::vector<float> mist_;         // sums of PathSample::mist per pixel (settings.mist_pass; Mist = 1 - mean)
    std::vector<CryptoSlot> crypto_;  // kCryptoSlots per pixel (settings.cryptomatte)
    std::vector<int> tile_samples_;
    std::vector<uint32_t> valid_;  // finite samples per pixel (the divisor of its mean)
    // One lock per tile: in progressive mode two passes of a tile may be in flight.
    std::unique_ptr<std::mutex[]> tile_locks_;
    int passes_ = kPassCount;  // passes kept in accum_ (Combined only without light passes)
    int nthreads_ = 1;
    int pass_spp_ = 1;  // samples per tile per work item in progressive mode
    int cap_ = 0;       // passes end at this many samples (sample_cap when progressive, else spp; 0: none)
    // Adaptive sampling (settings.adaptive_threshold > 0; empty otherwise): the odd samples'
    // Combined sums and counts (the half buffer of the error estimate), and which pixels stopped.
    std::vector<float> odd_;
    std::vector<uint32_t> odd_valid_;
    std::vector<uint8_t> passed_;  // checks passed in a row (under the tile's lock)
    std::unique_ptr<std::atomic<uint8_t>[]> converged_;
    std::atomic<int64_t> unconverged_{0};
    int min_samples_ = 0;

    // The pre-pass (AdjointCache): its paths in order, chunks handed out and left, and the
    // cache, set once before any tile renders (adjoint_ready_, under mutex_).
    static constexpr int kPrepassChunk = 64;  // pre-pass paths per work item
    std::vector<AdjointPath> prepass_paths_;
    std::atomic<int> prepass_next_{0}, prepass_left_{0};
    std::unique_ptr<const AdjointCache> adjoint_;
    bool adjoint_ready_ = false;
    std::condition_variable adjoint_cv_;

    std::vector<std::thread> workers_;
    std::atomic<int64_t> next_item_{0};
    std::atomic<bool> cancelled_{false};
    std::atomic<bool> done_{false};
    std::atomic<bool> out_of_time_{false};
    std::atomic<int> running_{0};
    std::atomic<int> tiles_finished_{0};

    mutable std::mutex mutex_;
    std::condition_variable cv_;
    // A tile's passes are added to accum_ in sample order (floating-point sums depend on
    // their order), so an image does not depend on which pass finished first.
    std::condition_variable commit_cv_;
    std::deque<int> finished_;
    Stats stats_;
    std::chrono::steady_clock::time_point t_start_, t_end_;
    bool started_ = false;
};

}  // namespace nimbus
