#include "session.h"
#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace nimbus {

void add_coverage(CryptoSlot* slots, int32_t object, float weight) {
    if (object < 0 || !(weight != 0.0f)) return;
    int smallest = 0;
    for (int i = 0; i < kCryptoSlots; ++i) {
        if (slots[i].object == object || slots[i].object < 0) {
            slots[i].object = object;
            slots[i].weight += weight;
            return;
        }
        if (slots[i].weight < slots[smallest].weight) smallest = i;
    }
    if (weight > slots[smallest].weight) slots[smallest] = {object, weight};
}

std::vector<Tile> render_tiles(const Camera& cam, int tile_size) {
    const int ts = std::max(8, tile_size);
    std::vector<Tile> tiles;
    for (int y = 0; y < cam.height; y += ts)
        for (int x = 0; x < cam.width; x += ts) tiles.push_back({x, y, std::min(ts, cam.width - x), std::min(ts, cam.height - y)});
    return tiles;
}

Session::Session(std::shared_ptr<const Scene> scene) : scene_(std::move(scene)) {
    const Camera& cam = scene_->camera;
    tiles_ = render_tiles(cam, scene_->settings.tile_size);
    passes_ = scene_->settings.denoising_passes ? kPassCount : scene_->settings.light_passes ? kLightPassCount : 1;
    accum_.assign(size_t(cam.width) * cam.height * 3 * passes_, 0.0f);
    lookups_.assign(size_t(cam.width) * cam.height, 0.0f);
    valid_.assign(size_t(cam.width) * cam.height, 0u);
    transparent_.assign(size_t(cam.width) * cam.height, 0.0f);
    if (scene_->settings.mist_pass) mist_.assign(size_t(cam.width) * cam.height, 0.0f);
    if (scene_->settings.cryptomatte) crypto_.assign(size_t(cam.width) * cam.height * kCryptoSlots, CryptoSlot());
    tile_samples_.assign(tiles_.size(), 0);
    tile_locks_.reset(new std::mutex[tiles_.size()]);
    const Settings& st = scene_->settings;
    cap_ = st.time_limit > 0.0 ? st.sample_cap : st.spp;
    if (st.adaptive_threshold > 0.0) {
        const size_t n = size_t(cam.width) * cam.height;
        odd_.assign(n * 3, 0.0f);
        odd_valid_.assign(n, 0u);
        passed_.assign(n, 0);
        converged_.reset(new std::atomic<uint8_t>[n]);
        for (size_t i = 0; i < n; ++i) converged_[i].store(0, std::memory_order_relaxed);
        unconverged_ = int64_t(n);
        min_samples_ = adaptive_min_samples(st);
    }
    unsigned hw = std::max(1u, std::thread::hardware_concurrency());
    nthreads_ = scene_->settings.threads > 0 ? scene_->settings.threads : int(hw);
    if (st.adjoint_splitting) {
        prepass_paths_.resize(size_t(AdjointCache::kPrepassSide) * AdjointCache::kPrepassSide);
        prepass_left_ = int(prepass_paths_.size()) / kPrepassChunk;
    }
}

Session::~Session() {
    cancel();
    wait();
}

void Session::start() {
    if (started_) return;
    started_ = true;
    t_start_ = std::chrono::steady_clock::now();
    running_ = nthreads_;
    for (int i = 0; i < nthreads_; ++i) workers_.emplace_back(&Session::worker, this, i);
}

void Session::cancel() {
    cancelled_ = true;
    // Under the lock, so that a poll() about to wait cannot miss the wake-up.
    std::lock_guard<std::mutex> lock(mutex_);
    cv_.notify_all();
    commit_cv_.notify_all();
    adjoint_cv_.notify_all();
}

