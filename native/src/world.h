// The world: a constant colour, or an equirectangular environment map (Cycles'
// Environment Texture: u = (pi - atan2(d.y, d.x)) / 2pi, v = 1 - acos(d.z) / pi,
// bilinear with repeat, rows bottom-up as Blender stores them), importance-
// sampled by pixel luminance x sin(theta).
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
        // Luminance x sin(theta) per pixel. Black pixels get no samples although
        // the bilinear filter may reach into them: the integrator mixes this with
        // phase sampling (one-sample MIS), whose pdf is never zero.
        cdf_cond_.assign(size_t(w_) * h_, 0.0f);
        cdf_marg_.assign(size_t(h_), 0.0f);
        row_sum_.assign(size_t(h_), 0.0f);
        double total = 0.0;
        for (int y = 0; y < h_; ++y) {
            const float theta = kPi * (1.0f - (y + 0.5f) / h_);
            const float s = std::sin(theta);
            double acc = 0.0;
            for (int x = 0; x < w_; ++x) {
                const float* p = &rgb_[(size_t(y) * w_ + x) * 3];
                const float lum = std::max(0.0f, 0.2126f * p[0] + 0.7152f * p[1] + 0.0722f * p[2]);
                acc += double(lum) * s;
                cdf_cond_[size_t(y) * w_ + x] = float(acc);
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
        const float fx = u * w_ - 0.5f, fy = v * h_ - 0.5f;
        const int x0 = int(std::floor(fx)), y0 = int(std::floor(fy));
        const float tx = fx - x0, ty = fy - y0;
        RGB r(0.0f);
        for (int j = 0; j < 2; ++j)
            for (int i = 0; i < 2; ++i) {
                const float wgt = (i ? tx : 1.0f - tx) * (j ? ty : 1.0f - ty);
                const float* p = texel(x0 + i, y0 + j);
                r += RGB(p[0], p[1], p[2]) * wgt;
            }
        return r;
    }

    // Direction with probability proportional to the pixel weights; false if the map is black.
    bool sample(float u1, float u2, Vec3& d, float& pdf) const {
        if (!(total_ > 0.0f)) return false;
        const float* mb = cdf_marg_.data();
        int y = int(std::upper_bound(mb, mb + h_, u1 * total_) - mb);
        y = std::min(y, h_ - 1);
        const float* cb = &cdf_cond_[size_t(y) * w_];
        int x = int(std::upper_bound(cb, cb + w_, u2 * row_sum_[y]) - cb);
        x = std::min(x, w_ - 1);
        // Reuse the leftover of u2 within the pixel for position; u1's for the row.
        const float lo_y = y > 0 ? mb[y - 1] : 0.0f, lo_x = x > 0 ? cb[x - 1] : 0.0f;
        const float py = mb[y] - lo_y, px = cb[x] - lo_x;
        const float jy = py > 0 ? std::min(std::max((u1 * total_ - lo_y) / py, 0.0f), 1.0f) : 0.5f;
        const float jx = px > 0 ? std::min(std::max((u2 * row_sum_[y] - lo_x) / px, 0.0f), 1.0f) : 0.5f;
        const float u = (x + jx) / w_, v = (y + jy) / h_;
        d = from_uv(u, v);
        pdf = this->pdf(d);
        return pdf > 0.0f;
    }

    float pdf(Vec3 d) const {
        if (!(total_ > 0.0f)) return 0.0f;
        float u, v;
        to_uv(d, u, v);
        const int x = std::min(std::max(int(u * w_), 0), w_ - 1), y = std::min(std::max(int(v * h_), 0), h_ - 1);
        const float* cb = &cdf_cond_[size_t(y) * w_];
        const float p = cb[x] - (x > 0 ? cb[x - 1] : 0.0f);  // luminance x sin(theta) of the pixel
        const float sin_theta = std::sqrt(std::max(0.0f, 1.0f - d.z * d.z));
        if (!(sin_theta > 0.0f)) return 0.0f;
        return p / total_ * float(w_) * float(h_) / (2.0f * kPi * kPi * sin_theta);
    }

    size_t bytes() const { return (rgb_.size() + cdf_cond_.size() + cdf_marg_.size() + row_sum_.size()) * 4; }

private:
    static void to_uv(Vec3 d, float& u, float& v) {
        u = (kPi - std::atan2(d.y, d.x)) / (2.0f * kPi);
        v = 1.0f - std::acos(std::min(std::max(d.z, -1.0f), 1.0f)) / kPi;
    }
    static Vec3 from_uv(float u, float v) {
        const float phi = kPi - 2.0f * kPi * u, theta = kPi * (1.0f - v);
        const float s = std::sin(theta);
        return Vec3{s * std::cos(phi), s * std::sin(phi), std::cos(theta)};
    }
    const float* texel(int x, int y) const {  // repeat in both directions
        x %= w_;
        if (x < 0) x += w_;
        y %= h_;
        if (y < 0) y += h_;
        return &rgb_[(size_t(y) * w_ + x) * 3];
    }

    int w_ = 0, h_ = 0;
    std::vector<float> rgb_, cdf_cond_, cdf_marg_, row_sum_;
    float total_ = 0.0f;
};

}  // namespace nimbus
