// Python bindings: the core is driven by a plain scene description (dicts,
// lists, numpy arrays, file paths) so that it can be tested without Blender.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>
#include <algorithm>
#include <array>
#include <chrono>
#include <map>
#include <sstream>
#include <stdexcept>
#include "session.h"

namespace py = pybind11;
using namespace nimbus;

namespace {

[[noreturn]] void fail(const std::string& msg) { throw std::runtime_error(msg); }

double as_number(py::handle h, const std::string& what) {
    try {
        double v = h.cast<double>();
        if (!std::isfinite(v)) fail(what + " is not a finite number");
        return v;
    } catch (const py::cast_error&) {
        fail(what + " must be a number");
    }
}

template <class T>
T get(const py::dict& d, const char* key, T fallback) {
    if (!d.contains(key) || d[key].is_none()) return fallback;
    if constexpr (std::is_same_v<T, std::string>) return d[key].cast<std::string>();
    else if constexpr (std::is_same_v<T, bool>) return d[key].cast<bool>();
    else return T(as_number(d[key], std::string("'") + key + "'"));
}

std::vector<double> numbers(py::handle h, size_t n, const std::string& what) {
    std::vector<double> out;
    try {
        for (auto item : py::iter(h)) out.push_back(as_number(item, what));
    } catch (const py::error_already_set&) {
        fail(what + " must be a sequence of " + std::to_string(n) + " numbers");
    }
    if (out.size() != n) fail(what + " must have " + std::to_string(n) + " numbers");
    return out;
}

RGB rgb(const py::dict& d, const char* key, RGB fallback) {
    if (!d.contains(key)) return fallback;
    auto v = numbers(d[key], 3, std::string("'") + key + "'");
    return RGB(float(v[0]), float(v[1]), float(v[2]));
}

Vec3 vec3(py::handle h, const std::string& what) {
    auto v = numbers(h, 3, what);
    return Vec3(float(v[0]), float(v[1]), float(v[2]));
}

// A 4x4 matrix given as 4 rows (Blender's Matrix, numpy arrays or nested lists).
Affine matrix(py::handle h, const std::string& what) {
    std::vector<double> flat;
    try {
        for (auto row : py::iter(h)) {
            auto r = numbers(row, 4, what + " row");
            flat.insert(flat.end(), r.begin(), r.end());
        }
    } catch (const std::runtime_error&) {
        fail(what + " must be a 4x4 matrix");
    }
    if (flat.size() != 16) fail(what + " must be a 4x4 matrix");
    Affine a;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) a.m[i][j] = float(flat[i * 4 + j]);
    return a;
}

Settings parse_settings(const py::dict& d) {
    Settings s;
    s.spp = get<int>(d, "spp", s.spp);
    s.time_limit = get<double>(d, "time_limit", s.time_limit);
    s.max_bounces = get<int>(d, "max_bounces", s.max_bounces);
    s.seed = uint64_t(get<int64_t>(d, "seed", 0));
    s.threads = get<int>(d, "threads", s.threads);
    s.tile_size = get<int>(d, "tile_size", s.tile_size);
    s.octree_depth = get<int>(d, "octree_depth", s.octree_depth);
    s.octree_visit_cost = get<float>(d, "octree_visit_cost", s.octree_visit_cost);
    s.method = parse_method(get<std::string>(d, "method", "auto"));
    s.scheme = parse_scheme(get<std::string>(d, "spectral_scheme", "history"));
    s.shadow = parse_shadow(get<std::string>(d, "shadow", "auto"));
    s.majorant_scale = get<float>(d, "majorant_scale", s.majorant_scale);
    s.step = get<float>(d, "step", s.step);
    if (s.spp < 1 || s.spp > (1 << 24)) fail("samples per pixel must be between 1 and 16777216, got " + std::to_string(s.spp));
    if (s.time_limit < 0 || s.time_limit > 7 * 24 * 3600.0) fail("time limit must be between 0 and one week");
    if (s.max_bounces < 0 || s.max_bounces > 100000) fail("max bounces must be between 0 and 100000");
    if (s.threads < 0 || s.threads > 4096) fail("threads must be between 0 (all cores) and 4096");
    if (s.tile_size < 8 || s.tile_size > 4096) fail("tile size must be between 8 and 4096");
    if (s.octree_depth < 1 || s.octree_depth > Octree::kMaxDepth)
        fail("octree depth must be between 1 and 16, got " + std::to_string(s.octree_depth));
    if (!(s.octree_visit_cost >= 0.01f && s.octree_visit_cost <= 1000.0f))
        fail("octree visit cost must be between 0.01 and 1000 lookups");
    if (!(s.majorant_scale >= 0.01f && s.majorant_scale <= 100.0f))
        fail("majorant scale must be between 0.01 and 100");
    if (!(s.step >= 0.01f && s.step <= 1000.0f)) fail("ray marching step must be between 0.01 and 1000 voxels");
    return s;
}

// A volume object's shader, reduced to what the tracker needs (Cycles'
// semantics, shared/docs/cycles.md): media that scale a grid (or fill the
// shading domain when they name no grid), and emission. Closures combine as
// Add/Mix Shader do in Cycles: their coefficients add, weighted.
struct MediumSpec {
    std::string grid;  // "" = constant over the domain
    Coefficients coeff;
    // Principled Volume with a Color Attribute: colour c, absorption factor k, density d.
    std::string colour_grid;
    RGB c, k;
    float d = 0.0f;
};
struct BlackbodySpec {
    std::string grid;
    Emitter e;
};
struct ShaderSpec {
    std::vector<MediumSpec> media;
    RGB domain_emission{0.0f};
    std::vector<BlackbodySpec> blackbody;
};