bool Session::prepass(Stats& stats) {
    // Path i goes through cell (i mod side, i / side) of a grid over the image, on numbers of
    // its own from the seed alone: the cache is the same for every thread count and sample range.
    const int side = AdjointCache::kPrepassSide;
    constexpr int chunks = AdjointCache::kPrepassSide * AdjointCache::kPrepassSide / kPrepassChunk;
    Stats own;  // its lookups and events count; its paths are not camera samples
    for (int ch; (ch = prepass_next_++) < chunks;) {
        for (int i = ch * kPrepassChunk; i < (ch + 1) * kPrepassChunk && !cancelled_; ++i) {
            Rng rng(scene_->settings.seed ^ 0x41444A4F494E54ull, uint64_t(i), 0, false);
            float ju, jv;
            rng.dims2(ju, jv);
            AdjointPath& p = prepass_paths_[size_t(i)];
            trace_camera_sample(*scene_, (float(i % side) + ju) / side, (float(i / side) + jv) / side, rng, own,
                                &cancelled_, nullptr, &p);
            if (!std::isfinite(p.value) || !std::isfinite(p.seen))  // as the render drops such samples
                p.value = p.seen = 0.0f, p.vertices.clear();
        }
        if (--prepass_left_ == 0) {
            auto cache = std::make_unique<const AdjointCache>(prepass_paths_);
            std::vector<AdjointPath>().swap(prepass_paths_);
            std::lock_guard<std::mutex> lock(mutex_);
            adjoint_ = std::move(cache);
            adjoint_ready_ = true;
            adjoint_cv_.notify_all();
        }
    }
    own.paths = 0;
    stats.add(own);
    std::unique_lock<std::mutex> lock(mutex_);
    adjoint_cv_.wait(lock, [&] { return adjoint_ready_ || cancelled_.load(); });
    return !cancelled_;
}

void Session::wait() {
    for (auto& t : workers_)
        if (t.joinable()) t.join();
}

void Session::render_tile(int tile, int s0, int s1, Stats& stats) {
    const Tile& t = tiles_[tile];
    const Camera& cam = scene_->camera;
    const uint64_t seed = scene_->settings.seed;
    // Render into a local buffer and commit it whole, so a cancelled tile never
    // leaves half a pass in the image.
    const size_t npix = size_t(t.w) * t.h;
    const bool adaptive = converged_ != nullptr;
    const int first = s0 - scene_->settings.sample_offset;  // samples this tile has before this pass
    auto wait_turn = [&] {
        // Wait for the tile's earlier passes. A time limit may drop a claimed pass, so it
        // ends the wait too. False: cancelled.
        std::unique_lock<std::mutex> lock(mutex_);
        commit_cv_.wait(lock, [&] { return tile_samples_[tile] == first || cancelled_ || out_of_time_; });
        return !cancelled_;
    };
    // Adaptive sampling: a pass renders only after the tile's earlier passes decided which
    // pixels converged, so which pixels sample never depends on timing.
    if (adaptive && !wait_turn()) return;
    std::vector<float> sums(npix * 3 * kPassCount, 0.0f), looks(npix, 0.0f), odd(adaptive ? npix * 3 : 0, 0.0f),
        trans(npix, 0.0f), mist(mist_.empty() ? 0 : npix, 0.0f);
    std::vector<CryptoSlot> crypto(crypto_.empty() ? 0 : npix * kCryptoSlots);
    std::vector<uint32_t> valid(npix, 0u), odd_valid(adaptive ? npix : 0, 0u);
    for (int y = t.y; y < t.y + t.h; ++y) {
        for (int x = t.x; x < t.x + t.w; ++x) {
            const uint64_t pixel = uint64_t(y) * cam.width + x;
            const size_t local = size_t(y - t.y) * t.w + (x - t.x);
            if (adaptive && converged_[pixel].load(std::memory_order_relaxed)) continue;
            uint64_t lookups_before = stats.lookups;
            for (int s = s0; s < s1; ++s) {
                // Per sample (a relaxed load): cancel latency is one sample, not one pixel's samples.
                if (cancelled_.load(std::memory_order_relaxed)) return;
                Rng rng(seed, pixel, uint64_t(s), scene_->settings.sobol);
                // Box filter of one pixel: uniform jitter inside the pixel.
                float ju, jv;
                rng.dims2(ju, jv);
                float u = (x + ju) / cam.width;
                float v = (y + jv) / cam.height;
                PathSample ps = trace_camera_sample(*scene_, u, v, rng, stats, &cancelled_, adjoint_.get());
                bool finite = true;
                for (int p = 0; p < kPassCount; ++p)
                    for (int c = 0; c < 3; ++c) finite = finite && std::isfinite(ps.L[p][c]);
                finite = finite && std::isfinite(ps.transparent) && std::isfinite(ps.mist) &&
                         std::isfinite(ps.crypto_w);
                if (!finite) {
                    ++stats.nonfinite;  // never let one bad sample poison a pixel, nor count towards its mean
                    continue;
                }
                ++valid[local];
                for (int p = 0; p < kPassCount; ++p)
                    for (int c = 0; c < 3; ++c) sums[(p * npix + local) * 3 + c] += ps.L[p][c];
                trans[local] += ps.transparent;
                if (!mist.empty()) mist[local] += ps.mist;
                if (!crypto.empty()) add_coverage(&crypto[local * kCryptoSlots], ps.crypto, ps.crypto_w);
                if (adaptive && (s & 1)) {  // the half buffer of the error estimate: odd samples
                    ++odd_valid[local];
                    for (int c = 0; c < 3; ++c) odd[local * 3 + c] += ps.L[kCombined][c];
                }
            }
            looks[local] = float(stats.lookups - lookups_before);
        }
    }
    // Passes are added in sample order (rarely a wait: only when a later pass of the tile
    // finished first).
    if (!adaptive && !wait_turn()) return;
    std::lock_guard<std::mutex> tile_lock(tile_locks_[tile]);
    for (int y = 0; y < t.h; ++y)
        for (int x = 0; x < t.w; ++x) {
            const size_t pixel = size_t(t.y + y) * cam.width + (t.x + x);
            const size_t local = size_t(y) * t.w + x;
            const size_t image = size_t(cam.width) * cam.height;
            for (int p = 0; p < passes_; ++p)
                for (int c = 0; c < 3; ++c) accum_[(p * image + pixel) * 3 + c] += sums[(p * npix + local) * 3 + c];
            lookups_[pixel] += looks[local];
            transparent_[pixel] += trans[local];
            if (!mist_.empty()) mist_[pixel] += mist[local];
            if (!crypto_.empty())
                for (int k = 0; k < kCryptoSlots; ++k)
                    add_coverage(&crypto_[pixel * kCryptoSlots], crypto[local * kCryptoSlots + k].object,
                                 crypto[local * kCryptoSlots + k].weight);
            valid_[pixel] += valid[local];
            if (adaptive) {
                for (int c = 0; c < 3; ++c) odd_[pixel * 3 + c] += odd[local * 3 + c];
                odd_valid_[pixel] += odd_valid[local];
            }
        }
    if (adaptive) check_convergence(t, first + (s1 - s0));
    {
        std::lock_guard<std::mutex> lock(mutex_);
        tile_samples_[tile] += s1 - s0;
    }
    commit_cv_.notify_all();
}

