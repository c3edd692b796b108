// Mesh domains through Embree (see mesh_boundary.h).
#include "mesh_boundary.h"

#include <embree3/rtcore.h>

#include <cmath>
#include <mutex>
#include <stdexcept>
#include <unordered_map>

namespace nimbus {
namespace {

// One Embree device for the process (created on first use; its scenes are independent).
RTCDevice device() {
    static std::once_flag once;
    static RTCDevice dev = nullptr;
    std::call_once(once, [] {
        dev = rtcNewDevice("verbose=0");
        if (!dev) throw std::runtime_error("Embree could not create a device (error " +
                                           std::to_string(int(rtcGetDeviceError(nullptr))) + ")");
    });
    return dev;
}

// The context a cast passes to its filter: where the crossings go.
struct CastContext {
    RTCIntersectContext ctx;  // first: Embree hands the filter a pointer to it
    const std::vector<Vec3>* normals;
    Vec3 d;
    std::vector<MeshBoundary::Hit>* hits;
};

// A ray o + t d, t in [tnear, tfar], with no hit yet.
RTCRayHit ray_hit(Vec3 o, Vec3 d, float tnear, float tfar) {
    RTCRayHit rh;
    rh.ray.org_x = o.x, rh.ray.org_y = o.y, rh.ray.org_z = o.z;
    rh.ray.dir_x = d.x, rh.ray.dir_y = d.y, rh.ray.dir_z = d.z;
    rh.ray.tnear = tnear;
    rh.ray.tfar = tfar;
    rh.ray.time = 0.0f;
    rh.ray.mask = ~0u;
    rh.ray.id = 0;
    rh.ray.flags = 0;
    rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    return rh;
}

// Records every crossing and rejects it, so that the traversal goes on to the next one.
void record(const RTCFilterFunctionNArguments* args) {
    const auto* c = reinterpret_cast<const CastContext*>(args->context);
    for (unsigned i = 0; i < args->N; ++i) {
        if (!args->valid[i]) continue;
        const unsigned prim = RTCHitN_primID(args->hit, args->N, i);
        const float t = RTCRayN_tfar(args->ray, args->N, i);  // the candidate's distance, while filtering
        const float s = dot((*c->normals)[prim], c->d);
        if (s != 0.0f) c->hits->push_back({t, s < 0.0f ? 1 : -1});  // edge-on faces cross nothing
        args->valid[i] = 0;
    }
}

}  // namespace

struct MeshBoundary::Embree {
    RTCScene scene = nullptr;
    ~Embree() {
        if (scene) rtcReleaseScene(scene);
    }
};

MeshBoundary::MeshBoundary(std::vector<float> vertices, std::vector<uint32_t> triangles, Role role)
    : verts_(std::move(vertices)), tris_(std::move(triangles)) {
    const size_t nv = verts_.size() / 3, nt = tris_.size() / 3;
    if (verts_.size() % 3 || tris_.size() % 3) throw std::runtime_error("mesh arrays must hold triples");
    if (nt == 0) throw std::runtime_error("the mesh has no faces");
    lo_ = Vec3{kInf, kInf, kInf}, hi_ = Vec3{-kInf, -kInf, -kInf};
    for (size_t i = 0; i < nv; ++i)
        for (int a = 0; a < 3; ++a) {
            const float v = verts_[3 * i + a];
            if (!std::isfinite(v)) throw std::runtime_error("mesh vertex " + std::to_string(i) + " is not finite");
        }
    for (uint32_t v : tris_)
        if (v >= nv)
            throw std::runtime_error("mesh triangle index " + std::to_string(v) + " is out of range (" +
                                     std::to_string(nv) + " vertices)");
    auto vert = [&](uint32_t i) { return Vec3{verts_[3 * i], verts_[3 * i + 1], verts_[3 * i + 2]}; };
    normals_.resize(nt);
    std::unordered_map<uint64_t, int> directed;  // edge a -> b: how many faces run along it
    directed.reserve(nt * 3);
    for (size_t f = 0; f < nt; ++f) {
        const uint32_t* t = &tris_[3 * f];
        const Vec3 a = vert(t[0]), b = vert(t[1]), c = vert(t[2]);
        normals_[f] = cross(b - a, c - a);
        for (const Vec3& p : {a, b, c})
            for (int k = 0; k < 3; ++k) lo_[k] = std::min(lo_[k], p[k]), hi_[k] = std::max(hi_[k], p[k]);
        if (role == Role::Occluders || t[0] == t[1] || t[1] == t[2] || t[0] == t[2]) continue;
        for (int e = 0; e < 3; ++e) ++directed[uint64_t(t[e]) << 32 | t[(e + 1) % 3]];
    }
    for (const auto& [key, n] : directed) {
        const uint64_t rev = (key << 32) | (key >> 32);
        const auto it = directed.find(rev);
        const int m = it == directed.end() ? 0 : it->second;
        if (n != 1 || m != 1) ++open_edges_;  // (an edge of opposite faces is seen from both ends: counted twice)
    }
    open_edges_ = (open_edges_ + 1) / 2;

    for (int a = 0; a < 3; ++a) tol_ += (hi_[a] - lo_[a]) * (hi_[a] - lo_[a]);
    tol_ = 1e-6f * std::sqrt(tol_);
    verts_.push_back(0.0f);  // Embree reads the last vertex with a 16-byte load
    rtc_ = std::make_unique<Embree>();
    RTCDevice dev = device();
    rtc_->scene = rtcNewScene(dev);
    rtcSetSceneFlags(rtc_->scene, RTC_SCENE_FLAG_ROBUST);
    RTCGeometry geom = rtcNewGeometry(dev, RTC_GEOMETRY_TYPE_TRIANGLE);
    rtcSetSharedGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, verts_.data(), 0,
                               3 * sizeof(float), nv);
    rtcSetSharedGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, tris_.data(), 0,
                               3 * sizeof(uint32_t), nt);
    if (role == Role::Domain) rtcSetGeometryIntersectFilterFunction(geom, record);  // every crossing
    rtcCommitGeometry(geom);
    rtcAttachGeometry(rtc_->scene, geom);
    rtcReleaseGeometry(geom);
    rtcCommitScene(rtc_->scene);
    if (rtcGetDeviceError(dev) != RTC_ERROR_NONE) throw std::runtime_error("Embree could not build the mesh");
}

