#include "scene_desc.h"
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <map>
#include "schema.h"
#include "vdb_loader.h"

namespace nimbus {
namespace {

// Extinction per unit length above which a medium is scaled down (see build_volumes): far
// above any real medium, far below float overflow even where thousands of volumes overlap.
constexpr double kMaxExtinction = 1e34;

[[noreturn]] void fail(const std::string& msg) { throw std::runtime_error(msg); }

bool finite(const Affine& a) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j)
            if (!std::isfinite(a.m[i][j])) return false;
    return true;
}

// How a method's majorant structures are tuned (build_volumes); a view may not change it.
Tuning tuning_of(Method m) {
    return m == Method::Auto ? Tuning::Choose
           : m == Method::Decomposition || m == Method::SpectralDecomposition ? Tuning::Control
                                                                               : Tuning::Plain;
}

Settings parse_settings(const Obj& d) {
    Settings s;
    s.spp = int(d.integer("spp"));
    s.time_limit = d.number("time_limit");
    s.sample_cap = int(d.integer("sample_cap"));
    s.sample_offset = int(d.integer("sample_offset"));
    s.adaptive_threshold = d.number("adaptive_threshold");
    s.adaptive_min_samples = int(d.integer("adaptive_min_samples"));
    s.light_passes = d.flag("light_passes");
    s.denoising_passes = d.flag("denoising_passes");
    s.film_transparent = d.flag("film_transparent");
    s.mist_pass = d.flag("mist_pass");
    s.cryptomatte = d.flag("cryptomatte");
    s.mist_start = float(d.number("mist_start"));
    s.mist_depth = float(d.number("mist_depth"));
    const std::string falloff = d.str("mist_falloff");
    s.mist_falloff = falloff == "LINEAR" ? 1.0f : falloff == "QUADRATIC" ? 2.0f : 0.5f;
    s.reuse_structures = d.flag("reuse_structures");
    s.max_bounces = int(d.integer("max_bounces"));
    s.seed = uint64_t(d.integer("seed"));
    s.threads = int(d.integer("threads"));
    s.tile_size = int(d.integer("tile_size"));
    s.octree_depth = int(d.integer("octree_depth"));
    s.octree_visit_cost = float(d.number("octree_visit_cost"));
    s.majorant_thinning = d.flag("majorant_thinning");
    s.method = parse_method(d.str("method"));
    s.scheme = parse_scheme(d.str("spectral_scheme"));
    if (s.scheme == SpectralScheme::Mis && (s.method == Method::SpectralDecomposition))
        throw SchemaError(d.at("spectral_scheme") +
                          ": spectral MIS tracks each channel with its own majorant and has no control; "
                          "use it with method 'spectral' (or 'auto'), not 'spectral-decomposition'");
    s.sobol = d.str("sampler") == "sobol";
    const std::string scatter = d.str("scatter");
    s.scatter = scatter == "reservoir" ? ScatterChoice::Reservoir
                                       : (scatter == "free-path" ? ScatterChoice::FreePath : ScatterChoice::Auto);
    s.equiangular = d.str("volume_sampling") == "multiple-importance";
    s.shadow = parse_shadow(d.str("shadow"));
    s.majorant_scale = float(d.number("majorant_scale"));
    s.step = float(d.number("step"));
    s.adjoint_splitting = d.flag("adjoint_splitting");
    s.adjoint_window = float(d.number("adjoint_window"));
    return s;
}

// A volume object's shader, reduced to what the tracker needs (Cycles'
// semantics, docs/cycles.md): media that scale a grid (or fill the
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

bool finite(const RGB& c) { return std::isfinite(c[0]) && std::isfinite(c[1]) && std::isfinite(c[2]); }

// `material`: the closures are one Principled Volume given as 'material' (its grid
// defaults to density_grid); k: the object density factor.
ShaderSpec parse_closures(const std::vector<Obj>& closures, bool material, const std::string& density_grid, float k) {
    ShaderSpec sh;
    for (const Obj& c : closures) {
        const std::string type = c.kind().name;
        const float w = float(c.number("weight")) * k;  // mix weight x object density factor
        if (!(w > 0.0f)) continue;
        if (type == "principled") {
            // (The schema's default for 'grid' is in words: '' in a shader list.)
            const std::string grid = c.has("grid") ? c.str("grid") : material ? density_grid : std::string();
            PrincipledVolume p;
            p.density = float(c.number("density")) * w;
            p.color = c.rgb("color");
            p.absorption_color = c.rgb("absorption_color");
            p.anisotropy = float(c.number("anisotropy"));
            Coefficients co = principled_coefficients(p);
            const std::string cgrid = c.str("color_grid");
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
            const float strength = float(c.number("emission_strength"));
            if (strength > 0.0f) sh.domain_emission += c.rgb("emission_color") * (strength * w);
            const float bb = float(c.number("blackbody_intensity"));
            if (bb > 0.0f) {
                Emitter e;
                e.kind = Emitter::Temperature;
                e.temperature = std::max(float(c.number("temperature")), 0.0f);
                e.intensity = bb;
                e.tint = c.rgb("blackbody_tint");
                e.weight = w;
                const std::string tgrid = c.str("temperature_grid");
                if (!tgrid.empty()) sh.blackbody.push_back({tgrid, e});
                else sh.domain_emission += e.at(1.0f);  // constant temperature: uniform in the domain
            }
        } else if (type == "scatter") {
            const float dens = std::max(float(c.number("density")), 0.0f) * w;
            add_medium(sh, c.str("grid"), clamp0(c.rgb("color")) * dens, RGB(0.0f), float(c.number("anisotropy")));
        } else if (type == "absorption") {
            const float dens = std::max(float(c.number("density")), 0.0f) * w;
            add_medium(sh, c.str("grid"), RGB(0.0f), clamp0(RGB(1.0f) - c.rgb("color")) * dens, 0.0f);
        } else if (type == "emission") {
            sh.domain_emission += clamp0(c.rgb("color")) * (std::max(float(c.number("strength")), 0.0f) * w);
        }
    }
    return sh;
}