void Session::worker(int) {
    const Settings& st = scene_->settings;
    const int64_t ntiles = int64_t(tiles_.size());
    const bool progressive = st.time_limit > 0.0;
    const bool adaptive = converged_ != nullptr;
    // Adaptive renders go in passes too: a pixel's convergence is checked between them.
    const int step = progressive ? pass_spp_ : kAdaptiveStep;
    Stats stats;
    const bool ready = !st.adjoint_splitting || prepass(stats);
    for (; ready;) {
        if (cancelled_ || out_of_time_) break;
        if (adaptive && unconverged_.load() == 0) break;  // every pixel converged: the render is done
        int64_t item = next_item_++;
        int tile, s0, s1;
        if (progressive || adaptive) {
            // Pass p renders samples [p*k, (p+1)*k) of every tile; passes never
            // start after the time limit, so each pixel gets whole passes
            // (tiles of the pass in flight may get one more than others).
            int64_t pass = item / ntiles;
            double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start_).count();
            if (progressive && pass > 0 && elapsed >= st.time_limit) {
                {
                    std::lock_guard<std::mutex> lock(mutex_);
                    out_of_time_ = true;
                }
                commit_cv_.notify_all();
                break;
            }
            tile = int(item % ntiles);
            s0 = int(pass) * step;
            s1 = s0 + step;
            // At the cap the render ends: every pixel has exactly that many samples, the same
            // image whatever the timing (a viewport stops at its target without wasted passes).
            if (cap_ > 0) {
                if (s0 >= cap_) break;
                s1 = std::min(s1, cap_);
            }
        } else {
            if (item >= ntiles) break;
            tile = int(item);
            s0 = 0;
            s1 = st.spp;
        }
        s0 += st.sample_offset;  // sample indices, so ranges of one seed merge exactly
        s1 += st.sample_offset;
        render_tile(tile, s0, s1, stats);
        if (cancelled_) break;
        {
            std::lock_guard<std::mutex> lock(mutex_);
            stats_.add(stats);
            stats = Stats();
            finished_.push_back(tile);
        }
        ++tiles_finished_;
        cv_.notify_all();
    }
    {
        std::lock_guard<std::mutex> lock(mutex_);
        stats_.add(stats);
        if (--running_ == 0) {
            done_ = true;
            t_end_ = std::chrono::steady_clock::now();
        }
    }
    cv_.notify_all();
}

