// The world: a constant colour, or an equirectangular environment map (Cycles'
// Environment Texture: u = (pi - atan2(d.y, d.x)) / 2pi, v = 1 - acos(d.z) / pi,
// bilinear with repeat, rows bottom-up as Blender stores them), importance-
// sampled by luminance x sin(theta) on cells finer than the pixels.
#pragma once
#include <algorithm>
#include <vector>
#include "vecmath.h"

namespace nimbus {

class EnvironmentMap {
public:
    EnvironmentMap() = default;
    // rgb: height x width x 3, row 0 at the bottom (v = 0), already times the strength.
    EnvironmentMap(int width, int height, std::vector<float> rgb) : w_(width), h_(height), rgb_(std::move(rgb)) {
        // Importance is tabulated on cells finer than the pixels, about 1024 across (Cycles'
        // default sampling-map resolution): the bilinear filter spreads a bright pixel (a
        // sun) into its neighbours, and a table of the pixels themselves would sample that
        // spill by the neighbours' dark weights (noise). With k >= 2 cells per pixel and axis
        // (a power of two), each cell lies inside one bilinear patch, whose mean over the
        // cell is its value at the cell's centre; with k = 1 (maps about 1024 wide and more)
        // a pixel's cell takes the filter's exact mean over the pixel (1/8, 3/4, 1/8 per
        // axis). Cells get luminance x sin(theta). Black cells get no samples although the
        // filter may reach into them: the integrator mixes this with phase sampling (MIS),
        // whose pdf is never zero.
        int k = 1;
        while (double(k) * w_ < 1024.0 && 4.0 * double(k) * k * w_ * h_ <= double(kMaxCells)) k *= 2;
        mw_ = k * w_, mh_ = k * h_;
        cdf_cond_.assign(size_t(mw_) * mh_, 0.0f);
        cdf_marg_.assign(size_t(mh_), 0.0f);
        row_sum_.assign(size_t(mh_), 0.0f);
        std::vector<float> lum(static_cast<size_t>(w_) * h_);  // per pixel (linear: filters commute with it)
        for (size_t i = 0; i < lum.size(); ++i) {
            const float* p = &rgb_[i * 3];
            lum[i] = std::max(0.0f, 0.2126f * p[0] + 0.7152f * p[1] + 0.0722f * p[2]);
        }
        auto lum_at = [&](size_t i) { return lum[i]; };
        std::vector<float> row(static_cast<size_t>(mw_));
        double total = 0.0;
        for (int y = 0; y < mh_; ++y) {
            const float v = (y + 0.5f) / mh_;
            if (k == 1) {
                for (int x = 0; x < mw_; ++x) {
                    float acc = 0.0f;
                    for (int j = -1; j <= 1; ++j)
                        for (int i = -1; i <= 1; ++i) acc += kTap[i + 1] * kTap[j + 1] * lum[wrap(x + i, y + j)];
                    row[x] = acc;
                }
            } else {
                for (int x = 0; x < mw_; ++x) row[x] = bilinear<float>((x + 0.5f) / mw_, v, lum_at);
            }
            const float s = std::sin(kPi * (1.0f - v));
            double acc = 0.0;
            for (int x = 0; x < mw_; ++x) {
                acc += double(row[x]) * s;
                cdf_cond_[size_t(y) * mw_ + x] = float(acc);
            }
            row_sum_[y] = float(acc);
            total += acc;
            cdf_marg_[y] = float(total);
        }
        total_ = float(total);
    }
    bool empty() const { return rgb_.empty(); }

    RGB eval(Vec3 d) const {
        float u, v;
        to_uv(d, u, v);
        return eval_uv(u, v);
    }