// Adds sigma_s/sigma_a (per unit grid value) with phase g to the medium on `grid`;
// a different g on the same grid becomes another medium (overlapping media add exactly).
void add_medium(ShaderSpec& sh, const std::string& grid, const RGB& sigma_s, const RGB& sigma_a, float g) {
    if (sigma_s.is_zero() && sigma_a.is_zero()) return;
    g = std::min(std::max(g, -0.999f), 0.999f);
    for (MediumSpec& m : sh.media)
        if (m.grid == grid && (sigma_s.is_zero() || m.coeff.sigma_s.is_zero() || m.coeff.g == g)) {
            if (m.coeff.sigma_s.is_zero()) m.coeff.g = g;
            m.coeff.sigma_s += sigma_s;
            m.coeff.sigma_t += sigma_s + sigma_a;
            return;
        }
    MediumSpec m;
    m.grid = grid;
    m.coeff.sigma_s = sigma_s;
    m.coeff.sigma_t = sigma_s + sigma_a;
    m.coeff.g = g;
    sh.media.push_back(m);
}

RGB clamp0(const RGB& c) { return RGB(std::max(c[0], 0.0f), std::max(c[1], 0.0f), std::max(c[2], 0.0f)); }

ShaderSpec parse_shader(const py::dict& d, const std::string& what, const std::string& density_grid, float k) {
    ShaderSpec sh;
    std::vector<py::dict> closures;
    if (d.contains("shader")) {
        for (auto c : d["shader"]) closures.push_back(c.cast<py::dict>());
    } else {
        py::dict m = d.contains("material") ? d["material"].cast<py::dict>() : py::dict();
        m = py::dict(m);
        m["type"] = "principled";
        if (!m.contains("grid")) m["grid"] = density_grid;
        closures.push_back(m);
    }
    for (const py::dict& c : closures) {
        const std::string type = get<std::string>(c, "type", "principled");
        const float w = get<float>(c, "weight", 1.0f) * k;  // mix weight x object density factor
        if (!(w > 0.0f)) continue;
        const std::string grid = get<std::string>(c, "grid", "");
        if (type == "principled") {
            PrincipledVolume p;
            p.density = get<float>(c, "density", p.density) * w;
            p.color = rgb(c, "color", p.color);
            p.absorption_color = rgb(c, "absorption_color", p.absorption_color);
            p.anisotropy = get<float>(c, "anisotropy", p.anisotropy);
            Coefficients co = principled_coefficients(p);
            const std::string cgrid = get<std::string>(c, "color_grid", "");
            if (cgrid.empty()) {
                add_medium(sh, grid, co.sigma_s, co.sigma_t - co.sigma_s, co.g);
            } else if (p.density > 0.0f) {
                MediumSpec m;
                m.grid = grid;
                m.coeff.g = co.g;
                m.colour_grid = cgrid;
                m.c = p.color;
                for (int i = 0; i < 3; ++i)
                    m.k[i] = std::max(1.0f - std::sqrt(std::max(p.absorption_color[i], 0.0f)), 0.0f);
                m.d = p.density;
                sh.media.push_back(m);
            }
            const float strength = get<float>(c, "emission_strength", 0.0f);
            if (strength > 0.0f) sh.domain_emission += rgb(c, "emission_color", RGB(1.0f)) * (strength * w);
            const float bb = get<float>(c, "blackbody_intensity", 0.0f);
            if (bb > 0.0f) {
                Emitter e;
                e.kind = Emitter::Temperature;
                e.temperature = std::max(get<float>(c, "temperature", 1000.0f), 0.0f);
                e.intensity = bb;
                e.tint = rgb(c, "blackbody_tint", RGB(1.0f));
                e.weight = w;
                const std::string tgrid = get<std::string>(c, "temperature_grid", "");
                if (!tgrid.empty()) sh.blackbody.push_back({tgrid, e});
                else sh.domain_emission += e.at(1.0f);  // constant temperature: uniform in the domain
            }
        } else if (type == "scatter") {
            const float dens = std::max(get<float>(c, "density", 1.0f), 0.0f) * w;
            add_medium(sh, grid, clamp0(rgb(c, "color", RGB(0.8f))) * dens, RGB(0.0f), get<float>(c, "anisotropy", 0.0f));
        } else if (type == "absorption") {
            const float dens = std::max(get<float>(c, "density", 1.0f), 0.0f) * w;
            add_medium(sh, grid, RGB(0.0f), clamp0(RGB(1.0f) - rgb(c, "color", RGB(0.8f))) * dens, 0.0f);
        } else if (type == "emission") {
            sh.domain_emission += clamp0(rgb(c, "color", RGB(1.0f))) * (std::max(get<float>(c, "strength", 1.0f), 0.0f) * w);
        } else {
            fail(what + ": unknown closure type '" + type + "' (principled, scatter, absorption, emission)");
        }
    }
    return sh;
}

// What must be read while holding the GIL; the grids are loaded without it.
struct VolumeDesc {
    std::string name, filepath;
    ShaderSpec shader;
    std::vector<std::string> grid_names;  // every grid the shader reads
    std::vector<std::string> colour_grids;  // colour (vector) grids, read per component
    std::map<std::string, DenseGrid> arrays;  // for array volumes
    Affine object_to_world, index_to_world;
    bool from_file = false;
    float clipping = 0.001f;
    int padding = 1;
    float emission_rate = 1.0f;  // tentative collisions per voxel where it emits
};

