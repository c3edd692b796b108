// Small fixed-size math used throughout the core. Floats: the tracker works in
// index space of grids that are at most a few thousand voxels wide.
#pragma once
#include <cmath>
#include <algorithm>

namespace nimbus {

struct Vec3 {
    float x = 0, y = 0, z = 0;
    Vec3() = default;
    constexpr Vec3(float a, float b, float c) : x(a), y(b), z(c) {}
    float operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
    float& operator[](int i) { return i == 0 ? x : (i == 1 ? y : z); }
};
inline Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline Vec3 operator-(Vec3 a) { return {-a.x, -a.y, -a.z}; }
inline Vec3 operator*(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline Vec3 operator*(float s, Vec3 a) { return a * s; }
inline Vec3 operator/(Vec3 a, float s) { return a * (1.0f / s); }
inline float dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline Vec3 cross(Vec3 a, Vec3 b) {
    return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
inline float length(Vec3 a) { return std::sqrt(dot(a, a)); }
inline Vec3 normalize(Vec3 a) { return a / length(a); }

// Per-channel quantities (RGB). Kept separate from Vec3 so that positions and
// spectra cannot be mixed up by accident.
struct RGB {
    float c[3] = {0, 0, 0};
    RGB() = default;
    constexpr RGB(float r, float g, float b) : c{r, g, b} {}
    explicit constexpr RGB(float v) : c{v, v, v} {}
    float operator[](int i) const { return c[i]; }
    float& operator[](int i) { return c[i]; }
    float max() const { return std::max(c[0], std::max(c[1], c[2])); }
    float min() const { return std::min(c[0], std::min(c[1], c[2])); }
    float avg() const { return (c[0] + c[1] + c[2]) * (1.0f / 3.0f); }
    float max_abs() const { return std::max(std::abs(c[0]), std::max(std::abs(c[1]), std::abs(c[2]))); }
    bool is_grey() const { return c[0] == c[1] && c[1] == c[2]; }
    bool is_zero() const { return c[0] == 0 && c[1] == 0 && c[2] == 0; }
};
inline RGB operator+(RGB a, RGB b) { return {a[0] + b[0], a[1] + b[1], a[2] + b[2]}; }
inline RGB operator-(RGB a, RGB b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
inline RGB operator*(RGB a, RGB b) { return {a[0] * b[0], a[1] * b[1], a[2] * b[2]}; }
inline RGB operator*(RGB a, float s) { return {a[0] * s, a[1] * s, a[2] * s}; }
inline RGB operator*(float s, RGB a) { return a * s; }
inline RGB& operator+=(RGB& a, RGB b) { a = a + b; return a; }
inline RGB& operator*=(RGB& a, RGB b) { a = a * b; return a; }
inline RGB& operator*=(RGB& a, float s) { a = a * s; return a; }
// exp(-tau) per channel: the transmittance of an optical depth.
inline RGB exp_neg(RGB tau) { return {std::exp(-tau[0]), std::exp(-tau[1]), std::exp(-tau[2])}; }

// Affine map, column-vector convention: p' = M p + t (stored as 3 rows of 4).
struct Affine {
    float m[3][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}};
    Vec3 point(Vec3 p) const {
        return {m[0][0] * p.x + m[0][1] * p.y + m[0][2] * p.z + m[0][3],
                m[1][0] * p.x + m[1][1] * p.y + m[1][2] * p.z + m[1][3],
                m[2][0] * p.x + m[2][1] * p.y + m[2][2] * p.z + m[2][3]};
    }
    Vec3 vector(Vec3 v) const {
        return {m[0][0] * v.x + m[0][1] * v.y + m[0][2] * v.z,
                m[1][0] * v.x + m[1][1] * v.y + m[1][2] * v.z,
                m[2][0] * v.x + m[2][1] * v.y + m[2][2] * v.z};
    }
    Vec3 column(int j) const { return {m[0][j], m[1][j], m[2][j]}; }
    double det3() const {
        double a = m[0][0], b = m[0][1], c = m[0][2], d = m[1][0], e = m[1][1], f = m[1][2],
               g = m[2][0], h = m[2][1], i = m[2][2];
        return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
    }
    Affine operator*(const Affine& o) const {  // this ∘ o
        Affine r;
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 4; ++j) {
                double s = (j == 3) ? m[i][3] : 0.0;
                for (int k = 0; k < 3; ++k) s += double(m[i][k]) * o.m[k][j];
                r.m[i][j] = float(s);
            }
        return r;
    }
    // Inverse in double precision; the caller checks det3() != 0 first.
    Affine inverse() const {
        double a[3][3];
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) a[i][j] = m[i][j];
        double det = det3();
        double inv[3][3];
        inv[0][0] = (a[1][1] * a[2][2] - a[1][2] * a[2][1]) / det;
        inv[0][1] = (a[0][2] * a[2][1] - a[0][1] * a[2][2]) / det;
        inv[0][2] = (a[0][1] * a[1][2] - a[0][2] * a[1][1]) / det;
        inv[1][0] = (a[1][2] * a[2][0] - a[1][0] * a[2][2]) / det;
        inv[1][1] = (a[0][0] * a[2][2] - a[0][2] * a[2][0]) / det;
        inv[1][2] = (a[0][2] * a[1][0] - a[0][0] * a[1][2]) / det;
        inv[2][0] = (a[1][0] * a[2][1] - a[1][1] * a[2][0]) / det;
        inv[2][1] = (a[0][1] * a[2][0] - a[0][0] * a[2][1]) / det;
        inv[2][2] = (a[0][0] * a[1][1] - a[0][1] * a[1][0]) / det;
        Affine r;
        for (int i = 0; i < 3; ++i) {
            double t = 0;
            for (int k = 0; k < 3; ++k) {
                r.m[i][k] = float(inv[i][k]);
                t -= inv[i][k] * m[k][3];
            }
            r.m[i][3] = float(t);
        }
        return r;
    }
};

constexpr float kPi = 3.14159265358979323846f;
constexpr float kInf = INFINITY;

// Orthonormal basis around a unit vector (Duff et al. 2017).
inline void make_basis(Vec3 n, Vec3& t, Vec3& b) {
    float s = std::copysign(1.0f, n.z);
    float a = -1.0f / (s + n.z);
    float c = n.x * n.y * a;
    t = {1.0f + s * n.x * n.x * a, s * c, -s * n.x};
    b = {c, s + n.y * n.y * a, -n.y};
}

}  // namespace nimbus