std::vector<Tile> Session::poll(double timeout_s) {
    std::unique_lock<std::mutex> lock(mutex_);
    cv_.wait_for(lock, std::chrono::duration<double>(std::max(0.0, timeout_s)),
                 [&] { return !finished_.empty() || done_.load() || !started_ || cancelled_.load(); });
    std::vector<Tile> out;
    // A progressive render may finish a tile several times; report it once per poll.
    std::vector<char> seen(tiles_.size(), 0);
    while (!finished_.empty()) {
        int t = finished_.front();
        finished_.pop_front();
        if (!seen[t]) out.push_back(tiles_[t]);
        seen[t] = 1;
    }
    return out;
}

size_t Session::tile_index(const Tile& t) const {
    size_t idx = 0;
    while (idx < tiles_.size() && !(tiles_[idx].x == t.x && tiles_[idx].y == t.y)) ++idx;
    return idx;  // tiles_.size(): no tile starts at t's corner
}

void Session::read_pixels(const Tile& t, float* rgba, int pass) const {
    if (pass == kMistPass && mist_.empty()) throw std::runtime_error("this session keeps no Mist pass (settings.mist_pass is off)");
    if (pass != kMistPass && (pass < 0 || pass >= passes_))
        throw std::runtime_error(pass >= kLightPassCount
                                     ? "this session keeps no denoising passes (settings.denoising_passes is off)"
                                     : "this session keeps no light passes (settings.light_passes is off)");
    const int width = scene_->camera.width;
    const size_t offset = pass == kMistPass ? 0 : size_t(pass) * width * scene_->camera.height * 3;
    const size_t idx = tile_index(t);
    if (idx == tiles_.size()) return;
    std::lock_guard<std::mutex> tile_lock(tile_locks_[idx]);
    for (int y = 0; y < t.h; ++y)
        for (int x = 0; x < t.w; ++x) {
            const size_t pixel = size_t(t.y + y) * width + (t.x + x);
            const uint32_t n = valid_[pixel];
            const float inv = n > 0 ? 1.0f / float(n) : 0.0f;
            float* o = &rgba[(size_t(y) * t.w + x) * 4];
            if (pass == kMistPass) {  // 1 - the mean accumulation, as Cycles' film reads it (1: no mist seen)
                o[0] = o[1] = o[2] = n > 0 ? 1.0f - mist_[pixel] * inv : 1.0f;
                o[3] = 1.0f;
                continue;
            }
            const float* a = &accum_[offset + pixel * 3];
            o[0] = a[0] * inv;
            o[1] = a[1] * inv;
            o[2] = a[2] * inv;
            // Combined's alpha: 1 - what was seen straight through to a holdout or a transparent
            // background (1 without either, and for a pixel without samples).
            o[3] = pass == kCombined ? 1.0f - transparent_[pixel] * inv : 1.0f;
        }
}

void Session::read_cryptomatte(const Tile& t, float* pairs) const {
    if (crypto_.empty()) throw std::runtime_error("this session keeps no Cryptomatte (settings.cryptomatte is off)");
    const int width = scene_->camera.width;
    const size_t idx = tile_index(t);
    std::unique_lock<std::mutex> tile_lock;
    if (idx < tiles_.size()) tile_lock = std::unique_lock<std::mutex>(tile_locks_[idx]);
    for (int y = 0; y < t.h; ++y)
        for (int x = 0; x < t.w; ++x) {
            const size_t pixel = size_t(t.y + y) * width + (t.x + x);
            const uint32_t n = valid_[pixel];
            CryptoSlot s[kCryptoSlots];
            std::copy(&crypto_[pixel * kCryptoSlots], &crypto_[pixel * kCryptoSlots] + kCryptoSlots, s);
            std::stable_sort(s, s + kCryptoSlots, [](const CryptoSlot& a, const CryptoSlot& b) {
                return (a.object >= 0) != (b.object >= 0) ? a.object >= 0 : a.weight > b.weight;
            });
            float* o = &pairs[(size_t(y) * t.w + x) * kCryptoSlots * 2];
            for (int k = 0; k < kCryptoSlots; ++k) {
                o[2 * k] = float(s[k].object);
                o[2 * k + 1] = s[k].object >= 0 && n > 0 ? s[k].weight / float(n) : 0.0f;
            }
        }
}