DenseGrid array_grid(py::handle h, const int lo[3], const std::string& what) {
    auto arr = py::array_t<float, py::array::c_style | py::array::forcecast>::ensure(h);
    if (!arr || arr.ndim() != 3) fail(what + " must be a 3D array indexed [x][y][z]");
    int n[3] = {int(arr.shape(0)), int(arr.shape(1)), int(arr.shape(2))};
    if (n[0] < 1 || n[1] < 1 || n[2] < 1) fail(what + " is empty");
    DenseGrid g;
    g.assign(lo, n, arr.data(), size_t(n[1]) * n[2], size_t(n[2]), 1);
    return g;
}

VolumeDesc parse_volume(const py::dict& d, size_t i) {
    VolumeDesc v;
    v.name = get<std::string>(d, "name", "volume " + std::to_string(i));
    const std::string what = "volume '" + v.name + "'";
    const std::string density_grid = get<std::string>(d, "grid", "density");
    v.shader = parse_shader(d, what, density_grid, get<float>(d, "density_scale", 1.0f));
    v.clipping = get<float>(d, "clipping", v.clipping);
    v.padding = std::min(std::max(get<int>(d, "padding", v.padding), 0), 8);
    v.emission_rate = get<float>(d, "emission_rate", v.emission_rate);
    if (!(v.emission_rate >= 0.01f && v.emission_rate <= 1000.0f)) fail(what + ": emission rate must be in [0.01, 1000] per voxel");
    auto need = [&](const std::string& g) {
        if (!g.empty() && std::find(v.grid_names.begin(), v.grid_names.end(), g) == v.grid_names.end())
            v.grid_names.push_back(g);
    };
    for (const MediumSpec& m : v.shader.media) need(m.grid);
    std::vector<std::string> colour_grids;
    for (const MediumSpec& m : v.shader.media)
        if (!m.colour_grid.empty() && std::find(colour_grids.begin(), colour_grids.end(), m.colour_grid) == colour_grids.end())
            colour_grids.push_back(m.colour_grid);
    v.colour_grids = colour_grids;
    // Cycles shades the box of every grid the shader requests (even one it does
    // not read with these settings); the add-on names them.
    if (d.contains("domain_grids"))
        for (auto g : d["domain_grids"]) {
            const std::string name = g.cast<std::string>();
            if (std::find(colour_grids.begin(), colour_grids.end(), name) == colour_grids.end()) need(name);
        }
    for (const BlackbodySpec& b : v.shader.blackbody) need(b.grid);
    if (v.grid_names.empty()) need(density_grid);  // the domain still comes from the grids
    if (d.contains("filepath")) {
        v.from_file = true;
        v.filepath = d["filepath"].cast<std::string>();
        v.object_to_world = d.contains("matrix") ? matrix(d["matrix"], what + " matrix") : Affine();
    } else if (d.contains("density_array")) {
        int lo[3] = {0, 0, 0};
        if (d.contains("index_min")) {
            auto m = numbers(d["index_min"], 3, what + " index_min");
            for (int a = 0; a < 3; ++a) lo[a] = int(m[a]);
        }
        v.arrays[density_grid] = array_grid(d["density_array"], lo, what + ": 'density_array'");
        if (d.contains("grids"))
            for (auto item : d["grids"].cast<py::dict>()) {
                const std::string name = item.first.cast<std::string>();
                v.arrays[name] = array_grid(item.second, lo, what + ": grid '" + name + "'");
            }
        for (const std::string& g : v.grid_names)
            if (!v.arrays.count(g)) fail(what + ": the shader reads grid '" + g + "', which was not given");
        v.index_to_world = d.contains("index_to_world") ? matrix(d["index_to_world"], what + " index_to_world") : Affine();
    } else {
        fail(what + " needs a 'filepath' or a 'density_array'");
    }
    return v;
}

// Bakes a Color Attribute medium's per-voxel S = c a and G = k - k max(1 - c a, 0)
// (see Volume::colour) and the upper bounds the majorants use.
void set_colour(Volume& vol, const std::array<DenseGrid, 3>& a, const MediumSpec& m) {
    vol.colour.assign(6, DenseGrid());
    RGB smax(0.0f), kmax(0.0f);
    for (int c = 0; c < 3; ++c) {
        DenseGrid& S = vol.colour[c];
        DenseGrid& G = vol.colour[3 + c];
        S = G = a[c];
        for (size_t i = 0; i < a[c].data.size(); ++i) {
            const float ca = m.c[c] * a[c].data[i];
            S.data[i] = ca;
            G.data[i] = m.k[c] - m.k[c] * std::max(1.0f - ca, 0.0f);
            smax[c] = std::max(smax[c], ca);
            kmax[c] = std::max(kmax[c], m.k[c] * std::max(1.0f - ca, 0.0f));
        }
        kmax[c] = std::max(kmax[c], m.k[c]);  // outside the colour grid
    }
    for (int i = 0; i < 3; ++i)
        vol.colour_shift[i] = float(vol.grid.origin[i] - a[0].origin[i]);
    vol.colour_scale = m.d;
    vol.colour_k = m.k;
    vol.coeff.sigma_s = smax * m.d;
    vol.coeff.sigma_t = (smax + kmax) * m.d;  // S + K <= max S + max K
}