ShaderSpec parse_shader(const Obj& d, const std::string& density_grid, float k) {
    if (d.has("shader")) return parse_closures(d.children("shader"), false, density_grid, k);
    return parse_closures({d.child("material")}, true, density_grid, k);
}

// One volume object as described, before anything is loaded.
struct VolumeDesc {
    std::string name, filepath;
    ShaderSpec shader;
    std::vector<std::string> grid_names;    // every grid the shader reads
    std::vector<std::string> domain_only;   // grids that only make the domain (loaded only if it is needed)
    std::vector<std::string> colour_grids;  // colour (vector) grids, read per component
    std::vector<GridEntry> arrays;  // for array volumes
    bool from_mesh = false;         // a mesh domain: `vertices` and `triangles`, no grids
    ArrayView vertices;
    std::vector<uint32_t> triangles;  // checked vertex indices, three per triangle
    int index_min[3] = {0, 0, 0};
    Affine object_to_world, index_to_world;
    bool from_file = false;
    float clipping = 0.001f;
    int padding = 1;
    float emission_rate = 1.0f;  // tentative collisions per voxel where it emits
    Precision precision = Precision::Full;  // of the scalar grids
    bool variable = false;                  // "variable" was asked for (read at half)
    bool needs_domain() const {
        return !shader.domain_emission.is_zero() ||
               std::any_of(shader.media.begin(), shader.media.end(), [](const MediumSpec& m) { return m.grid.empty(); });
    }
};

void push_unique(std::vector<std::string>& v, const std::string& s) {
    if (!s.empty() && std::find(v.begin(), v.end(), s) == v.end()) v.push_back(s);
}

// A mesh's triangles (of a mesh domain or a holdout) as vertex indices, each checked against
// `vertices` (indices travel as float32: whole numbers, at most 2^24 vertices).
std::vector<uint32_t> vertex_indices(const Obj& m, const ArrayView& vertices) {
    if (vertices.shape[0] > (int64_t(1) << 24))
        throw SchemaError(m.at("vertices") + ": more than 2^24 vertices (indices travel as float32)");
    const ArrayView t = m.array("triangles");
    std::vector<uint32_t> out(t.size());
    for (size_t i = 0; i < t.size(); ++i) {
        const float x = t.data[i];
        if (!(x >= 0.0f) || x != std::floor(x) || x >= float(vertices.shape[0]))
            throw SchemaError(m.at("triangles") + ": row " + std::to_string(i / 3) + " holds " + std::to_string(x) +
                              ", not a vertex index (0 .. " + std::to_string(vertices.shape[0] - 1) + ")");
        out[i] = uint32_t(x);
    }
    return out;
}