Stats Session::stats() const {
    Stats s;
    {
        std::lock_guard<std::mutex> lock(mutex_);
        s = stats_;
    }
    // Pixels of tiles that received samples, none of them finite.
    s.empty_pixels = 0;
    const int width = scene_->camera.width;
    for (size_t i = 0; i < tiles_.size(); ++i) {
        std::lock_guard<std::mutex> tile_lock(tile_locks_[i]);
        int n;
        {
            std::lock_guard<std::mutex> lock(mutex_);
            n = tile_samples_[i];
        }
        if (n == 0) continue;
        const Tile& t = tiles_[i];
        for (int y = t.y; y < t.y + t.h; ++y)
            for (int x = t.x; x < t.x + t.w; ++x) s.empty_pixels += valid_[size_t(y) * width + x] == 0;
    }
    return s;
}

int adaptive_min_samples(const Settings& st) {
    if (st.adaptive_min_samples > 0) return st.adaptive_min_samples;
    // Cycles' automatic rule: threshold 0.1 -> 32, 0.01 -> 64, 0.001 -> 128 samples.
    return std::max(4, int(std::ceil(16.0 / std::pow(st.adaptive_threshold, 0.3))));
}

void Session::check_convergence(const Tile& t, int samples) {
    // Called with the tile's lock held, after its pass was added. Cycles' test, every
    // kAdaptiveStep samples from the minimum on: with I the pixel's mean and A the mean of its
    // odd samples, error = sum_c |I_c - A_c| / (1e-4 + sqrt(sum_c I_c)) < threshold.
    const Settings& st = scene_->settings;
    if (samples < min_samples_ || (samples % kAdaptiveStep != 0 && samples != cap_)) return;
    const int width = scene_->camera.width;
    const float threshold = float(st.adaptive_threshold);
    // Each pixel by its own samples alone (Cycles also keeps a pixel sampling while a neighbour
    // does; here that would tie a pixel to its tile's borders and timing).
    for (int y = 0; y < t.h; ++y)
        for (int x = 0; x < t.w; ++x) {
            const size_t p = size_t(t.y + y) * width + (t.x + x);
            if (converged_[p].load(std::memory_order_relaxed)) continue;
            const uint32_t n = valid_[p], m = odd_valid_[p];
            if (n == 0 || m == 0) continue;
            float diff = 0, intensity = 0;
            for (int c = 0; c < 3; ++c) {
                const float I = accum_[p * 3 + c] / float(n), A = odd_[p * 3 + c] / float(m);
                diff += std::fabs(I - A);
                intensity += I;
            }
            // (Cycles: above a brightness of 1 the error is measured relative to it, not its root.)
            const float norm = intensity < 1.0f ? std::sqrt(std::max(0.0f, intensity)) : intensity;
            // Stopped only after passing two checks in a row: one pass can come from a chance
            // agreement of the two halves (Cycles' neighbour filter guards against it there).
            uint8_t& passed = passed_[p];
            passed = diff / (1e-4f + norm) < threshold ? uint8_t(passed + 1) : uint8_t(0);
            if (passed >= 2) {
                converged_[p].store(1, std::memory_order_relaxed);
                --unconverged_;
            }
        }
}

template <class T>
std::vector<T> Session::per_pixel(const std::vector<T>& values) const {
    std::vector<T> out(values.size());
    for (size_t i = 0; i < tiles_.size(); ++i) {
        std::lock_guard<std::mutex> tile_lock(tile_locks_[i]);  // (a tile being committed is read whole)
        const Tile& t = tiles_[i];
        for (int y = t.y; y < t.y + t.h; ++y)
            for (int x = t.x; x < t.x + t.w; ++x) {
                size_t p = size_t(y) * scene_->camera.width + x;
                out[p] = values[p];
            }
    }
    return out;
}

std::vector<uint32_t> Session::samples_per_pixel() const { return per_pixel(valid_); }

std::vector<float> Session::lookups_per_pixel() const { return per_pixel(lookups_); }

int Session::samples_done() const {
    std::lock_guard<std::mutex> lock(mutex_);
    int n = tile_samples_.empty() ? 0 : tile_samples_[0];
    for (int s : tile_samples_) n = std::min(n, s);
    return n;
}

double Session::render_seconds() const {
    auto end = done_ ? t_end_ : std::chrono::steady_clock::now();
    return started_ ? std::chrono::duration<double>(end - t_start_).count() : 0.0;
}

}  // namespace nimbus