// Loads the grids (no GIL) and turns one volume object into tracker volumes:
// one per medium, plus emitters.
void build_volumes(VolumeDesc& v, Scene& scene) {
    std::map<std::string, DenseGrid> grids = std::move(v.arrays);
    Affine index_to_world = v.index_to_world;
    std::map<std::string, std::array<DenseGrid, 3>> colours;
    if (v.from_file) {
        for (const std::string& g : v.grid_names) {
            Affine index_to_file;
            grids[g] = load_vdb_grid(v.filepath, g, index_to_file);
            index_to_world = v.object_to_world * index_to_file;
        }
        for (const std::string& g : v.colour_grids) {
            Affine unused;
            for (int c = 0; c < 3; ++c) colours[g][c] = load_vdb_grid(v.filepath, g, unused, c);
        }
    } else {
        for (const std::string& g : v.colour_grids) {
            if (!grids.count(g)) throw std::runtime_error("volume '" + v.name + "': colour grid '" + g + "' was not given");
            for (int c = 0; c < 3; ++c) colours[g][c] = grids.at(g);  // a scalar array: grey colour
        }
    }
    for (auto& [name, g] : grids)
        if (g.nonfinite_replaced > 0)
            scene.warnings.push_back("volume '" + v.name + "': " + std::to_string(g.nonfinite_replaced) +
                                     " NaN/Inf voxels in grid '" + name + "' were set to 0");
    const Settings& st = scene.settings;
    auto add = [&](Volume&& vol) {
        finalize_volume(vol, index_to_world, st.octree_depth, st.octree_visit_cost);
        scene.build_seconds += vol.build_seconds;
        scene.volumes.push_back(std::move(vol));
    };
    const ShaderSpec& sh = v.shader;
    const bool need_domain = !sh.domain_emission.is_zero() ||
                             std::any_of(sh.media.begin(), sh.media.end(), [](const MediumSpec& m) { return m.grid.empty(); });
    DenseGrid mask;
    if (need_domain) {
        std::vector<const DenseGrid*> all;
        for (auto& [name, g] : grids) all.push_back(&g);
        for (auto& [name, comps] : colours)
            for (const DenseGrid& g : comps) all.push_back(&g);
        mask = domain_mask(all, v.clipping, v.padding);
    }
    for (size_t i = 0; i < sh.media.size(); ++i) {
        const MediumSpec& m = sh.media[i];
        Volume vol;
        vol.name = sh.media.size() > 1 ? v.name + " [" + std::to_string(i + 1) + "]" : v.name;
        vol.grid = m.grid.empty() ? mask : grids.at(m.grid);
        vol.nearest = m.grid.empty();
        vol.coeff = m.coeff;
        if (!m.colour_grid.empty()) set_colour(vol, colours.at(m.colour_grid), m);
        add(std::move(vol));
    }
    if (!sh.domain_emission.is_zero()) {
        Volume vol;
        vol.name = v.name + " (emission)";
        vol.grid = mask;
        vol.emitter.kind = Emitter::Domain;
        vol.emitter.radiance = sh.domain_emission;
        vol.nearest = true;
        vol.emitter.rate = v.emission_rate;
        add(std::move(vol));
    }
    for (const BlackbodySpec& b : sh.blackbody) {
        Volume vol;
        vol.name = v.name + " (blackbody '" + b.grid + "')";
        vol.grid = grids.at(b.grid);
        vol.emitter = b.e;
        vol.emitter.rate = v.emission_rate;
        add(std::move(vol));
    }
}

// A point, spot or area light (Cycles' conventions; the add-on resolves Blender's settings).
LocalLight parse_light(const py::dict& d) {
    LocalLight l;
    const std::string type = get<std::string>(d, "type", "POINT");
    const std::string what = "light '" + get<std::string>(d, "name", type) + "'";
    if (type == "POINT") l.type = LocalLight::Point;
    else if (type == "SPOT") l.type = LocalLight::Spot;
    else if (type == "AREA") l.type = LocalLight::Area;
    else fail(what + ": unknown light type '" + type + "' (POINT, SPOT, AREA; suns go in 'suns')");
    l.power = rgb(d, "power", RGB(10.0f));
    l.normalized = get<bool>(d, "normalize", true);
    l.visible_camera = get<bool>(d, "visible_camera", false);
    l.visible_volume = get<bool>(d, "visible_volume", true);
    l.volume_factor = std::max(get<float>(d, "volume_factor", 1.0f), 0.0f);
    l.pos = vec3(d["position"], what + " position");
    l.radius = std::max(get<float>(d, "radius", 0.0f), 0.0f);
    l.sphere = !get<bool>(d, "soft_falloff", true);
    if (l.type == LocalLight::Spot) {
        Affine m = d.contains("matrix") ? matrix(d["matrix"], what + " matrix") : Affine();
        if (!(std::abs(m.det3()) > 1e-30)) fail(what + " has a zero-scale matrix");
        l.world_to_light = m.inverse();
        const float size = std::min(std::max(get<float>(d, "spot_size", kPi / 4), 0.0f), kPi);
        const float blend = std::min(std::max(get<float>(d, "spot_blend", 0.15f), 0.0f), 1.0f);
        l.cos_half = std::cos(0.5f * size);
        l.spot_smooth = blend > 0.0f ? 1.0f / ((1.0f - l.cos_half) * blend) : kInf;
    }
    if (l.type == LocalLight::Area) {
        l.u = vec3(d["u"], what + " u");
        l.v = vec3(d["v"], what + " v");
        Vec3 n = vec3(d["normal"], what + " normal");
        if (!(length(n) > 0.0f)) fail(what + " has a zero normal");
        l.normal = normalize(n);
        l.ellipse = get<bool>(d, "ellipse", false);
        l.spread = std::min(std::max(get<float>(d, "spread", kPi), 0.0f), kPi);
    }
    l.finalize();
    return l;
}

