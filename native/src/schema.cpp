#include "schema.h"
#include <algorithm>
#include <cmath>
#include <cstdio>

namespace nimbus {
namespace {

constexpr double kPiD = 3.14159265358979323846;

// Table helpers: one line per key below.
KeySpec key(const char* name, KeyType t, const char* doc) {
    KeySpec k;
    k.name = name;
    k.type = t;
    k.doc = doc;
    return k;
}
KeySpec num(const char* name, double def, double lo, double hi, const char* doc, const char* label = "") {
    KeySpec k = key(name, KeyType::Number, doc);
    k.def = {def};
    k.lo = lo;
    k.hi = hi;
    k.label = label;
    return k;
}
KeySpec integer(const char* name, double def, double lo, double hi, const char* doc, const char* label = "") {
    KeySpec k = num(name, def, lo, hi, doc, label);
    k.type = KeyType::Int;
    return k;
}
KeySpec flag(const char* name, bool def, const char* doc) {
    KeySpec k = key(name, KeyType::Bool, doc);
    k.def = {def ? 1.0 : 0.0};
    return k;
}
KeySpec text(const char* name, const char* def, const char* doc) {
    KeySpec k = key(name, KeyType::String, doc);
    k.def_text = def;
    return k;
}
KeySpec choice(const char* name, const char* def, std::vector<std::string> choices, const char* doc,
               const char* label = "") {
    KeySpec k = key(name, KeyType::Choice, doc);
    k.def_text = def;
    k.choices = std::move(choices);
    k.label = label;
    return k;
}
KeySpec colour(const char* name, double r, double g, double b, const char* doc) {
    KeySpec k = key(name, KeyType::RGB, doc);
    k.def = {r, g, b};
    return k;
}
KeySpec object(const char* name, KeyType t, const char* kind, const char* doc) {
    KeySpec k = key(name, t, doc);
    k.kind = kind;
    return k;
}
KeySpec required(KeySpec k) {
    k.required = true;
    return k;
}
KeySpec in_words(KeySpec k, const char* def_text) {
    k.def_text = def_text;
    return k;
}

std::vector<std::string> method_choices() {
    return {"auto", "delta", "decomposition", "spectral", "spectral-decomposition", "weighted-delta", "ray-marching"};
}

std::vector<KindSpec> make_schema() {
    const double big = 1e30, pi = kPiD;
    std::vector<KindSpec> s;
    s.push_back({"scene", "The whole description handed to Session, SceneLoader and the test entry points.", {
        in_words(key("resolution", KeyType::Resolution, "image width and height in pixels (1..65536 each, "
                     "at most 4e8 pixels)"), "(64, 64)"),
        required(object("camera", KeyType::Object, "camera", "the camera")),
        object("volumes", KeyType::ObjectList, "volume", "volume objects"),
        object("suns", KeyType::ObjectList, "sun", "sun (distant) lights"),
        object("lights", KeyType::ObjectList, "light", "point, spot and area lights"),
        object("world", KeyType::Object, "world", "the background"),
        object("holdouts", KeyType::ObjectList, "holdout",
               "surfaces without a volume material: black holdouts that end rays and block light"),
        object("settings", KeyType::Object, "settings", "render settings"),
    }});
    s.push_back({"view", "What Scene.with_view changes on a built scene: the camera, the image size and the "
                 "sampling settings (the volumes, lights and world stay as built).", {
        in_words(key("resolution", KeyType::Resolution, "image width and height in pixels"), "the scene's"),
        object("camera", KeyType::Object, "camera", "the camera (absent: the scene's)"),
        object("settings", KeyType::Object, "settings",
               "render settings, replacing the scene's (absent: the scene's); those the scene's structures were "
               "built for (the method's majorant tuning, octree depth and visit cost) must stay the same"),
    }});
    s.push_back({"settings", "How to render.", {
        integer("spp", 16, 1, 1 << 24, "samples per pixel (the target in progressive mode)", "samples per pixel"),
        num("time_limit", 0, 0, 7 * 24 * 3600.0, "seconds; > 0 renders progressively until the limit",
            "time limit"),
        flag("light_passes", true,
             "keep the Volume Direct, Volume Indirect and Emission passes (off: Combined only, 36 bytes less "
             "per pixel; the viewport reads none)"),
        flag("mist_pass", false,
             "keep the Mist pass: 1 - the mean of (1 - mist) at the camera distance of the camera ray's first "
             "real collision in a volume (Cycles' definition at a surface; the background's mist is 1)"),
        flag("cryptomatte", false,
             "keep per-pixel coverage of each volume description (Cryptomatte): the share of camera samples whose "
             "first real collision lies in it, weighted by the path weight"),
        num("mist_start", 5, 0, 1e30, "World > Mist Pass > Start: distance where the mist begins", "mist start"),
        num("mist_depth", 25, 1e-6, 1e30, "World > Mist Pass > Depth: distance over which it rises to 1",
            "mist depth"),
        choice("mist_falloff", "QUADRATIC", {"QUADRATIC", "LINEAR", "INVERSE_QUADRATIC"},
               "World > Mist Pass > Falloff: mist^2, mist, or sqrt(mist)", "mist falloff"),
        flag("film_transparent", false,
             "Cycles' Film > Transparent: the background seen straight through the volumes is transparent "
             "(alpha = 1 - transmittance, without the background's colour)"),
        flag("denoising_passes", false,
             "also keep the Denoising Albedo and Denoising Normal passes (Cycles' features of a camera ray's "
             "volume segment, for a denoiser; 24 bytes more per pixel, one lookup more per camera path that "
             "scatters)"),
        flag("reuse_structures", false,
             "take a majorant structure alive in the process that was built for the same grid at another "
             "extinction or control (an edit then builds nothing; the image then depends on what was alive: the viewport's "
             "choice, not a final render's)"),
        integer("sample_cap", 0, 0, 1 << 24,
                "progressive mode: no pass past this many samples per pixel (0: the time limit alone ends it)",
                "sample cap"),
        integer("sample_offset", 0, 0, 1 << 24,
                "render samples [sample_offset, sample_offset + spp) of every pixel: ranges of one seed "
                "merge into the render of their union (a farm's ranges; Cycles' sample offset)",
                "sample offset"),
        num("adaptive_threshold", 0, 0, 1,
            "adaptive sampling (Cycles' Noise Threshold): a pixel stops once the difference between its mean and "
            "the mean of its odd samples, over the square root of its brightness, is below this; 0: off, every "
            "pixel takes spp samples", "noise threshold"),
        integer("adaptive_min_samples", 0, 0, 1 << 24,
                "samples before adaptive sampling may stop a pixel (0: Cycles' rule, ceil(16 / threshold^0.3), at "
                "least 4)", "adaptive min samples"),
        integer("max_bounces", 8, 0, 100000, "Cycles' meaning: up to max_bounces + 1 scattering vertices",
                "max bounces"),
        integer("seed", 0, -9.2e18, 9.2e18, "random seed (streams are per pixel and sample)"),
        integer("threads", 0, 0, 4096, "worker threads; 0 uses all cores", "threads"),
        integer("tile_size", 32, 8, 4096, "tile edge in pixels", "tile size"),
        integer("octree_depth", 12, 1, 16,
                "how fine majorant cells may get: at least the grid's power-of-two extent / 2^(depth - 1) "
                "voxels (1 = one cell per volume)",
                "octree depth"),
        num("octree_visit_cost", 0.25, 0.01, 1000, "majorant cell step cost in lookups, for the choice of cell size",
            "octree visit cost"),
        flag("majorant_thinning", true,
             "also keep finer majorant cells where the cost model says they pay: free paths' tentative collisions "
             "drawn with the walked cells are thinned by the finer bounds at their points (fewer lookups, the same "
             "estimators)"),
        choice("method", "auto", method_choices(), "free-path sampling method", "method"),
        choice("scatter", "auto", {"auto", "free-path", "reservoir"},
               "scatter vertices: where the free path collides, or chosen per segment from its ratio-tracked "
               "tentative collisions (reservoir; direct light on every segment); auto: the reservoir under "
               "method auto where it pays (emitters, chromatic media, homogeneous media, optically thin "
               "media), else the free path", "scatter sampling"),
        choice("volume_sampling", "multiple-importance", {"distance", "multiple-importance"},
               "single scattering from point, spot and area lights: at the free path's vertices only "
               "(distance), or also at an equiangular point per segment and light, weighted against them "
               "(multiple-importance, as Cycles' default)", "volume sampling"),
        choice("sampler", "sobol", {"random", "sobol"},
               "numbers for the pixel, lens, channel, free-path and shadow-ray distances, light, phase and roulette "
               "decisions: independent random, or the pixel's Owen-scrambled Sobol sequence", "sampler"),
        choice("spectral_scheme", "history", {"max", "average", "history", "mis"},
               "how spectral tracking picks events from the channels; 'mis': each free path tracks a hero "
               "channel with its own majorant, weighted by the balance heuristic over the channels (spectral MIS)",
               "spectral scheme"),
        choice("shadow", "auto", {"auto", "track-length", "ratio", "residual-ratio", "unbiased-ray-marching", "telescoping"},
               "shadow-ray estimator",
               "shadow estimator"),
        num("majorant_scale", 1, 0.01, 100, "scales every majorant; < 1 is non-bounding on purpose",
            "majorant scale"),
        num("step", 1, 0.01, 1000, "ray-marching step in voxels", "ray marching step"),
        flag("adjoint_splitting", false,
             "adjoint-driven Russian roulette and splitting (Vorba and Krivanek 2016): a short pre-pass of fixed "
             "seed estimates the radiance paths carry back from each region and each part of the image's value; "
             "at every path vertex a weight window on their ratio splits paths worth more than their share and "
             "ends, by roulette, those worth less (unbiased)"),
        num("adjoint_window", 5, 1.01, 1000,
            "width of the adjoint weight window (its upper bound over its lower): narrower splits and ends more paths",
            "adjoint window"),
    }});
    s.push_back({"camera", "Blender's camera: its world matrix and Camera.view_frame().", {
        choice("type", "PERSP", {"PERSP", "ORTHO"}, "perspective or orthographic", "camera type"),
        in_words(key("matrix", KeyType::Matrix, "camera to world, 4 rows of 4 (scale is ignored, as in Blender)"),
                 "identity"),
        required(key("frame", KeyType::Frame, "view frame corners in camera space: top-right, bottom-right, "
                     "bottom-left, top-left")),
        num("clip_start", 0.1, 0, big, "near clipping distance"),
        num("clip_end", 1000, 0, big, "far clipping distance (> clip_start)"),
        num("aperture", 0, 0, 1e6, "thin-lens radius in world units (0: no depth of field)", "camera aperture"),
        num("focus_distance", 10, -big, big, "focus distance along the view axis (at least 1e-5)"),
        integer("blades", 0, 0, 1000, "aperture polygon sides (< 3: a disk)"),
        num("rotation", 0, -1e6, 1e6, "aperture polygon rotation, radians"),
        num("ratio", 1, 1e-6, 1e6, "aperture squeeze (anamorphic ratio)", "camera aperture ratio"),
    }});
    s.push_back({"world", "A constant colour or an equirectangular environment map.", {
        colour("color", 0, 0, 0, "constant background radiance"),
        key("environment", KeyType::Image, "height x width x 3 (or 4) radiance, bottom row first; replaces color"),
        num("strength", 1, -big, big, "multiplies the environment map"),
        object("volume", KeyType::ClosureList, "",
               "the world's Volume output: closures without grids, a homogeneous medium filling all space"),
    }});
    s.push_back({"sun", "A distant light (Cycles' sun).", {
        text("name", "", "for messages"),
        required(key("to_light", KeyType::Vec3, "direction towards the sun (not zero)")),
        colour("irradiance", 1, 1, 1, "strength x colour: irradiance on a surface facing the sun"),
        num("angle", 0, -big, big, "angular diameter, radians (clamped to [0, pi])"),
        flag("normalize", true, "off: the disk's radiance is the strength itself"),
        flag("visible_camera", true, "Cycles' camera ray visibility"),
        flag("visible_volume", true, "Cycles' volume scatter ray visibility"),
        num("volume_factor", 1, -big, big, "scales what volumes receive (clamped to >= 0)"),
    }});
    s.push_back({"light", "A point, spot or area light (Cycles' conventions).", {
        text("name", "", "for messages (default: the type)"),
        choice("type", "POINT", {"POINT", "SPOT", "AREA"}, "light type (suns go in 'suns')", "light type"),
        colour("power", 10, 10, 10, "colour x energy x 2^exposure, watts"),
        flag("normalize", true, "Blender's Normalize: power spread over the light's area"),
        flag("visible_camera", false, "Cycles' camera ray visibility"),
        flag("visible_volume", true, "Cycles' volume scatter ray visibility"),
        num("volume_factor", 1, -big, big, "scales what volumes receive (clamped to >= 0)"),
        required(key("position", KeyType::Vec3, "centre, world space")),
        num("radius", 0, -big, big, "point/spot radius (clamped to >= 0)"),
        flag("soft_falloff", true, "point/spot: a disk facing the shading point (off: a sphere)"),
        in_words(key("matrix", KeyType::Matrix, "spot: the light's world matrix (its -Z is the axis)"), "identity"),
        num("spot_size", pi / 4, -big, big, "spot cone angle, radians (clamped to [0, pi])"),
        num("spot_blend", 0.15, -big, big, "spot edge softness (clamped to [0, 1])"),
        key("u", KeyType::Vec3, "area: half-axis along the light's X (required for AREA)"),
        key("v", KeyType::Vec3, "area: half-axis along the light's Y (required for AREA)"),
        key("normal", KeyType::Vec3, "area: emitting direction (required for AREA, not zero)"),
        flag("ellipse", false, "area: an ellipse (disk) rather than a rectangle"),
        num("spread", pi, -big, big, "area: spread angle, radians (clamped to [0, pi])"),
    }});
    s.push_back({"volume", "A volume object: a VDB file (filepath) or arrays (density_array), with a shader.", {
        in_words(text("name", "", "for messages"), "'volume N'"),
        text("filepath", "", "VDB file (one of filepath, density_array and mesh is required)"),
        object("mesh", KeyType::Object, "mesh",
               "a mesh domain: the medium fills the inside of this closed mesh (a mesh object with a volume "
               "material); its closures name no grid, unless it has fields sampled inside it (density_array "
               "and grids: procedural density), which the mesh then bounds"),
        text("grid", "density", "the density grid of 'material' and the domain's grid when none is named"),
        key("domain_grids", KeyType::StringList, "grids the shader requests: Cycles shades the box of every one "
            "(loaded only where a closure fills the domain)"),
        in_words(key("matrix", KeyType::Matrix, "filepath: object to world, 4 rows of 4 (finite, not zero-scale)"),
                 "identity"),
        num("density_scale", 1, -big, big, "Cycles' object density factor: scales every closure's weight"),
        num("clipping", 0.001, -big, big, "values at or below this do not make the domain (Volume render clipping)"),
        integer("padding", 1, 0, 8, "domain dilation in voxels", "padding"),
        choice("precision", "full", {"full", "half", "variable"},
               "scalar grids' storage (Volume render precision): float, or 16-bit codes per leaf as Cycles' "
               "Half; variable is held at half", "precision"),
        num("emission_rate", 1, 0.01, 1000,
            "tentative collisions per voxel, at least, where it emits most (each cell: in proportion to its emission)",
            "emission rate"),
        in_words(object("shader", KeyType::ClosureList, "", "closures (as Add/Mix Shader combine them)"),
                 "one principled closure from 'material'"),
        in_words(object("material", KeyType::Object, "principled",
                        "a Principled Volume, used when 'shader' is absent; its grid defaults to 'grid'"),
                 "Principled Volume defaults"),
        key("density_array", KeyType::Array3D, "arrays: the density grid [x][y][z] (named by 'grid'; scalar)"),
        in_words(key("index_min", KeyType::Index3, "arrays: index of element [0][0][0]"), "(0, 0, 0)"),
        key("grids", KeyType::ArrayMap, "arrays: more named grids: an array (placed as density_array; "
            "[x][y][z][3] for a colour grid) or a 'grid' object with its own placement"),
        in_words(key("index_to_world", KeyType::Matrix, "arrays: index to world, 4 rows of 4"), "identity"),
    }});
    s.push_back({"holdout", "A surface Nimbus does not shade (a mesh object without a volume material): "
                 "it ends the rays that meet it, blocks light, and what a camera ray sees through to it is "
                 "transparent, as Cycles' Holdout.", {
        text("name", "", "for messages"),
        required(key("vertices", KeyType::Triples, "n x 3 vertex positions, world space")),
        required(key("triangles", KeyType::Triples, "m x 3 vertex indices per triangle")),
        flag("visible_camera", true, "Object > Visibility > Camera: camera rays end at it (else they pass)"),
        flag("visible_shadow", true, "Object > Visibility > Shadow: it blocks light (else light passes)"),
        flag("visible_scatter", true,
             "Object > Visibility > Volume Scatter: rays scattered in a volume end at it (else they pass)"),
    }});
    s.push_back({"mesh", "A mesh domain: triangles in world space, the medium inside them (where the faces wind "
                 "around a point, as Cycles' volume stack sees a closed mesh).", {
        required(key("vertices", KeyType::Triples, "n x 3 vertex positions, world space")),
        required(key("triangles", KeyType::Triples,
                     "m x 3 vertex indices per triangle, counter-clockwise seen from outside (Blender's order)")),
    }});
    s.push_back({"grid", "arrays: one named grid with its own placement (grids of a VDB each have their own "
                 "transform too).", {
        required(key("array", KeyType::Array3D, "the values [x][y][z] ([x][y][z][3]: a colour)")),
        in_words(key("index_min", KeyType::Index3, "index of element [0][0][0]"), "the volume's index_min"),
        in_words(key("index_to_world", KeyType::Matrix, "index to world, 4 rows of 4"), "the volume's index_to_world"),
    }});
    const char* type_doc = "closure type";
    s.push_back({"principled", "Principled Volume (also the kind of a volume's 'material').", {
        choice("type", "principled", {"principled"}, type_doc, "closure type"),
        num("weight", 1, -big, big, "mix weight (<= 0: ignored)"),
        in_words(text("grid", "", "density grid ('' = constant over the domain)"), "'' (material: the volume's grid)"),
        num("density", 1, -big, big, "Density (clamped to >= 0)"),
        colour("color", 0.5, 0.5, 0.5, "Color"),
        colour("absorption_color", 0, 0, 0, "Absorption Color"),
        num("anisotropy", 0, -big, big, "Henyey-Greenstein g (clamped to [-0.999, 0.999])"),
        text("color_grid", "", "Color Attribute: a vector (or float) grid"),
        num("emission_strength", 0, -big, big, "Emission Strength (<= 0: none)"),
        colour("emission_color", 1, 1, 1, "Emission Color"),
        num("blackbody_intensity", 0, -big, big, "Blackbody Intensity (<= 0: none)"),
        colour("blackbody_tint", 1, 1, 1, "Blackbody Tint"),
        num("temperature", 1000, -big, big, "Temperature, kelvin (times the temperature grid if one is named)"),
        text("temperature_grid", "", "Temperature Attribute (read only when blackbody_intensity > 0)"),
    }});
    s.push_back({"scatter", "Volume Scatter.", {
        choice("type", "scatter", {"scatter"}, type_doc, "closure type"),
        num("weight", 1, -big, big, "mix weight (<= 0: ignored)"),
        text("grid", "", "density grid ('' = constant over the domain)"),
        num("density", 1, -big, big, "Density (clamped to >= 0)"),
        colour("color", 0.8, 0.8, 0.8, "Color (clamped to >= 0)"),
        num("anisotropy", 0, -big, big, "Henyey-Greenstein g (clamped to [-0.999, 0.999])"),
    }});
    s.push_back({"absorption", "Volume Absorption.", {
        choice("type", "absorption", {"absorption"}, type_doc, "closure type"),
        num("weight", 1, -big, big, "mix weight (<= 0: ignored)"),
        text("grid", "", "density grid ('' = constant over the domain)"),
        num("density", 1, -big, big, "Density (clamped to >= 0)"),
        colour("color", 0.8, 0.8, 0.8, "Color: absorbs 1 - color"),
    }});
    s.push_back({"emission", "Emission (uniform in the volume's domain).", {
        choice("type", "emission", {"emission"}, type_doc, "closure type"),
        num("weight", 1, -big, big, "mix weight (<= 0: ignored)"),
        colour("color", 1, 1, 1, "Color (clamped to >= 0)"),
        num("strength", 1, -big, big, "Strength (clamped to >= 0)"),
    }});
    return s;
}

std::string fmt(double v) {
    char buf[40];
    std::snprintf(buf, sizeof buf, "%.6g", v);
    return buf;
}

size_t edit_distance(const std::string& a, const std::string& b) {
    std::vector<size_t> row(b.size() + 1);
    for (size_t j = 0; j <= b.size(); ++j) row[j] = j;
    for (size_t i = 1; i <= a.size(); ++i) {
        size_t diag = row[0];
        row[0] = i;
        for (size_t j = 1; j <= b.size(); ++j) {
            const size_t up = row[j];
            row[j] = std::min({row[j] + 1, row[j - 1] + 1, diag + (a[i - 1] == b[j - 1] ? 0 : 1)});
            diag = up;
        }
    }
    return row[b.size()];
}

// "(did you mean 'density'?)" or the list of what is accepted.
std::string suggest(const std::string& got, const std::vector<std::string>& options) {
    std::string best;
    size_t best_d = 3;
    for (const std::string& o : options) {
        const size_t d = edit_distance(got, o);
        if (d < best_d || (d == best_d && best.empty() && d <= o.size() / 3)) {
            best_d = d;
            best = o;
        }
    }
    if (!best.empty() && best_d <= std::max<size_t>(2, best.size() / 3)) return "(did you mean '" + best + "'?)";
    std::string all;
    for (const std::string& o : options) all += (all.empty() ? "" : ", ") + o;
    return "(accepted: " + all + ")";
}

std::string printable(const std::string& s) {
    std::string out;
    for (unsigned char c : s.substr(0, 60)) out += (c >= 32 && c < 127) ? char(c) : '?';
    return s.size() > 60 ? out + "..." : out;
}

[[noreturn]] void fail(const std::string& path, const std::string& msg) {
    throw SchemaError((path.empty() ? std::string("scene") : path) + ": " + msg);
}

// Flattens an Array value or nested lists of numbers into a dense float array.
bool flatten(const Value& v, ArrayView& out, std::string& why) {
    if (v.kind == Value::Array) {
        out.shape = v.shape;
        out.keep = v.data;
        out.data = v.data ? v.data->data() : nullptr;
        return true;
    }
    if (v.kind != Value::List) {
        why = "got " + std::string(v.type_name());
        return false;
    }
    // Nested lists: find the shape along the first elements, then check it is rectangular.
    std::vector<int64_t> shape;
    const Value* p = &v;
    while (p->kind == Value::List) {
        shape.push_back(int64_t(p->list.size()));
        if (p->list.empty() || shape.size() > 8) break;
        p = &p->list[0];
    }
    auto data = std::make_shared<std::vector<float>>();
    struct Walk {
        const std::vector<int64_t>& shape;
        std::vector<float>& out;
        std::string& why;
        bool go(const Value& x, size_t depth) {
            if (depth == shape.size()) {
                if (!x.is_number() && x.kind != Value::Bool) {
                    why = "an element is " + std::string(x.type_name());
                    return false;
                }
                out.push_back(float(x.num));
                return true;
            }
            if (x.kind != Value::List || int64_t(x.list.size()) != shape[depth]) {
                why = "the nested lists are not rectangular";
                return false;
            }
            for (const Value& e : x.list)
                if (!go(e, depth + 1)) return false;
            return true;
        }
    } walk{shape, *data, why};
    if (!walk.go(v, 0)) return false;
    out.shape = shape;
    out.keep = data;
    out.data = data->data();
    return true;
}

// A fixed-size vector of numbers (vec3, rgb, rows of a matrix...).
bool small_numbers(const Value& v, size_t n, std::vector<double>& out, bool finite, std::string& why) {
    out.clear();
    if (v.kind == Value::Array) {
        if (v.shape.size() != 1 || size_t(v.shape[0]) != n) {
            why = "has the wrong shape";
            return false;
        }
        for (float x : *v.data) out.push_back(x);
    } else if (v.kind == Value::List) {
        if (v.list.size() != n) {
            why = "has " + std::to_string(v.list.size()) + " elements";
            return false;
        }
        for (const Value& e : v.list) {
            if (!e.is_number()) {
                why = "has an element of type " + std::string(e.type_name());
                return false;
            }
            out.push_back(e.num);
        }
    } else {
        why = "got " + std::string(v.type_name());
        return false;
    }
    if (finite)
        for (double x : out)
            if (!std::isfinite(x)) {
                why = "has a non-finite element (" + fmt(x) + ")";
                return false;
            }
    return true;
}

bool matrix_numbers(const Value& v, std::vector<double>& flat, std::string& why) {
    flat.clear();
    if (v.kind == Value::Array) {
        if (v.shape.size() != 2 || v.shape[0] != 4 || v.shape[1] != 4) {
            why = "has the wrong shape";
            return false;
        }
        for (float x : *v.data) flat.push_back(x);
        return true;
    }
    if (v.kind != Value::List || v.list.size() != 4) {
        why = v.kind == Value::List ? "has " + std::to_string(v.list.size()) + " rows" : "got " + std::string(v.type_name());
        return false;
    }
    for (const Value& row : v.list) {
        std::vector<double> r;
        if (!small_numbers(row, 4, r, false, why)) {
            why = "a row " + why;
            return false;
        }
        flat.insert(flat.end(), r.begin(), r.end());
    }
    return true;
}

bool integral(double x) { return std::isfinite(x) && std::floor(x) == x; }

void validate_object(const Value& v, const KindSpec& kind, const std::string& path);

void validate_value(const Value& v, const KeySpec& k, const std::string& path) {
    std::string why;
    std::vector<double> nums;
    auto range = [&](double x) {
        if (!std::isfinite(x)) fail(path, "must be a finite number, got " + fmt(x));
        // Blender's float properties hold float32: 0.01 arrives as 0.0099999998, so the ends of a
        // range are compared with float32's rounding (a relative 1e-7) to spare.
        const double slack_lo = 1e-7 * std::abs(k.lo), slack_hi = 1e-7 * std::abs(k.hi);
        if (x < k.lo - slack_lo || x > k.hi + slack_hi)
            fail(path, (k.label.empty() ? std::string("value") : k.label) + " must be between " + fmt(k.lo) +
                           " and " + fmt(k.hi) + ", got " + fmt(x));
    };
    switch (k.type) {
        case KeyType::Bool:
            if (v.kind != Value::Bool && !(v.kind == Value::Int && (v.i == 0 || v.i == 1)))
                fail(path, "must be true or false, got " + std::string(v.type_name()));
            return;
        case KeyType::Int:
            if (!v.is_number()) fail(path, "must be an integer, got " + std::string(v.type_name()));
            range(v.num);
            if (!integral(v.num)) fail(path, "must be an integer, got " + fmt(v.num));
            return;
        case KeyType::Number:
            if (!v.is_number()) fail(path, "must be a number, got " + std::string(v.type_name()));
            range(v.num);
            return;
        case KeyType::String:
            if (v.kind != Value::String) fail(path, "must be a string, got " + std::string(v.type_name()));
            return;
        case KeyType::Choice: {
            if (v.kind != Value::String) fail(path, "must be a string, got " + std::string(v.type_name()));
            if (std::find(k.choices.begin(), k.choices.end(), v.s) == k.choices.end())
                fail(path, "unknown " + (k.label.empty() ? std::string("value") : k.label) + " '" + printable(v.s) +
                               "' " + suggest(v.s, k.choices));
            return;
        }
        case KeyType::RGB:
        case KeyType::Vec3:
            if (!small_numbers(v, 3, nums, false, why)) fail(path, "must be 3 numbers; it " + why);
            for (double x : nums)
                if (!std::isfinite(x) || std::abs(x) > 1e30)
                    fail(path, "must be 3 finite numbers of magnitude <= 1e30, got " + fmt(x));
            return;
        case KeyType::Index3:
            if (!small_numbers(v, 3, nums, true, why)) fail(path, "must be 3 integers; it " + why);
            for (double x : nums)
                if (!integral(x) || std::abs(x) > 1e8) fail(path, "must be 3 integers of magnitude <= 1e8, got " + fmt(x));
            return;
        case KeyType::Matrix:
            if (!matrix_numbers(v, nums, why)) fail(path, "must be a 4x4 matrix (4 rows of 4 numbers); it " + why);
            return;
        case KeyType::Resolution:
            if (!small_numbers(v, 2, nums, true, why)) fail(path, "resolution must be 2 integers; it " + why);
            for (double x : nums)
                if (!integral(x) || x < 1 || x > 65536)
                    fail(path, "resolution must be 2 integers between 1 and 65536, got " + fmt(x));
            if (nums[0] * nums[1] > 4.0e8)
                fail(path, "resolution " + fmt(nums[0]) + "x" + fmt(nums[1]) + " is out of range (at most 4e8 pixels)");
            return;
        case KeyType::Frame:
            if (v.kind != Value::List && v.kind != Value::Array)
                fail(path, "must be 4 corners of 3 numbers, got " + std::string(v.type_name()));
            if (v.kind == Value::Array) {
                if (v.shape.size() != 2 || v.shape[0] != 4 || v.shape[1] != 3) fail(path, "must be a 4 x 3 array");
                for (float x : *v.data)
                    if (!std::isfinite(x)) fail(path, "has a non-finite corner");
                return;
            }
            if (v.list.size() != 4) fail(path, "the camera frame must have four corners");
            for (size_t i = 0; i < 4; ++i)
                if (!small_numbers(v.list[i], 3, nums, true, why))
                    fail(path + "[" + std::to_string(i) + "]", "a corner must be 3 finite numbers; it " + why);
            return;
        case KeyType::Triples: {
            ArrayView a;
            if (!flatten(v, a, why)) fail(path, "must be an n x 3 array; " + why);
            if (a.shape.size() != 2 || a.shape[1] != 3 || a.shape[0] < 1) {
                std::string shape;
                for (int64_t n : a.shape) shape += (shape.empty() ? "" : " x ") + std::to_string(n);
                fail(path, "must be an n x 3 array (n >= 1), got shape " + (shape.empty() ? "()" : shape));
            }
            for (size_t i = 0; i < a.size(); ++i)
                if (!std::isfinite(a.data[i])) fail(path, "row " + std::to_string(i / 3) + " is not finite");
            return;
        }
        case KeyType::Array3D:
        case KeyType::Image: {
            ArrayView a;
            const bool image = k.type == KeyType::Image;
            const char* want = image ? "a height x width x 3 (or 4) array"
                                     : "a 3D array indexed [x][y][z] (or [x][y][z][3]: a colour)";
            if (!flatten(v, a, why)) fail(path, std::string("must be ") + want + "; " + why);
            const bool colour = !image && a.shape.size() == 4 && a.shape[3] == 3;
            if (a.shape.size() != 3 && !colour)
                fail(path, std::string("must be ") + want + ", got " + std::to_string(a.shape.size()) + " dimensions");
            for (int64_t n : a.shape)
                if (n < 1) fail(path, "is empty");
            if (image && a.shape[2] < 3) fail(path, std::string("must be ") + want);
            return;
        }
        case KeyType::Object:
            validate_object(v, schema_kind(k.kind), path);
            return;
        case KeyType::ObjectList:
        case KeyType::ClosureList:
            if (v.kind != Value::List) fail(path, "must be a list, got " + std::string(v.type_name()));
            for (size_t i = 0; i < v.list.size(); ++i) {
                const std::string p = path + "[" + std::to_string(i) + "]";
                const Value& e = v.list[i];
                if (k.type == KeyType::ObjectList) {
                    validate_object(e, schema_kind(k.kind), p);
                    continue;
                }
                if (e.kind != Value::Dict) fail(p, "a closure must be a dict, got " + std::string(e.type_name()));
                const Value* t = e.find("type");
                std::string type = "principled";
                if (t && t->kind != Value::None) {
                    if (t->kind != Value::String) fail(p + ".type", "must be a string, got " + std::string(t->type_name()));
                    type = t->s;
                }
                const std::vector<std::string> types = {"principled", "scatter", "absorption", "emission"};
                if (std::find(types.begin(), types.end(), type) == types.end())
                    fail(p + ".type", "unknown closure type '" + printable(type) + "' " + suggest(type, types));
                validate_object(e, schema_kind(type), p);
            }
            return;
        case KeyType::StringList:
            if (v.kind != Value::List) fail(path, "must be a list of strings, got " + std::string(v.type_name()));
            for (size_t i = 0; i < v.list.size(); ++i)
                if (v.list[i].kind != Value::String)
                    fail(path + "[" + std::to_string(i) + "]", "must be a string, got " + std::string(v.list[i].type_name()));
            return;
        case KeyType::ArrayMap: {
            if (v.kind != Value::Dict) fail(path, "must be a dict of grid name -> array, got " + std::string(v.type_name()));
            KeySpec a = k;
            a.type = KeyType::Array3D;
            for (const auto& kv : v.dict) {
                const std::string p = path + "['" + printable(kv.first) + "']";
                if (kv.second.kind == Value::Dict) validate_object(kv.second, schema_kind("grid"), p);
                else validate_value(kv.second, a, p);
            }
            return;
        }
    }
}

void validate_object(const Value& v, const KindSpec& kind, const std::string& path) {
    if (v.kind != Value::Dict) fail(path, "must be a dict (" + kind.name + "), got " + std::string(v.type_name()));
    std::vector<std::string> names;
    for (const KeySpec& k : kind.keys) names.push_back(k.name);
    for (const auto& kv : v.dict) {
        const KeySpec* k = kind.key(kv.first);
        if (!k) fail(path, "unknown key '" + printable(kv.first) + "' " + suggest(kv.first, names));
        if (kv.second.kind == Value::None) continue;  // None: the default
        validate_value(kv.second, *k, path.empty() ? kv.first : path + "." + kv.first);
    }
    for (const KeySpec& k : kind.keys) {
        if (!k.required) continue;
        const Value* x = v.find(k.name);
        if (!x || x->kind == Value::None) {
            if (k.name == "camera") throw SchemaError("the scene has no camera");
            fail(path, "the required key '" + k.name + "' is missing (" + k.doc + ")");
        }
    }
}

}  // namespace

const KeySpec* KindSpec::key(const std::string& n) const {
    for (const KeySpec& k : keys)
        if (k.name == n) return &k;
    return nullptr;
}

const std::vector<KindSpec>& schema() {
    static const std::vector<KindSpec> s = make_schema();
    return s;
}

const KindSpec& schema_kind(const std::string& name) {
    for (const KindSpec& k : schema())
        if (k.name == name) return k;
    throw std::logic_error("no schema kind '" + name + "'");
}

const char* key_type_name(KeyType t) {
    switch (t) {
        case KeyType::Bool: return "bool";
        case KeyType::Int: return "int";
        case KeyType::Number: return "number";
        case KeyType::String: return "string";
        case KeyType::Choice: return "choice";
        case KeyType::RGB: return "rgb";
        case KeyType::Vec3: return "vec3";
        case KeyType::Index3: return "3 ints";
        case KeyType::Matrix: return "4x4 matrix";
        case KeyType::Resolution: return "2 ints";
        case KeyType::Frame: return "4 x vec3";
        case KeyType::Array3D: return "3D array";
        case KeyType::Image: return "image array";
        case KeyType::Triples: return "n x 3 array";
        case KeyType::Object: return "object";
        case KeyType::ObjectList: return "list of objects";
        case KeyType::ClosureList: return "list of closures";
        case KeyType::StringList: return "list of strings";
        case KeyType::ArrayMap: return "dict of 3D arrays";
    }
    return "?";
}

void validate_scene(const Value& scene) { validate_object(scene, schema_kind("scene"), ""); }

Obj scene_root(const Value& scene) { return Obj(&scene, &schema_kind("scene"), ""); }

void validate_view(const Value& view) { validate_object(view, schema_kind("view"), "view"); }

Obj view_root(const Value& view) { return Obj(&view, &schema_kind("view"), "view"); }

// ---------------------------------------------------------------- Obj

const Value* Obj::get(const char* key, const KeySpec** spec) const {
    const KeySpec* k = kind_->key(key);
    if (!k) throw std::logic_error(std::string("schema kind '") + kind_->name + "' has no key '" + key + "'");
    if (spec) *spec = k;
    const Value* x = v_ ? v_->find(key) : nullptr;
    return x && x->kind != Value::None ? x : nullptr;
}

bool Obj::has(const char* key) const { return get(key, nullptr) != nullptr; }

double Obj::number(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    if (x) return x->num;
    return k->def.empty() ? 0.0 : k->def[0];
}

int64_t Obj::integer(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    if (x) return x->kind == Value::Int ? x->i : int64_t(x->num);
    return k->def.empty() ? 0 : int64_t(k->def[0]);
}

bool Obj::flag(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    if (x) return x->kind == Value::Bool ? x->b : x->i != 0;
    return !k->def.empty() && k->def[0] != 0.0;
}

std::string Obj::str(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    return x ? x->s : k->def_text;
}

RGB Obj::rgb(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    std::vector<double> n = k->def.size() == 3 ? k->def : std::vector<double>{0, 0, 0};
    std::string why;
    if (x) small_numbers(*x, 3, n, false, why);
    return RGB(float(n[0]), float(n[1]), float(n[2]));
}

Vec3 Obj::vec3(const char* key) const {
    const Value* x = get(key, nullptr);
    std::vector<double> n{0, 0, 0};
    std::string why;
    if (x) small_numbers(*x, 3, n, false, why);
    return Vec3(float(n[0]), float(n[1]), float(n[2]));
}

void Obj::index3(const char* key, int out[3]) const {
    const Value* x = get(key, nullptr);
    std::vector<double> n{0, 0, 0};
    std::string why;
    if (x) small_numbers(*x, 3, n, false, why);
    for (int a = 0; a < 3; ++a) out[a] = int(n[a]);
}

Affine Obj::matrix(const char* key) const {
    Affine a;
    const Value* x = get(key, nullptr);
    if (!x) return a;
    std::vector<double> flat;
    std::string why;
    matrix_numbers(*x, flat, why);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) a.m[i][j] = float(flat[i * 4 + j]);
    return a;
}