MeshBoundary::~MeshBoundary() = default;

float MeshBoundary::first_hit(Vec3 o, Vec3 d, float tmin, float tmax, uint64_t& casts) const {
    if (!(tmax > tmin)) return kInf;
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    RTCRayHit rh = ray_hit(o, d, std::max(tmin, 0.0f), tmax);
    rtcIntersect1(rtc_->scene, &ctx, &rh);
    ++casts;
    return rh.hit.geomID == RTC_INVALID_GEOMETRY_ID ? kInf : rh.ray.tfar;
}

bool MeshBoundary::contains(Vec3 p, uint64_t& casts) const {
    for (int a = 0; a < 3; ++a)
        if (!(p[a] >= lo_[a] && p[a] <= hi_[a])) return false;
    thread_local std::vector<Hit> hits;
    hits.clear();
    // Any direction: an irrational-looking one keeps it off the edges of axis-aligned meshes.
    const Vec3 d = normalize(Vec3{0.5773f, 0.5776f, 0.5771f});
    crossings(p, d, kInf, hits);
    ++casts;
    int winding = 0;
    for (const Hit& h : hits) winding -= h.sign;
    return winding != 0;
}

void MeshBoundary::crossings(Vec3 o, Vec3 d, float tfar, std::vector<Hit>& hits) const {
    CastContext c;
    rtcInitIntersectContext(&c.ctx);
    c.normals = &normals_;
    c.d = d;
    c.hits = &hits;
    RTCRayHit rh = ray_hit(o, d, 0.0f, tfar);
    const size_t first = hits.size();
    rtcIntersect1(rtc_->scene, &c.ctx, &rh);
    // A ray through a shared edge or vertex may report each face there (their distances
    // differ by rounding): one crossing per direction within the tolerance. Two real
    // crossings the same way so close together would need a face between them.
    std::sort(hits.begin() + first, hits.end(), [](const Hit& a, const Hit& b) { return a.t < b.t; });
    size_t w = first;
    for (size_t i = first; i < hits.size(); ++i) {
        bool dup = false;
        for (size_t j = w; j-- > first && hits[i].t - hits[j].t <= tol_ + 1e-6f * std::abs(hits[i].t);)
            dup |= hits[j].sign == hits[i].sign;
        if (!dup) hits[w++] = hits[i];
    }
    hits.resize(w);
}

}  // namespace nimbus