std::shared_ptr<Scene> build_scene(const py::dict& d) {
    auto scene = std::make_shared<Scene>();
    scene->settings = parse_settings(d.contains("settings") ? d["settings"].cast<py::dict>() : py::dict());

    if (!d.contains("camera") || d["camera"].is_none()) fail("the scene has no camera");
    py::dict cd = d["camera"].cast<py::dict>();
    Camera& cam = scene->camera;
    std::string type = get<std::string>(cd, "type", "PERSP");
    if (type != "PERSP" && type != "ORTHO") fail("camera type '" + type + "' is not supported (use perspective or orthographic)");
    cam.ortho = type == "ORTHO";
    cam.to_world = cd.contains("matrix") ? matrix(cd["matrix"], "camera matrix") : Affine();
    // Blender ignores camera scale: keep only rotation and translation.
    for (int j = 0; j < 3; ++j) {
        Vec3 col = cam.to_world.column(j);
        float len = length(col);
        if (!(len > 0.0f)) fail("the camera matrix is degenerate");
        for (int i = 0; i < 3; ++i) cam.to_world.m[i][j] /= len;
    }
    if (!cd.contains("frame")) fail("the camera needs its 'frame' (Camera.view_frame)");
    int k = 0;
    for (auto corner : cd["frame"]) {
        if (k >= 4) fail("the camera frame must have four corners");
        cam.frame[k++] = vec3(corner, "camera frame corner");
    }
    if (k != 4) fail("the camera frame must have four corners");
    cam.clip_start = get<float>(cd, "clip_start", cam.clip_start);
    cam.clip_end = get<float>(cd, "clip_end", cam.clip_end);
    cam.aperture = get<float>(cd, "aperture", 0.0f);
    cam.focus = std::max(get<float>(cd, "focus_distance", cam.focus), 1e-5f);
    cam.blades = get<int>(cd, "blades", 0);
    cam.rotation = get<float>(cd, "rotation", 0.0f);
    cam.ratio = get<float>(cd, "ratio", 1.0f);
    if (!(cam.aperture >= 0.0f && cam.aperture < 1e6f)) fail("camera aperture must be >= 0");
    if (!(cam.ratio > 0.0f)) fail("camera aperture ratio must be positive");
    if (!(cam.clip_start >= 0.0f) || !(cam.clip_end > cam.clip_start)) fail("camera clipping: need 0 <= clip start < clip end");
    if (!cam.ortho && !(cam.frame[0].z < 0.0f)) fail("perspective camera frame must lie in front of the camera (z < 0)");

    auto res = numbers(d.contains("resolution") ? d["resolution"] : py::object(py::make_tuple(64, 64)), 2, "'resolution'");
    cam.width = int(res[0]);
    cam.height = int(res[1]);
    if (cam.width < 1 || cam.height < 1 || cam.width > 65536 || cam.height > 65536 ||
        double(cam.width) * cam.height > 4.0e8)
        fail("resolution " + std::to_string(cam.width) + "x" + std::to_string(cam.height) + " is out of range");

    if (d.contains("world")) {
        py::dict w = d["world"].cast<py::dict>();
        scene->world = rgb(w, "color", RGB(0.0f));
        if (w.contains("environment") && !w["environment"].is_none()) {
            auto arr = py::array_t<float, py::array::c_style | py::array::forcecast>::ensure(w["environment"]);
            if (!arr || arr.ndim() != 3 || arr.shape(2) < 3 || arr.shape(0) < 1 || arr.shape(1) < 1)
                fail("the world's environment must be a height x width x 3 (or 4) array, bottom row first");
            const int h = int(arr.shape(0)), wd = int(arr.shape(1)), ch = int(arr.shape(2));
            const float strength = get<float>(w, "strength", 1.0f);
            std::vector<float> px(size_t(h) * wd * 3);
            size_t bad = 0;
            for (size_t i = 0; i < size_t(h) * wd; ++i)
                for (int k = 0; k < 3; ++k) {
                    float v = arr.data()[i * ch + k] * strength;
                    if (!std::isfinite(v)) {
                        v = 0.0f;
                        ++bad;
                    }
                    px[i * 3 + k] = v;
                }
            if (bad) scene->warnings.push_back("the environment map has " + std::to_string(bad) +
                                               " NaN/Inf values; they were set to 0");
            scene->environment = EnvironmentMap(wd, h, std::move(px));
        }
    }
    if (d.contains("suns"))
        for (auto item : d["suns"]) {
            py::dict s = item.cast<py::dict>();
            SunLight sun;
            Vec3 dir = vec3(s["to_light"], "sun direction");
            if (!(length(dir) > 0.0f)) fail("sun direction is zero");
            sun.to_light = normalize(dir);
            sun.irradiance = rgb(s, "irradiance", RGB(1.0f));
            sun.angle = std::min(std::max(get<float>(s, "angle", 0.0f), 0.0f), kPi);
            sun.normalize = get<bool>(s, "normalize", true);
            sun.visible_camera = get<bool>(s, "visible_camera", true);
            sun.visible_volume = get<bool>(s, "visible_volume", true);
            sun.volume_factor = std::max(get<float>(s, "volume_factor", 1.0f), 0.0f);
            sun.finalize();
            scene->suns.push_back(sun);
        }

    if (d.contains("lights"))
        for (auto item : d["lights"]) scene->lights.push_back(parse_light(item.cast<py::dict>()));

    std::vector<VolumeDesc> descs;
    if (d.contains("volumes")) {
        size_t i = 0;
        for (auto item : d["volumes"]) descs.push_back(parse_volume(item.cast<py::dict>(), i++));
    }
    {
        py::gil_scoped_release nogil;  // reading VDBs and building bounds can take a while
        for (VolumeDesc& v : descs) build_volumes(v, *scene);
    }
    for (const Volume& v : scene->volumes) {
        if (!v.coeff.grey()) scene->chromatic = true;
        if (v.emits()) scene->emissive = true;
    }
    plan_scene(*scene);
    return scene;
}