VolumeDesc parse_volume(const Obj& d, size_t i) {
    VolumeDesc v;
    v.name = d.has("name") ? d.str("name") : "volume " + std::to_string(i);
    // A mesh domain reads no grid: its default material fills the mesh (as in Cycles, where
    // the missing density attribute reads as 1).
    v.from_mesh = d.has("mesh");
    // A mesh domain may carry fields sampled inside it (procedural density, temperature and
    // colour: arrays placed by index_to_world); the mesh still bounds the medium.
    const bool sampled = v.from_mesh && (d.has("density_array") || d.has("grids"));
    const std::string density_grid = v.from_mesh && !sampled ? std::string() : d.str("grid");
    v.shader = parse_shader(d, density_grid, float(d.number("density_scale")));
    v.clipping = float(d.number("clipping"));
    v.padding = int(d.integer("padding"));
    v.emission_rate = float(d.number("emission_rate"));
    const std::string precision = d.str("precision");
    v.variable = precision == "variable";
    v.precision = precision == "full" ? Precision::Full : Precision::Half;
    for (const MediumSpec& m : v.shader.media) push_unique(v.grid_names, m.grid);
    for (const MediumSpec& m : v.shader.media) push_unique(v.colour_grids, m.colour_grid);
    for (const BlackbodySpec& b : v.shader.blackbody) push_unique(v.grid_names, b.grid);
    // Cycles shades the box of every grid the shader requests (even one it does
    // not read with these settings); the add-on names them. They matter only
    // where a closure fills the domain, so only then are they loaded: a grid the
    // material does not use never causes an error.
    for (const std::string& g : d.strings("domain_grids"))
        if (std::find(v.grid_names.begin(), v.grid_names.end(), g) == v.grid_names.end() &&
            std::find(v.colour_grids.begin(), v.colour_grids.end(), g) == v.colour_grids.end())
            push_unique(v.domain_only, g);
    if (v.from_mesh) {
        for (const char* k : {"filepath", "domain_grids"})
            if (d.has(k))
                throw SchemaError(d.at(k) + ": volume '" + v.name + "' is a mesh domain, which reads no VDB (drop '" +
                                  k + "' or 'mesh')");
        if (!sampled)
            for (const char* k : {"grids", "grid"})
                if (d.has(k))
                    throw SchemaError(d.at(k) + ": volume '" + v.name + "' is a mesh domain without sampled fields "
                                      "(density_array, grids), so it reads no grids (drop '" + k + "' or 'mesh')");
        std::vector<std::string> named = v.grid_names;
        for (const std::string& g : v.colour_grids) push_unique(named, g);
        if (!sampled && !named.empty())
            throw SchemaError(d.at("shader") + ": volume '" + v.name + "' is a mesh domain, but its closures read grid(s) " +
                              "'" + named[0] + "'" + (named.size() > 1 ? " and more" : "") +
                              "; a mesh domain without sampled fields (density_array, grids) has no grids (name none: '' "
                              "fills the mesh)");
        const Obj m = d.child("mesh");
        v.vertices = m.array("vertices");
        v.triangles = vertex_indices(m, v.vertices);
        if (!sampled) return v;
    } else if (v.grid_names.empty() && v.colour_grids.empty() && v.domain_only.empty()) {
        // With no grid read, the domain still comes from the volume's grid (a mesh's is its box).
        v.domain_only.push_back(density_grid);
    }
    if (d.has("filepath")) {
        v.from_file = true;
        v.filepath = d.str("filepath");
        v.object_to_world = d.matrix("matrix");
    } else if (d.has("density_array") || sampled) {
        d.index3("index_min", v.index_min);
        v.index_to_world = d.matrix("index_to_world");
        if (d.has("density_array")) {
            GridEntry density;
            density.name = density_grid;
            density.array = d.array("density_array");
            if (density.array.shape.size() != 3)
                throw SchemaError(d.at("density_array") +
                                  ": must be a scalar 3D array [x][y][z] (a colour goes in 'grids')");
            v.arrays.push_back(density);
        }
        for (GridEntry& e : d.grid_map("grids")) {
            for (const GridEntry& x : v.arrays)
                if (x.name == e.name)
                    throw SchemaError(d.at("grids") + ": grid '" + e.name + "' is also the density_array's name");
            v.arrays.push_back(e);
        }
        for (GridEntry& e : v.arrays) {
            if (!e.own_transform) e.index_to_world = v.index_to_world;
            if (!e.own_min) std::copy(v.index_min, v.index_min + 3, e.index_min);
        }
    } else {
        throw SchemaError(d.path() + ": volume '" + v.name + "' needs a 'filepath', a 'density_array' or a 'mesh'");
    }
    return v;
}

// A grid with its own index -> world map (each grid of a VDB has its transform).
struct Placed {
    GridPtr grid;
    Affine index_to_world;
};

// Component ranges of a colour grid (over its voxels and tiles, with the background 0):
// the bounds the majorants use for a Color Attribute medium.
void value_range(const Grid& g, RGB& lo, RGB& hi, BuildProgress& progress) {
    lo = hi = RGB(0.0f);
    auto add = [&](const RGB& a) {
        for (int c = 0; c < 3; ++c) lo[c] = std::min(lo[c], a[c]), hi[c] = std::max(hi[c], a[c]);
    };
    auto scan = [&](const auto& grid, auto&& to_rgb) {
        const auto& tree = grid.tree();
        const auto* leaf = tree.getFirstLeaf();
        for (uint32_t i = 0; i < tree.nodeCount(0); ++i) {
            if ((i & 1023) == 0) progress.check();
            for (uint32_t n = 0; n < 512; ++n) add(to_rgb(leaf[i].getValue(n)));
        }
        for_each_tile(tree, [&](const nanovdb::Coord&, int, const auto& v, bool active) {
            if (active) add(to_rgb(v));
        });
    };
    if (g.vector) scan(*g.vector, [](const nanovdb::Vec3f& v) { return RGB(v[0], v[1], v[2]); });
    else g.visit_scalar([&](const auto& s) { scan(s, [](float v) { return RGB(v); }); });
}

// A Color Attribute medium: the colour grid, the map into its index space and the
// upper bounds the majorants use. `density_to_world` maps the medium's index space to
// the world; the colour grid has its own map.
void set_colour(Volume& vol, const Affine& density_to_world, const Placed& a, const MediumSpec& m,
                BuildProgress& progress) {
    RGB lo, hi;
    value_range(*a.grid, lo, hi, progress);
    RGB smax(0.0f), kmax(0.0f);
    for (int c = 0; c < 3; ++c) {
        // S = c a is monotone in a, and so is k max(1 - c a, 0): the extremes of a bound both.
        smax[c] = std::max(m.c[c] * hi[c], m.c[c] * lo[c]);
        kmax[c] = std::max(m.k[c], m.k[c] * std::max(1.0f - m.c[c] * lo[c], 0.0f));  // m.k: outside the grid
        smax[c] = std::max(smax[c], 0.0f);
    }
    if (!(std::abs(a.index_to_world.det3()) > 1e-30) || !finite(a.index_to_world))
        fail("colour grid '" + m.colour_grid + "' has a degenerate (zero-scale) transform");
    vol.colour = a.grid;
    vol.colour_map = a.index_to_world.inverse() * density_to_world;
    vol.colour_c = m.c;
    vol.colour_scale = m.d;
    vol.colour_k = m.k;
    vol.coeff.sigma_s = smax * m.d;
    vol.coeff.sigma_t = (smax + kmax) * m.d;
}

std::string quoted_list(const std::vector<std::string>& v) {
    std::string s;
    for (const auto& x : v) s += (s.empty() ? "'" : ", '") + x + "'";
    return s;
}

