// Everything the renderer needs, built from the plain scene description that
// the add-on (or a test) hands over: dicts, arrays and file paths.
#pragma once
#include <string>
#include <vector>
#include "camera.h"
#include "volume.h"

namespace nimbus {

// Sun (Cycles' distant light): `irradiance` is strength x colour, the
// irradiance on a surface facing the sun; `angle` is the angular diameter.
struct SunLight {
    Vec3 to_light;  // unit vector pointing towards the sun
    RGB irradiance;
    float angle = 0.0f;
    // Derived: cone cosine and the disk's radiance.
    float cos_half = 1.0f;
    RGB radiance;
    void finalize() {
        float half = 0.5f * angle;
        cos_half = std::cos(half);
        float s = std::sin(half);
        radiance = (half > 0.0f) ? irradiance * (1.0f / (kPi * s * s)) : irradiance;
    }
};

enum class Method { Delta };

struct Settings {
    int spp = 16;
    double time_limit = 0.0;  // seconds; > 0 renders progressively until the limit
    int max_bounces = 8;      // Cycles' meaning: up to max_bounces + 1 scattering vertices
    uint64_t seed = 0;
    int threads = 0;  // 0: all cores
    int tile_size = 32;
    int majorant_cell = 8;  // voxels per majorant cell
    Method method = Method::Delta;
};

struct Scene {
    Camera camera;
    std::vector<Volume> volumes;
    std::vector<SunLight> suns;
    RGB world{0.0f};
    Settings settings;
    std::vector<std::string> warnings;
    bool chromatic = false;  // any volume with channel-dependent coefficients
};

std::string method_name(Method m);
Method parse_method(const std::string& name);

}  // namespace nimbus