py::dict stats_dict(const Stats& s) {
    py::dict d;
    d["max_weight"] = s.max_weight;
    d["lookups"] = s.lookups;
    d["node_visits"] = s.node_visits;
    d["real_collisions"] = s.real_collisions;
    d["null_collisions"] = s.null_collisions;
    d["paths"] = s.paths;
    d["shadow_rays"] = s.shadow_rays;
    d["scatter_events"] = s.scatter_events;
    d["nonfinite"] = s.nonfinite;
    d["diverged"] = s.diverged;
    return d;
}

int pass_index(const std::string& name) {
    if (name == "combined") return kCombined;
    if (name == "volume_direct") return kVolumeDirect;
    if (name == "volume_indirect") return kVolumeIndirect;
    if (name == "emission") return kEmission;
    fail("unknown pass '" + name + "' (combined, volume_direct, volume_indirect, emission)");
}

py::array_t<float> tile_array(const Session& s, const Tile& t, const std::string& pass = "combined") {
    const int p = pass_index(pass);
    py::array_t<float> out({t.h, t.w, 4});
    s.read_pixels(t, out.mutable_data(), p);
    return out;
}

// Many independent transmittance estimates along one ray, for tests against
// closed forms: n x 3 per-channel estimates (channel >= 0 tracks only that
// channel, as one-channel-per-path methods do). Sample i uses stream (seed, 0, i).
py::object estimate(const py::dict& scene_dict, py::handle origin, py::handle direction, float tmin, float tmax,
                    const std::string& estimator, int channel, int n, uint64_t seed, bool with_stats) {
    auto scene = build_scene(scene_dict);
    Ray ray{vec3(origin, "origin"), normalize(vec3(direction, "direction"))};
    if (channel < -1 || channel > 2) fail("channel must be -1 (all), 0, 1 or 2");
    ShadowEstimator est;
    if (estimator == "ratio") est = ShadowEstimator::Ratio;
    else if (estimator == "track-length") est = ShadowEstimator::TrackLength;
    else if (estimator == "residual-ratio") est = ShadowEstimator::ResidualRatio;
    else if (estimator == "ray-marching") est = ShadowEstimator::RayMarching;
    else fail("unknown estimator '" + estimator + "' (ratio, track-length, residual-ratio, ray-marching)");
    py::array_t<float> out({n, 3});
    float* o = out.mutable_data();
    Stats stats;
    {
        py::gil_scoped_release nogil;
        const Settings& st = scene->settings;
        for (int i = 0; i < n; ++i) {
            Rng rng(seed, 0, uint64_t(i));
            RGB T = transmittance(scene->volumes, est, st.majorant_scale, st.step, ray, tmin, tmax, channel, rng, stats);
            for (int k = 0; k < 3; ++k) o[i * 3 + k] = T[k];
        }
    }
    if (with_stats) return py::make_tuple(out, stats_dict(stats));
    return std::move(out);
}

// Free paths with the scene's method, started as the path tracer starts them
// (one random channel weighted by 3 on chromatic media unless spectral).
// Returns event (0 escape, 1 absorb, 2 scatter), distance and weight per sample.
py::dict sample_free_paths(const py::dict& scene_dict, py::handle origin, py::handle direction, float tmin, float tmax,
                           int n, uint64_t seed) {
    auto scene = build_scene(scene_dict);
    Ray ray{vec3(origin, "origin"), normalize(vec3(direction, "direction"))};
    py::array_t<int> ev(n);
    py::array_t<float> t(n), w({n, 3});
    int* pe = ev.mutable_data();
    float* pt = t.mutable_data();
    float* pw = w.mutable_data();
    Stats stats;
    {
        py::gil_scoped_release nogil;
        for (int i = 0; i < n; ++i) {
            Rng rng(seed, 0, uint64_t(i));
            int c = 0;
            RGB weight(1.0f);
            if (scene->chromatic && !scene->plan.spectral) {
                c = std::min(int(rng.uniform() * 3.0f), 2);
                weight = RGB(0.0f);
                weight[c] = 3.0f;
            } else if (scene->chromatic) {
                c = -1;
            }
            FreePath fp = sample_free_path(scene->volumes, scene->plan.free_path, ray, tmin, tmax, c, weight, rng, stats);
            pe[i] = int(fp.type);
            pt[i] = fp.t;
            for (int k = 0; k < 3; ++k) pw[i * 3 + k] = weight[k];
        }
    }
    py::dict d;
    d["event"] = ev;
    d["t"] = t;
    d["weight"] = w;
    d["stats"] = stats_dict(stats);
    d["method"] = method_name(scene->plan.method);
    return d;
}

py::dict plan_dict(const Scene& s) {
    py::dict d;
    d["method"] = method_name(s.plan.method);
    d["shadow"] = shadow_name(s.plan.shadow);
    d["spectral"] = s.plan.spectral;
    d["scheme"] = scheme_name(s.settings.scheme);
    d["majorant_scale"] = s.settings.majorant_scale;
    d["octree_depth"] = s.settings.octree_depth;
    d["octree_visit_cost"] = s.settings.octree_visit_cost;
    d["volumes"] = s.plan.volume_models;
    d["build_seconds"] = s.build_seconds;
    size_t grid_bytes = 0, octree_bytes = 0, vdb_bytes = 0;
    for (const Volume& v : s.volumes) {
        grid_bytes += v.grid.bytes();
        octree_bytes += v.octree.nodes().size() * sizeof(OctreeNode);
        vdb_bytes += v.grid.vdb_bytes;
    }
    d["grid_bytes"] = grid_bytes;
    d["octree_bytes"] = octree_bytes;
    d["vdb_bytes"] = vdb_bytes;
    return d;
}