// Loads the grids and turns one volume object into tracker volumes: one per
// medium, plus emitters. Throws (with a message naming the reason) when the
// volume cannot be built; warnings go to `warnings`.
std::vector<Volume> build_volumes(VolumeDesc& v, const Settings& st, std::vector<std::string>& warnings,
                                  BuildProgress& progress, double f0, double f1, MajorantCache& majorants,
                                  double& load_seconds) {
    const std::string what = "volume '" + v.name + "'";
    std::map<std::string, Placed> grids;    // density, temperature and domain grids
    std::map<std::string, Placed> colours;  // colour grids
    const bool need_domain = v.needs_domain();
    std::vector<std::string> domain_only;
    if (need_domain) domain_only = v.domain_only;
    // Progress steps: each grid read, the arrays, the domain, each tracker volume.
    const size_t steps = v.grid_names.size() + v.colour_grids.size() + domain_only.size() + 2 +
                         v.shader.media.size() + 1 + v.shader.blackbody.size();
    size_t step = 0;
    auto stage = [&](const std::string& s) {
        progress.check();
        progress.set(std::min(f1, f0 + (f1 - f0) * double(step++) / double(steps)), s);
    };
    const auto load_t0 = std::chrono::steady_clock::now();
    if (v.variable)
        warnings.push_back(what + ": Variable precision (variable-bit quantisation) is not supported; its grids "
                           "are held at Half precision (16 bits per voxel), so they take more memory than Cycles' "
                           "and may differ from its image within the quantisation");
    std::shared_ptr<const MeshBoundary> mesh;
    if (v.from_mesh) {
        stage("building the mesh of '" + v.name + "'");
        std::vector<float> verts(v.vertices.data, v.vertices.data + v.vertices.size());
        try {
            mesh = std::make_shared<const MeshBoundary>(std::move(verts), v.triangles);
        } catch (const std::runtime_error& e) {
            fail(e.what());
        }
        if (mesh->open_edges() > 0)
            warnings.push_back(what + ": its mesh is not closed or not consistently oriented (" +
                               std::to_string(mesh->open_edges()) +
                               " edges are not shared by exactly two faces facing the same way); Nimbus fills "
                               "where its faces wind around a point, which may differ from Cycles");
    }
    if (v.from_file) {
        if (!finite(v.object_to_world)) fail("its object matrix is not finite");
        auto load = [&](const std::string& g, const std::string& role) {
            stage("loading '" + v.name + "' (" + role + "'" + g + "')");
            GridPtr grid = load_vdb_grid(v.filepath, g, v.precision, &progress);
            return Placed{grid, v.object_to_world * grid->index_to_file};
        };
        for (const std::string& g : v.grid_names) {
            Placed p = load(g, "grid ");
            if (!p.grid->is_scalar()) {
                check_vdb_grid_type(v.filepath, g, false);  // says what the grid holds
                fail("grid '" + g + "' in '" + v.filepath + "' holds vectors; a density needs a scalar grid");
            }
            grids[g] = p;
        }
        for (const std::string& g : v.colour_grids) colours[g] = load(g, "colour grid ");
        // Cycles' domain counts vector grids too (their components' boxes).
        for (const std::string& g : domain_only) grids[g] = load(g, "grid for the domain ");
    } else if (!v.arrays.empty()) {
        if (!finite(v.index_to_world)) fail("its index_to_world matrix is not finite");
        stage("reading '" + v.name + "' (arrays)");
        std::map<std::string, const GridEntry*> given;
        for (const GridEntry& e : v.arrays) given[e.name] = &e;
        auto grid_of = [&](const std::string& g, const char* role) -> Placed {
            auto it = given.find(g);
            if (it == given.end()) {
                std::vector<std::string> names;
                for (const GridEntry& e : v.arrays) names.push_back(e.name);
                fail(std::string("the shader reads ") + role + " '" + g + "', which was not given (grids: " +
                     quoted_list(names) + ")");
            }
            const ArrayView& a = it->second->array;
            const int n[3] = {int(a.shape[0]), int(a.shape[1]), int(a.shape[2])};
            const int comp = a.shape.size() == 4 ? 3 : 1;  // [x][y][z][3]: a colour
            if (comp == 3 && std::string(role) == "grid")
                fail("grid '" + g + "' holds colours (an [x][y][z][3] array); a density or temperature needs a "
                     "scalar array");
            if (!finite(it->second->index_to_world)) fail("grid '" + g + "' has a non-finite index_to_world matrix");
            GridPtr grid = grid_from_dense(g, it->second->index_min, n, a.data, size_t(n[1]) * n[2] * comp,
                                           size_t(n[2]) * comp, size_t(comp), it->second->index_to_world, comp,
                                           &progress, v.precision);
            return Placed{grid, it->second->index_to_world};
        };
        for (const std::string& g : v.grid_names) grids[g] = grid_of(g, "grid");
        for (const std::string& g : domain_only) grids[g] = grid_of(g, "grid");
        for (const std::string& g : v.colour_grids) colours[g] = grid_of(g, "colour grid");  // scalar: grey colour
    }
    load_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - load_t0).count();
    auto report = [&](const std::string& name, const Grid& g, bool colour) {
        const char* kind = colour ? "colour grid" : "grid";
        if (g.nonfinite_replaced > 0)
            warnings.push_back(what + ": " + std::to_string(g.nonfinite_replaced) + (g.vector ? " NaN/Inf values in " : " NaN/Inf voxels in ") +
                               kind + " '" + name + "' were set to 0");
        if (g.negative_voxels > 0 && !colour)
            warnings.push_back(what + ": " + std::to_string(g.negative_voxels) + " negative voxels in grid '" + name +
                               "' read as 0 (as in Cycles)");
        if (!colour && !(g.max_abs() > 0.0f))
            warnings.push_back(what + ": grid '" + name + "' is empty (no non-zero voxels)" +
                               (std::count(domain_only.begin(), domain_only.end(), name) ? "" : "; it adds nothing"));
    };
    for (auto& [name, g] : grids) report(name, *g.grid, false);
    for (auto& [name, g] : colours) report(name, *g.grid, true);

    // The method's structure: decomposition methods tune it for a control; auto for whichever
    // the cost model prefers (plan_scene then picks the method the structures were tuned for).
    const Tuning tuning = tuning_of(st.method);
    std::vector<Volume> out;
    auto add = [&](Volume&& vol, const Affine& index_to_world) {
        stage("building '" + vol.name + "'");
        if (!finite(vol.coeff.sigma_t) || !finite(vol.coeff.sigma_s) || vol.coeff.sigma_t.max() > 1e30f)
            fail("its extinction overflows (density x density scale is too large)");
        if (vol.emits() && !(vol.emitter.radiance.max() < 1e30f && finite(vol.emitter.radiance)))
            fail("its emission overflows");
        vol.boundary = mesh;
        finalize_volume(vol, index_to_world, st.octree_depth, st.octree_visit_cost, tuning, majorants, &progress,
                        st.reuse_structures, st.majorant_thinning);
        // Extinction beyond float range (sigma x density over ~1e34 per unit length) would
        // overflow inside the tracker, where clamping mu_t and mu_s apart loses the albedo.
        // Scaling both down keeps the albedo, and the medium stays as opaque: its free paths
        // are far below the float resolution of positions either way.
        const double peak = vol.emits() ? 0.0 : double(vol.coeff.sigma_t.max()) * double(vol.maj().global().dmax);
        if (peak > kMaxExtinction) {
            const float f = float(kMaxExtinction / peak);
            vol.coeff.sigma_t *= f;
            vol.coeff.sigma_s *= f;
            vol.colour_scale *= f;
            char buf[64];
            std::snprintf(buf, sizeof buf, "%.3g", peak);
            warnings.push_back(what + ": extinction up to " + buf +
                               " per unit length is beyond float range; it renders as 1e34, as opaque and "
                               "with the same albedo");
        }
        out.push_back(std::move(vol));
    };
    const ShaderSpec& sh = v.shader;
    IndexBox domain;
    Affine domain_to_world;
    if (mesh) {
        // The mesh's box as 64^3 cells (the voxel length that emission rates and ray-marching
        // steps count in), padded so that rounding at the faces cuts nothing off.
        constexpr int kCells = 64;
        Affine m;
        for (int a = 0; a < 3; ++a) {
            const float lo = mesh->lo()[a], hi = mesh->hi()[a];
            const float pad = 1e-4f * std::max(hi - lo, 1e-6f * std::max(std::abs(lo), std::abs(hi)));
            if (!(hi - lo > 0.0f))
                fail(std::string("its mesh is flat along ") + "xyz"[a] + " (no inside to fill)");
            m.m[a][a] = (hi - lo + 2 * pad) / kCells;
            m.m[a][3] = lo - pad;
        }
        domain_to_world = m;
        for (int a = 0; a < 3; ++a) domain.lo[a] = 0, domain.hi[a] = kCells - 1;
    } else if (need_domain) {
        std::vector<PlacedGrid> all;
        for (auto& [name, g] : grids) all.push_back({g.grid.get(), g.index_to_world});
        for (auto& [name, g] : colours) all.push_back({g.grid.get(), g.index_to_world});
        // The domain lives in the index space of the first grid the shader names (any would do).
        const std::string ref = !v.grid_names.empty() ? v.grid_names[0] : !domain_only.empty() ? domain_only[0] : "";
        domain_to_world = !ref.empty() ? grids.at(ref).index_to_world : colours.begin()->second.index_to_world;
        stage("building the domain of '" + v.name + "'");
        domain = domain_box(all, domain_to_world, v.clipping, v.padding, &progress);
    }
    for (size_t i = 0; i < sh.media.size(); ++i) {
        const MediumSpec& m = sh.media[i];
        Volume vol;
        vol.name = sh.media.size() > 1 ? v.name + " [" + std::to_string(i + 1) + "]" : v.name;
        Affine to_world = domain_to_world;
        if (m.grid.empty()) {
            vol.box = domain;
        } else {
            vol.grid = grids.at(m.grid).grid;
            to_world = grids.at(m.grid).index_to_world;
        }
        vol.coeff = m.coeff;
        if (!m.colour_grid.empty()) set_colour(vol, to_world, colours.at(m.colour_grid), m, progress);
        add(std::move(vol), to_world);
    }
    if (!sh.domain_emission.is_zero()) {
        Volume vol;
        vol.name = v.name + " (emission)";
        vol.box = domain;
        vol.emitter.kind = Emitter::Domain;
        vol.emitter.radiance = sh.domain_emission;
        vol.emitter.rate = v.emission_rate;
        add(std::move(vol), domain_to_world);
    }
    for (const BlackbodySpec& b : sh.blackbody) {
        const Placed& src = grids.at(b.grid);
        Volume vol;
        vol.name = v.name + " (blackbody '" + b.grid + "')";
        vol.grid = src.grid;
        vol.emitter = b.e;
        vol.emitter.rate = v.emission_rate;
        add(std::move(vol), src.index_to_world);
    }
    return out;
}