ArrayView Obj::array(const char* key) const {
    ArrayView a;
    const Value* x = get(key, nullptr);
    std::string why;
    if (x) flatten(*x, a, why);
    return a;
}

Obj Obj::child(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    return Obj(x, &schema_kind(k->kind), at(key));
}

std::vector<Obj> Obj::children(const char* key) const {
    const KeySpec* k;
    const Value* x = get(key, &k);
    std::vector<Obj> out;
    if (!x) return out;
    for (size_t i = 0; i < x->list.size(); ++i) {
        const Value& e = x->list[i];
        std::string kind = k->kind;
        if (k->type == KeyType::ClosureList) {
            const Value* t = e.find("type");
            kind = t && t->kind == Value::String ? t->s : "principled";
        }
        out.emplace_back(&e, &schema_kind(kind), at(key) + "[" + std::to_string(i) + "]");
    }
    return out;
}

std::vector<std::string> Obj::strings(const char* key) const {
    const Value* x = get(key, nullptr);
    std::vector<std::string> out;
    if (x)
        for (const Value& e : x->list) out.push_back(e.s);
    return out;
}

std::vector<GridEntry> Obj::grid_map(const char* key) const {
    const Value* x = get(key, nullptr);
    std::vector<GridEntry> out;
    if (!x) return out;
    for (const auto& kv : x->dict) {
        GridEntry e;
        e.name = kv.first;
        std::string why;
        if (kv.second.kind == Value::Dict) {
            const Obj g(&kv.second, &schema_kind("grid"), at(key) + "['" + kv.first + "']");
            e.array = g.array("array");
            e.own_transform = g.has("index_to_world");
            e.index_to_world = g.matrix("index_to_world");
            e.own_min = g.has("index_min");
            g.index3("index_min", e.index_min);
        } else {
            flatten(kv.second, e.array, why);
        }
        out.push_back(e);
    }
    return out;
}

}  // namespace nimbus