// Unit costs for the benchmark's time breakdown: nanoseconds per density
// lookup at random points inside volume 0, and per octree node visit along
// random rays through it (single thread).
py::dict unit_costs(const py::dict& scene_dict, int n, uint64_t seed) {
    auto scene = build_scene(scene_dict);
    if (scene->volumes.empty()) fail("unit_costs needs a volume");
    const Volume& v = scene->volumes[0];
    double lookup_ns, visit_ns;
    uint64_t visits = 0;
    {
        py::gil_scoped_release nogil;
        Rng rng(seed, 1, 2);
        std::vector<Vec3> pts(static_cast<size_t>(n));
        for (auto& p : pts)
            p = Vec3(rng.uniform() * (v.grid.dims[0] - 1), rng.uniform() * (v.grid.dims[1] - 1),
                     rng.uniform() * (v.grid.dims[2] - 1));
        volatile float sink = 0;
        auto t0 = std::chrono::steady_clock::now();
        float acc = 0;
        for (const Vec3& p : pts) acc += v.density(p);
        auto t1 = std::chrono::steady_clock::now();
        sink = acc;
        (void)sink;
        lookup_ns = std::chrono::duration<double, std::nano>(t1 - t0).count() / n;
        Stats st;
        const int rays = std::max(1, n / 100);
        const float* ext = v.octree.extent();
        t0 = std::chrono::steady_clock::now();
        for (int i = 0; i < rays; ++i) {
            Vec3 o(rng.uniform() * ext[0], rng.uniform() * ext[1], rng.uniform() * ext[2]);
            Vec3 d = normalize(Vec3(rng.uniform() - 0.5f, rng.uniform() - 0.5f, rng.uniform() - 0.5f));
            OctreeWalker w(v.octree, o, d, -1e30f, 1e30f);
            float a, b;
            DensityBounds bb;
            while (w.next(a, b, bb, st)) {
            }
        }
        t1 = std::chrono::steady_clock::now();
        visits = st.node_visits;
        visit_ns = std::chrono::duration<double, std::nano>(t1 - t0).count() / std::max<uint64_t>(1, visits);
    }
    py::dict d;
    d["lookup_ns"] = lookup_ns;
    d["visit_ns"] = visit_ns;
    d["visits_measured"] = visits;
    return d;
}

}  // namespace