// A point, spot or area light (Cycles' conventions; the add-on resolves Blender's settings).
LocalLight parse_light(const Obj& d) {
    LocalLight l;
    const std::string type = d.str("type");
    const std::string what = d.path() + " (light '" + (d.has("name") ? d.str("name") : type) + "')";
    if (type == "POINT") l.type = LocalLight::Point;
    else if (type == "SPOT") l.type = LocalLight::Spot;
    else l.type = LocalLight::Area;
    l.power = d.rgb("power");
    l.normalized = d.flag("normalize");
    l.visible_camera = d.flag("visible_camera");
    l.visible_volume = d.flag("visible_volume");
    l.volume_factor = std::max(float(d.number("volume_factor")), 0.0f);
    l.pos = d.vec3("position");
    l.radius = std::max(float(d.number("radius")), 0.0f);
    l.sphere = !d.flag("soft_falloff");
    if (l.type == LocalLight::Spot) {
        Affine m = d.matrix("matrix");
        if (!finite(m) || !(std::abs(m.det3()) > 1e-30)) throw SchemaError(what + ": the matrix is zero-scale or not finite");
        l.world_to_light = m.inverse();
        const float size = std::min(std::max(float(d.number("spot_size")), 0.0f), kPi);
        const float blend = std::min(std::max(float(d.number("spot_blend")), 0.0f), 1.0f);
        l.cos_half = std::cos(0.5f * size);
        l.spot_smooth = blend > 0.0f ? 1.0f / ((1.0f - l.cos_half) * blend) : kInf;
    }
    if (l.type == LocalLight::Area) {
        for (const char* k : {"u", "v", "normal"})
            if (!d.has(k)) throw SchemaError(what + ": an area light needs '" + k + "'");
        l.u = d.vec3("u");
        l.v = d.vec3("v");
        Vec3 n = d.vec3("normal");
        if (!(length(n) > 0.0f)) throw SchemaError(what + " has a zero normal");
        l.normal = normalize(n);
        l.ellipse = d.flag("ellipse");
        l.spread = std::min(std::max(float(d.number("spread")), 0.0f), kPi);
    }
    l.finalize();
    return l;
}

