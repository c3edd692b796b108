// Triangle meshes through Embree, in two roles. A mesh domain: the closed mesh that bounds
// a medium, as Cycles bounds the volume of a mesh object with a volume material; rays find
// their stretches inside it (every crossing of the ray, by an intersection filter), and
// the segment stream clips the medium's cells to those stretches (tracking.cpp). Occluders:
// the scene's surfaces without a volume material, which Nimbus does not shade: they end
// rays and block light (black holdouts, integrator.cpp).
#pragma once
#include <algorithm>
#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>
#include "vecmath.h"

namespace nimbus {

class MeshBoundary {
public:
    // Vertices (x, y, z per vertex, world space) and triangles (three vertex indices each,
    // counter-clockwise seen from outside, as Blender orders its faces). Throws with a
    // message for indices out of range, non-finite vertices or no triangles.
    enum class Role { Domain, Occluders };
    MeshBoundary(std::vector<float> vertices, std::vector<uint32_t> triangles, Role role = Role::Domain);
    ~MeshBoundary();
    MeshBoundary(const MeshBoundary&) = delete;
    MeshBoundary& operator=(const MeshBoundary&) = delete;

    // The stretches of [tmin, tmax] of the ray o + t d (world space) that lie inside the
    // mesh, in order: where the winding number of the faces around the point is not 0.
    // Appends (t0, t1) pairs to `out`; returns the number of Embree ray casts it made.
    template <class Out>
    int inside(Vec3 o, Vec3 d, float tmin, float tmax, Out& out) const;

    // (Occluders.) The nearest face the ray o + t d meets with t in [tmin, tmax], or kInf;
    // one cast, counted in `casts`.
    float first_hit(Vec3 o, Vec3 d, float tmin, float tmax, uint64_t& casts) const;

    // (Domains.) Whether p lies inside (one cast; false outside the mesh's box without one).
    // `casts` counts the casts made.
    bool contains(Vec3 p, uint64_t& casts) const;

    Vec3 lo() const { return lo_; }
    Vec3 hi() const { return hi_; }
    // Edges not shared by exactly two triangles of opposite orientation (0: closed, and
    // consistently oriented: the inside is well defined, as for Cycles' volume stack).
    size_t open_edges() const { return open_edges_; }

    struct Hit {
        float t;
        int sign;  // +1 where the ray enters (against the face normal), -1 where it leaves
    };

private:
    // (Domains.) Every crossing of the ray o + t d, t in [0, tfar], appended to `hits` in order
    // of t, one per crossing (the faces that meet at an edge or vertex report one each).
    void crossings(Vec3 o, Vec3 d, float tfar, std::vector<Hit>& hits) const;

    std::vector<float> verts_;
    std::vector<uint32_t> tris_;
    std::vector<Vec3> normals_;  // per triangle, unnormalised (orientation only)
    Vec3 lo_, hi_;
    float tol_ = 0.0f;  // crossings the same way closer than this (plus 1e-6 |t|) are one
    size_t open_edges_ = 0;
    struct Embree;
    std::unique_ptr<Embree> rtc_;
};

template <class Out>
int MeshBoundary::inside(Vec3 o, Vec3 d, float tmin, float tmax, Out& out) const {
    // Per thread: the crossings of the current query (no allocation after the first rays).
    thread_local std::vector<Hit> hits;
    hits.clear();
    const Vec3 p0 = o + d * tmin;
    int casts = 0;
    // The winding number at p0: the crossings behind it, counted as the forward ray
    // would meet them. Zero without a cast where p0 lies outside the mesh's box.
    int winding = 0;
    bool in_box = true;
    for (int a = 0; a < 3; ++a) in_box &= p0[a] >= lo_[a] && p0[a] <= hi_[a];
    if (in_box) {
        crossings(p0, d * -1.0f, kInf, hits);
        ++casts;
        for (const Hit& h : hits) winding -= h.sign;  // the backward ray's sign is the forward one's opposite
        hits.clear();
    }
    if (!(tmax > tmin)) return casts;
    crossings(p0, d, tmax - tmin, hits);
    ++casts;
    std::sort(hits.begin(), hits.end(), [](const Hit& a, const Hit& b) { return a.t < b.t; });
    float start = tmin;
    for (size_t i = 0; i < hits.size(); ++i) {
        const float t = tmin + hits[i].t;
        const bool was = winding != 0;
        winding += hits[i].sign;
        const bool now = winding != 0;
        if (!was && now) start = t;
        if (was && !now && t > start) out.push_back({start, t});
    }
    if (winding != 0 && tmax > start) out.push_back({start, tmax});
    return casts;
}

}  // namespace nimbus