PYBIND11_MODULE(_nimbus_core, m) {
    m.doc() = "Nimbus volume tracker core";
    m.attr("methods") = py::cast(method_names());

    py::class_<Session, std::shared_ptr<Session>>(m, "Session")
        .def(py::init([](const py::dict& d) { return std::make_shared<Session>(build_scene(d)); }), py::arg("scene"))
        .def("start", &Session::start)
        .def("cancel", &Session::cancel)
        .def("wait", &Session::wait, py::call_guard<py::gil_scoped_release>())
        .def("poll",
             [](Session& s, double timeout) {
                 std::vector<Tile> tiles;
                 {
                     py::gil_scoped_release nogil;
                     tiles = s.poll(timeout);
                 }
                 py::list out;
                 for (const Tile& t : tiles) out.append(py::make_tuple(t.x, t.y, t.w, t.h));
                 return out;
             },
             py::arg("timeout") = 0.1)
        .def("read",
             [](const Session& s, int x, int y, int w, int h, const std::string& pass) {
                 return tile_array(s, Tile{x, y, w, h}, pass);
             },
             py::arg("x"), py::arg("y"), py::arg("w"), py::arg("h"), py::arg("pass_") = "combined")
        .def("image",
             [](const Session& s, const std::string& pass) {
                 return tile_array(s, Tile{0, 0, s.scene().camera.width, s.scene().camera.height}, pass);
             },
             py::arg("pass_") = "combined")
        .def_property_readonly("emissive", [](const Session& s) { return s.scene().emissive; })
        .def("lookups_image",
             [](const Session& s) {
                 auto v = s.lookups_per_pixel();
                 py::array_t<float> out({s.scene().camera.height, s.scene().camera.width});
                 std::copy(v.begin(), v.end(), out.mutable_data());
                 return out;
             })
        .def("stats", [](const Session& s) { return stats_dict(s.stats()); })
        .def_property_readonly("done", &Session::done)
        .def_property_readonly("cancelled", &Session::cancelled)
        .def_property_readonly("samples", &Session::samples_done)
        .def_property_readonly("seconds", &Session::render_seconds)
        .def_property_readonly("threads", &Session::threads)
        .def_property_readonly("tiles", [](const Session& s) {
            py::list out;
            for (const Tile& t : s.tiles()) out.append(py::make_tuple(t.x, t.y, t.w, t.h));
            return out;
        })
        .def_property_readonly("progress", [](const Session& s) {
            const Settings& st = s.scene().settings;
            if (st.time_limit > 0) return std::min(1.0, s.render_seconds() / st.time_limit);
            return double(s.tiles_finished()) / std::max<size_t>(1, s.tiles().size());
        })
        .def_property_readonly("method", [](const Session& s) { return method_name(s.scene().plan.method); })
        .def_property_readonly("plan", [](const Session& s) { return plan_dict(s.scene()); })
        .def_property_readonly("chromatic", [](const Session& s) { return s.scene().chromatic; })
        .def_property_readonly("warnings", [](const Session& s) { return s.scene().warnings; });

    m.def("list_grids", [](const std::string& path) {
        py::list out;
        for (const GridInfo& g : list_vdb_grids(path)) {
            py::dict d;
            d["name"] = g.name;
            d["type"] = g.type;
            d["active_voxels"] = g.active_voxels;
            d["bbox_min"] = py::make_tuple(g.bbox_min[0], g.bbox_min[1], g.bbox_min[2]);
            d["bbox_max"] = py::make_tuple(g.bbox_max[0], g.bbox_max[1], g.bbox_max[2]);
            out.append(d);
        }
        return out;
    });

    m.def(
        "write_vdb",
        [](const std::string& path, const py::dict& grids, py::handle index_to_world, float tolerance) {
            std::vector<std::string> names;
            std::vector<py::array_t<float, py::array::c_style | py::array::forcecast>> keep;
            std::vector<const float*> ptrs;
            int dims[3] = {0, 0, 0};
            std::vector<int> comps;
            for (auto item : grids) {
                auto arr = py::array_t<float, py::array::c_style | py::array::forcecast>::ensure(item.second);
                const bool vec = arr && arr.ndim() == 4 && arr.shape(3) == 3;
                if (!arr || (arr.ndim() != 3 && !vec))
                    fail("write_vdb: every grid must be a 3D array indexed [x][y][z] (or [x][y][z][3] for a vector grid)");
                comps.push_back(vec ? 3 : 1);
                int n[3] = {int(arr.shape(0)), int(arr.shape(1)), int(arr.shape(2))};
                if (!names.empty() && (n[0] != dims[0] || n[1] != dims[1] || n[2] != dims[2]))
                    fail("write_vdb: all grids must have the same shape");
                std::copy(n, n + 3, dims);
                names.push_back(item.first.cast<std::string>());
                ptrs.push_back(arr.data());
                keep.push_back(arr);
            }
            Affine xf = matrix(index_to_world, "index_to_world");
            py::gil_scoped_release nogil;
            write_vdb(path, names, ptrs, dims, xf, tolerance, comps);
        },
        py::arg("path"), py::arg("grids"), py::arg("index_to_world"), py::arg("tolerance") = 0.0f);

    m.def("estimate", &estimate, py::arg("scene"), py::arg("origin"), py::arg("direction"), py::arg("tmin"),
          py::arg("tmax"), py::arg("estimator"), py::arg("channel") = -1, py::arg("n") = 10000, py::arg("seed") = 0,
          py::arg("with_stats") = false);
    m.def("unit_costs", &unit_costs, py::arg("scene"), py::arg("n") = 2000000, py::arg("seed") = 0);
    m.def("sample_free_paths", &sample_free_paths, py::arg("scene"), py::arg("origin"), py::arg("direction"),
          py::arg("tmin"), py::arg("tmax"), py::arg("n") = 10000, py::arg("seed") = 0);
    m.def(
        "octree_leaves",
        [](const py::dict& scene_dict, int volume) {
            auto scene = build_scene(scene_dict);
            if (volume < 0 || volume >= int(scene->volumes.size())) fail("no such volume");
            auto leaves = scene->volumes[volume].octree.leaf_list();
            py::array_t<float> out({int(leaves.size()), 8});
            float* o = out.mutable_data();
            for (size_t i = 0; i < leaves.size(); ++i) {
                for (int a = 0; a < 3; ++a) {
                    o[i * 8 + a] = leaves[i].lo[a];
                    o[i * 8 + 3 + a] = leaves[i].hi[a];
                }
                o[i * 8 + 6] = leaves[i].b.dmin;
                o[i * 8 + 7] = leaves[i].b.dmax;
            }
            return out;
        },
        py::arg("scene"), py::arg("volume") = 0);
    m.def(
        "lookup",
        [](const py::dict& scene_dict, int volume, py::array_t<float, py::array::c_style | py::array::forcecast> pts) {
            // Density at points given in the volume's array coordinates (octree space).
            auto scene = build_scene(scene_dict);
            if (volume < 0 || volume >= int(scene->volumes.size())) fail("no such volume");
            if (pts.ndim() != 2 || pts.shape(1) != 3) fail("points must be an n x 3 array");
            py::array_t<float> out(pts.shape(0));
            for (ssize_t i = 0; i < pts.shape(0); ++i)
                out.mutable_data()[i] = scene->volumes[volume].density(Vec3(pts.at(i, 0), pts.at(i, 1), pts.at(i, 2)));
            return out;
        },
        py::arg("scene"), py::arg("volume"), py::arg("points"));

    m.def(
        "blackbody_emission",
        [](float kelvin, float intensity, std::array<float, 3> tint) {
            RGB e = blackbody_emission(kelvin, intensity, RGB(tint[0], tint[1], tint[2]));
            return py::make_tuple(e[0], e[1], e[2]);
        },
        py::arg("kelvin"), py::arg("intensity") = 1.0f, py::arg("tint") = std::array<float, 3>{1.0f, 1.0f, 1.0f});
    m.def(
        "principled_coefficients",
        [](float density, std::array<float, 3> color, std::array<float, 3> absorption, float g) {
            PrincipledVolume p;
            p.density = density;
            p.color = RGB(color[0], color[1], color[2]);
            p.absorption_color = RGB(absorption[0], absorption[1], absorption[2]);
            p.anisotropy = g;
            Coefficients c = principled_coefficients(p);
            py::dict d;
            d["sigma_t"] = py::make_tuple(c.sigma_t[0], c.sigma_t[1], c.sigma_t[2]);
            d["sigma_s"] = py::make_tuple(c.sigma_s[0], c.sigma_s[1], c.sigma_s[2]);
            d["g"] = c.g;
            return d;
        },
        py::arg("density"), py::arg("color"), py::arg("absorption_color"), py::arg("anisotropy") = 0.0f);
}