void parse_camera(const Obj& cd, Camera& cam) {
    cam.ortho = cd.str("type") == "ORTHO";
    cam.to_world = cd.matrix("matrix");
    if (!finite(cam.to_world)) throw SchemaError("camera.matrix: not finite");
    // Blender ignores camera scale: keep only rotation and translation.
    for (int j = 0; j < 3; ++j) {
        Vec3 col = cam.to_world.column(j);
        float len = length(col);
        if (!(len > 0.0f) || !std::isfinite(len)) throw SchemaError("camera.matrix: the camera matrix is degenerate");
        for (int i = 0; i < 3; ++i) cam.to_world.m[i][j] /= len;
    }
    ArrayView frame = cd.array("frame");
    for (int k = 0; k < 4; ++k) cam.frame[k] = Vec3(frame.data[k * 3], frame.data[k * 3 + 1], frame.data[k * 3 + 2]);
    cam.clip_start = float(cd.number("clip_start"));
    cam.clip_end = float(cd.number("clip_end"));
    cam.aperture = float(cd.number("aperture"));
    cam.focus = std::max(float(cd.number("focus_distance")), 1e-5f);
    cam.blades = int(cd.integer("blades"));
    cam.rotation = float(cd.number("rotation"));
    cam.ratio = float(cd.number("ratio"));
    if (!(cam.clip_end > cam.clip_start))
        throw SchemaError("camera: camera clipping: need 0 <= clip start < clip end, got " +
                          std::to_string(cam.clip_start) + " and " + std::to_string(cam.clip_end));
    if (!cam.ortho && !(cam.frame[0].z < 0.0f))
        throw SchemaError("camera.frame: perspective camera frame must lie in front of the camera (z < 0)");
}

void parse_world(const Obj& w, Scene& scene) {
    scene.world = w.rgb("color");
    if (!w.has("environment")) return;
    ArrayView arr = w.array("environment");
    const int h = int(arr.shape[0]), wd = int(arr.shape[1]), ch = int(arr.shape[2]);
    if (double(h) * wd > 1.0e9) throw SchemaError(w.at("environment") + ": the environment map is too large");
    const float strength = float(w.number("strength"));
    std::vector<float> px(size_t(h) * wd * 3);
    size_t bad = 0;
    for (size_t i = 0; i < size_t(h) * wd; ++i)
        for (int k = 0; k < 3; ++k) {
            float v = arr.data[i * ch + k] * strength;
            if (!std::isfinite(v)) {
                v = 0.0f;
                ++bad;
            }
            px[i * 3 + k] = v;
        }
    if (bad) scene.warnings.push_back("the environment map has " + std::to_string(bad) +
                                      " NaN/Inf values; they were set to 0");
    if (!px.empty()) scene.environment = std::make_shared<const EnvironmentMap>(wd, h, std::move(px));
}