    // Direction with probability proportional to the cells' weights; false if the map is black.
    bool sample(float u1, float u2, Vec3& d, float& pdf) const {
        if (!(total_ > 0.0f)) return false;
        const float* mb = cdf_marg_.data();
        int y = int(std::upper_bound(mb, mb + mh_, u1 * total_) - mb);
        y = std::min(y, mh_ - 1);
        const float* cb = &cdf_cond_[size_t(y) * mw_];
        int x = int(std::upper_bound(cb, cb + mw_, u2 * row_sum_[y]) - cb);
        x = std::min(x, mw_ - 1);
        // Reuse the leftover of u2 within the cell for position; u1's for the row.
        const float lo_y = y > 0 ? mb[y - 1] : 0.0f, lo_x = x > 0 ? cb[x - 1] : 0.0f;
        const float py = mb[y] - lo_y, px = cb[x] - lo_x;
        const float jy = py > 0 ? std::min(std::max((u1 * total_ - lo_y) / py, 0.0f), 1.0f) : 0.5f;
        const float jx = px > 0 ? std::min(std::max((u2 * row_sum_[y] - lo_x) / px, 0.0f), 1.0f) : 0.5f;
        const float u = (x + jx) / mw_, v = (y + jy) / mh_;
        d = from_uv(u, v);
        pdf = this->pdf(d);
        return pdf > 0.0f;
    }

    float pdf(Vec3 d) const {
        if (!(total_ > 0.0f)) return 0.0f;
        float u, v;
        to_uv(d, u, v);
        const int x = std::min(std::max(int(u * mw_), 0), mw_ - 1), y = std::min(std::max(int(v * mh_), 0), mh_ - 1);
        const float* cb = &cdf_cond_[size_t(y) * mw_];
        const float p = cb[x] - (x > 0 ? cb[x - 1] : 0.0f);  // luminance x sin(theta) of the cell
        const float sin_theta = std::sqrt(std::max(0.0f, 1.0f - d.z * d.z));
        if (!(sin_theta > 0.0f)) return 0.0f;
        return p / total_ * float(mw_) * float(mh_) / (2.0f * kPi * kPi * sin_theta);
    }

    size_t bytes() const { return (rgb_.size() + cdf_cond_.size() + cdf_marg_.size() + row_sum_.size()) * 4; }

private:
    static constexpr double kMaxCells = double(1 << 22);  // importance cells at most (16 MB of tables)
    static constexpr float kTap[3] = {0.125f, 0.75f, 0.125f};

    RGB eval_uv(float u, float v) const {
        return bilinear<RGB>(u, v, [&](size_t i) { return RGB(rgb_[i * 3], rgb_[i * 3 + 1], rgb_[i * 3 + 2]); });
    }
    // The bilinear filter at (u, v) of per-pixel values, value(pixel index).
    template <class T, class F>
    T bilinear(float u, float v, const F& value) const {
        const float fx = u * w_ - 0.5f, fy = v * h_ - 0.5f;
        const int x0 = int(std::floor(fx)), y0 = int(std::floor(fy));
        const float tx = fx - x0, ty = fy - y0;
        T r(0.0f);
        for (int j = 0; j < 2; ++j)
            for (int i = 0; i < 2; ++i) r += value(wrap(x0 + i, y0 + j)) * ((i ? tx : 1.0f - tx) * (j ? ty : 1.0f - ty));
        return r;
    }
    static void to_uv(Vec3 d, float& u, float& v) {
        u = (kPi - std::atan2(d.y, d.x)) / (2.0f * kPi);
        v = 1.0f - std::acos(std::min(std::max(d.z, -1.0f), 1.0f)) / kPi;
    }
    static Vec3 from_uv(float u, float v) {
        const float phi = kPi - 2.0f * kPi * u, theta = kPi * (1.0f - v);
        const float s = std::sin(theta);
        return Vec3{s * std::cos(phi), s * std::sin(phi), std::cos(theta)};
    }
    size_t wrap(int x, int y) const {  // pixel (x, y)'s index, repeating in both directions
        x %= w_;
        if (x < 0) x += w_;
        y %= h_;
        if (y < 0) y += h_;
        return size_t(y) * w_ + size_t(x);
    }

    int w_ = 0, h_ = 0;    // the image
    int mw_ = 0, mh_ = 0;  // the importance cells
    std::vector<float> rgb_, cdf_cond_, cdf_marg_, row_sum_;
    float total_ = 0.0f;
};

}  // namespace nimbus