// The holdout surfaces (world space; indices checked as a mesh domain's), one Embree scene
// for each kind of ray that sees a different set of them.
void parse_holdouts(const Obj& d, Scene& scene) {
    const std::vector<Obj> all = d.children("holdouts");
    const char* flags[3] = {"visible_camera", "visible_shadow", "visible_scatter"};
    std::vector<std::vector<bool>> sets(3, std::vector<bool>(all.size()));
    std::vector<ArrayView> vertices;
    std::vector<std::vector<uint32_t>> indices;  // checked for every holdout, seen or not
    for (size_t i = 0; i < all.size(); ++i) {
        for (int k = 0; k < 3; ++k) sets[k][i] = all[i].flag(flags[k]);
        vertices.push_back(all[i].array("vertices"));
        indices.push_back(vertex_indices(all[i], vertices.back()));
    }
    for (int k = 0; k < 3; ++k) {
        for (int j = 0; j < k && !scene.occluders[k]; ++j)
            if (sets[j] == sets[k]) scene.occluders[k] = scene.occluders[j];
        if (scene.occluders[k] || std::find(sets[k].begin(), sets[k].end(), true) == sets[k].end()) continue;
        std::vector<float> verts;
        std::vector<uint32_t> tris;
        for (size_t i = 0; i < all.size(); ++i) {
            if (!sets[k][i]) continue;
            const ArrayView& v = vertices[i];
            const uint32_t base = uint32_t(verts.size() / 3);
            for (uint32_t x : indices[i]) tris.push_back(base + x);
            verts.insert(verts.end(), v.data, v.data + v.size());
            if (verts.size() / 3 > (size_t(1) << 31))
                throw SchemaError(all[i].at("vertices") + ": too many vertices in all");
        }
        if (!tris.empty())
            scene.occluders[k] = std::make_shared<const MeshBoundary>(std::move(verts), std::move(tris),
                                                                      MeshBoundary::Role::Occluders);
    }
}

// The world's Volume output: closures without grids (Cycles supports no volume attributes in
// the world), a homogeneous medium filling all space.
ShaderSpec parse_world_volume(const Obj& w, Scene& scene) {
    if (!w.has("volume")) return {};
    ShaderSpec sh = parse_closures(w.children("volume"), false, "", 1.0f);
    for (const MediumSpec& m : sh.media)
        if (!m.grid.empty() || !m.colour_grid.empty())
            throw SchemaError(w.at("volume") + ": the world volume reads grid '" +
                              (m.grid.empty() ? m.colour_grid : m.grid) +
                              "'; a world volume has no grids (Cycles supports no volume attributes in the world)");
    if (!sh.blackbody.empty())
        throw SchemaError(w.at("volume") + ": the world volume reads a temperature grid; a world volume has no grids");
    if (!sh.domain_emission.is_zero()) {
        scene.warnings.push_back("the world volume's emission is not rendered: Nimbus does not model an emitting "
                                 "medium that fills all space (its scattering and absorption are rendered)");
        sh.domain_emission = RGB(0.0f);
    }
    return sh;
}

}  // namespace

void set_resolution(const Obj& d, Camera& cam) {
    ArrayView res = d.array("resolution");
    cam.width = int(res.data[0]);
    cam.height = int(res.data[1]);
}

// The built scene seen through its camera and settings: a zero-area view frame
// (orthographic scale 0, say) sees no volume, and Cycles shows the world there; then the
// plan for the settings. `built` keeps everything as built, for other views.
std::shared_ptr<Scene> finish_view(std::shared_ptr<const Scene> built, const Camera& camera, const Settings& settings) {
    auto scene = std::make_shared<Scene>(*built);  // volumes share their grids and structures
    scene->built = built;
    scene->camera = camera;
    scene->settings = settings;
    scene->plan = Plan();
    if (camera.degenerate_frame()) {
        scene->warnings.push_back("the camera's view frame has zero area (orthographic scale 0?); only the world "
                                  "is rendered");
        scene->volumes.clear();
        for (LocalLight& l : scene->lights) l.visible_camera = false;
        for (SunLight& s : scene->suns) s.visible_camera = false;
    }
    plan_scene(*scene);
    return scene;
}

std::shared_ptr<Scene> build_scene(const Value& desc, BuildProgress* progress_in) {
    validate_scene(desc);
    BuildProgress local;
    BuildProgress& progress = progress_in ? *progress_in : local;
    const Obj d = scene_root(desc);
    auto scene = std::make_shared<Scene>();
    scene->settings = parse_settings(d.child("settings"));

    Camera& cam = scene->camera;
    parse_camera(d.child("camera"), cam);
    if (d.has("resolution")) set_resolution(d, cam);
    parse_world(d.child("world"), *scene);
    for (const Obj& s : d.children("suns")) {
        SunLight sun;
        Vec3 dir = s.vec3("to_light");
        if (!(length(dir) > 0.0f)) throw SchemaError(s.at("to_light") + ": sun direction is zero");
        sun.to_light = normalize(dir);
        sun.irradiance = s.rgb("irradiance");
        sun.angle = std::min(std::max(float(s.number("angle")), 0.0f), kPi);
        sun.normalize = s.flag("normalize");
        sun.visible_camera = s.flag("visible_camera");
        sun.visible_volume = s.flag("visible_volume");
        sun.volume_factor = std::max(float(s.number("volume_factor")), 0.0f);
        sun.finalize();
        scene->suns.push_back(sun);
    }
    for (const Obj& l : d.children("lights")) scene->lights.push_back(parse_light(l));
    const ShaderSpec world_volume = parse_world_volume(d.child("world"), *scene);
    parse_holdouts(d, *scene);

    std::vector<VolumeDesc> descs;
    {
        size_t i = 0;
        for (const Obj& v : d.children("volumes")) descs.push_back(parse_volume(v, i++));
    }
    const Settings& st = scene->settings;
    MajorantCache majorants;  // instances of one grid share its structure
    for (size_t i = 0; i < descs.size(); ++i) {
        progress.check();
        const double f0 = double(i) / descs.size(), f1 = double(i + 1) / descs.size();
        // One bad volume never blanks the frame: it is left out with one message.
        std::vector<std::string> warnings;
        try {
            std::vector<Volume> built =
                build_volumes(descs[i], st, warnings, progress, f0, f1, majorants, scene->load_seconds);
            for (Volume& v : built) {
                v.object = int(i);
                scene->build_seconds += v.build_seconds;
                scene->volumes.push_back(std::move(v));
            }
        } catch (const Cancelled&) {
            throw;
        } catch (const std::exception& e) {
            const std::string prefix = "volume '" + descs[i].name + "'";
            std::string msg = e.what();
            scene->errors.push_back(msg.compare(0, prefix.size(), prefix) == 0 ? msg : prefix + ": " + msg);
        }
        for (std::string& w : warnings) scene->warnings.push_back(std::move(w));
    }
    for (size_t i = 0; i < world_volume.media.size(); ++i) {
        const MediumSpec& m = world_volume.media[i];
        Volume vol;
        vol.name = world_volume.media.size() > 1 ? "world volume [" + std::to_string(i + 1) + "]" : "world volume";
        vol.everywhere = true;
        for (int a = 0; a < 3; ++a) vol.box.lo[a] = vol.box.hi[a] = 0;
        vol.coeff = m.coeff;
        if (!finite(vol.coeff.sigma_t) || !finite(vol.coeff.sigma_s) || vol.coeff.sigma_t.max() > float(kMaxExtinction))
            throw SchemaError("world.volume: its extinction overflows (density too large)");
        finalize_volume(vol, Affine(), st.octree_depth, st.octree_visit_cost, tuning_of(st.method), majorants, &progress);
        scene->volumes.push_back(std::move(vol));
        scene->world_volume = true;
    }
    progress.set(1.0, "planning");
    for (const Volume& v : scene->volumes) {
        if (!v.coeff.grey()) scene->chromatic = true;
        if (v.emits()) scene->emissive = true;
    }
    return finish_view(scene, scene->camera, scene->settings);
}

std::shared_ptr<Scene> view_scene(const Scene& base, const Value& view) {
    validate_view(view);
    const Obj d = view_root(view);
    Camera camera = base.camera;
    Settings settings = base.settings;
    if (d.has("camera")) {
        Camera c;
        parse_camera(d.child("camera"), c);
        c.width = camera.width, c.height = camera.height;
        camera = c;
    }
    if (d.has("resolution")) set_resolution(d, camera);
    if (d.has("settings")) {
        const Obj so = d.child("settings");
        const Settings st = parse_settings(so);
        const Settings& b = base.settings;
        auto fixed = [&](const char* key, bool same, const std::string& was, const std::string& now) {
            if (!same)
                throw SchemaError(so.at(key) + ": the scene's majorant structures were built for " + was + ", not " +
                                  now + "; build the scene again for that (SceneLoader)");
        };
        fixed("method", tuning_of(st.method) == tuning_of(b.method), "method '" + method_name(b.method) + "'",
              "'" + method_name(st.method) + "'");
        fixed("octree_depth", st.octree_depth == b.octree_depth, std::to_string(b.octree_depth),
              std::to_string(st.octree_depth));
        fixed("octree_visit_cost", st.octree_visit_cost == b.octree_visit_cost, std::to_string(b.octree_visit_cost),
              std::to_string(st.octree_visit_cost));
        fixed("majorant_thinning", st.majorant_thinning == b.majorant_thinning,
              b.majorant_thinning ? "thinning" : "no thinning", st.majorant_thinning ? "thinning" : "no thinning");
        settings = st;
    }
    auto scene = finish_view(base.built ? base.built : std::make_shared<const Scene>(base), camera, settings);
    scene->load_seconds = scene->build_seconds = 0.0;  // a view reads and builds nothing
    return scene;
}

// ---------------------------------------------------------------- SceneLoader

SceneLoader::SceneLoader(Value desc) : desc_(std::move(desc)) {
    validate_scene(desc_);
    progress_.set(0.0, "starting");
    thread_ = std::thread([this] {
        std::shared_ptr<Scene> s;
        std::exception_ptr err;
        try {
            s = build_scene(desc_, &progress_);
        } catch (...) {
            err = std::current_exception();
        }
        std::lock_guard<std::mutex> lock(mutex_);
        scene_ = std::move(s);
        error_ = err;
        done_ = true;
        cv_.notify_all();
    });
}

SceneLoader::~SceneLoader() {
    cancel();
    if (thread_.joinable()) thread_.join();
}

bool SceneLoader::done() const {
    std::lock_guard<std::mutex> lock(mutex_);
    return done_;
}

bool SceneLoader::wait(double timeout_s) {
    std::unique_lock<std::mutex> lock(mutex_);
    if (!(timeout_s >= 0.0)) timeout_s = 0.0;
    timeout_s = std::min(timeout_s, 1e7);
    return cv_.wait_for(lock, std::chrono::duration<double>(timeout_s), [this] { return done_; });
}

std::shared_ptr<Scene> SceneLoader::scene() {
    std::unique_lock<std::mutex> lock(mutex_);
    cv_.wait(lock, [this] { return done_; });
    if (error_) std::rethrow_exception(error_);
    return scene_;
}

}  // namespace nimbus
