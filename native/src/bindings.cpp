// Python bindings: the core is driven by a plain scene description (dicts,
// lists, numpy arrays, file paths) so that it can be tested without Blender.
// This file only converts Python values into the core's value tree (under the
// GIL) and binds; the core checks the description against its schema and
// builds the scene without the GIL (scene_desc.h).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>
#include <algorithm>
#include <array>
#include <cstring>
#include <set>
#include <stdexcept>
#include "probes.h"
#include "scene_desc.h"
#include "schema.h"
#include "session.h"
#include "vdb_loader.h"

namespace py = pybind11;
using namespace nimbus;

namespace {

[[noreturn]] void fail(const std::string& msg) { throw std::runtime_error(msg); }

constexpr int kMaxNesting = 32;  // deeper is junk (or a list that contains itself)

std::string where(const std::string& path) { return path.empty() ? std::string("scene") : path; }

std::string type_name(py::handle h) { return Py_TYPE(h.ptr())->tp_name; }

// A Python value as the core's plain value tree. Numbers, strings, None,
// dicts, sequences (lists, tuples, Blender's Matrix and Vector) and numpy
// arrays (copied as float32); anything else is an error naming its path.
Value to_value(py::handle h, const std::string& path, int depth) {
    if (depth > kMaxNesting) throw SchemaError(where(path) + ": nested too deeply");
    Value v;
    PyObject* o = h.ptr();
    if (o == Py_None) return v;
    const std::string tname = type_name(h);
    if (PyBool_Check(o) || tname == "numpy.bool_" || tname == "numpy.bool") {
        v.kind = Value::Bool;
        v.b = PyObject_IsTrue(o) == 1;
        v.i = v.b;
        v.num = v.b;
        return v;
    }
    if (PyLong_Check(o) || (PyIndex_Check(o) && !py::isinstance<py::array>(h))) {
        py::int_ n = py::reinterpret_steal<py::int_>(PyNumber_Index(o));
        if (!n) throw py::error_already_set();
        int overflow = 0;
        const long long x = PyLong_AsLongLongAndOverflow(n.ptr(), &overflow);
        if (overflow) {  // beyond int64: kept as a (perhaps infinite) float, which the schema rejects
            v.kind = Value::Float;
            v.num = overflow > 0 ? HUGE_VAL : -HUGE_VAL;
            return v;
        }
        v.kind = Value::Int;
        v.i = x;
        v.num = double(x);
        return v;
    }
    if (PyFloat_Check(o)) {
        v.kind = Value::Float;
        v.num = PyFloat_AS_DOUBLE(o);
        return v;
    }
    if (PyUnicode_Check(o)) {
        Py_ssize_t n = 0;
        const char* s = PyUnicode_AsUTF8AndSize(o, &n);
        if (!s) {
            PyErr_Clear();
            throw SchemaError(where(path) + ": a string that is not valid Unicode");
        }
        v.kind = Value::String;
        v.s.assign(s, size_t(n));
        return v;
    }
    if (py::isinstance<py::array>(h)) {
        py::array a = py::reinterpret_borrow<py::array>(h);
        const char k = a.dtype().kind();
        if (k != 'f' && k != 'i' && k != 'u' && k != 'b')
            throw SchemaError(where(path) + ": an array of dtype '" + std::string(py::str(a.dtype())) +
                              "'; numbers are needed");
        auto f = py::array_t<float, py::array::c_style | py::array::forcecast>::ensure(h);
        if (!f) throw SchemaError(where(path) + ": cannot read the array as float32");
        if (f.ndim() == 0) {
            v.kind = Value::Float;
            v.num = *f.data();
            return v;
        }
        v.kind = Value::Array;
        for (py::ssize_t d = 0; d < f.ndim(); ++d) v.shape.push_back(int64_t(f.shape(d)));
        v.data = std::make_shared<const std::vector<float>>(f.data(), f.data() + f.size());
        return v;
    }
    if (PyFloat_Check(o) == 0 && PyNumber_Check(o) && !PySequence_Check(o) && !PyDict_Check(o)) {
        // numpy float scalars and other objects with __float__
        const double x = PyFloat_AsDouble(o);
        if (x == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            throw SchemaError(where(path) + ": a " + tname + " that is not a number");
        }
        v.kind = Value::Float;
        v.num = x;
        return v;
    }
    if (PyDict_Check(o)) {
        v.kind = Value::Dict;
        for (auto item : py::reinterpret_borrow<py::dict>(h)) {
            if (!PyUnicode_Check(item.first.ptr()))
                throw SchemaError(where(path) + ": keys must be strings, got " + type_name(item.first));
            const std::string key = item.first.cast<std::string>();
            v.dict.emplace_back(key, to_value(item.second, path.empty() ? key : path + "." + key, depth + 1));
        }
        return v;
    }
    if (PySequence_Check(o) && !PyBytes_Check(o) && !PyByteArray_Check(o)) {
        v.kind = Value::List;
        size_t i = 0;
        for (auto item : py::iter(h)) {
            v.list.push_back(to_value(item, path + "[" + std::to_string(i) + "]", depth + 1));
            ++i;
        }
        return v;
    }
    throw SchemaError(where(path) + ": unsupported value of type '" + tname + "'");
}

// Builds a scene from a dict: converted with the GIL, built without it.
std::shared_ptr<Scene> build(py::handle desc) {
    Value v = to_value(desc, "", 0);
    py::gil_scoped_release nogil;
    return build_scene(v);
}

Vec3 vec3(py::handle h, const std::string& what) {
    std::vector<double> out;
    try {
        for (auto item : py::iter(h)) out.push_back(item.cast<double>());
    } catch (const py::error_already_set&) {
        fail(what + " must be a sequence of 3 numbers");
    } catch (const py::cast_error&) {
        fail(what + " must be a sequence of 3 numbers");
    }
    if (out.size() != 3 || !std::all_of(out.begin(), out.end(), [](double x) { return std::isfinite(x); }))
        fail(what + " must be 3 finite numbers");
    return Vec3(float(out[0]), float(out[1]), float(out[2]));
}

// A 4x4 matrix given as 4 rows (Blender's Matrix, numpy arrays or nested lists).
Affine matrix(py::handle h, const std::string& what) {
    const Value m = to_value(h, what, 0);
    std::vector<double> flat;
    if (m.kind == Value::Array && m.shape == std::vector<int64_t>{4, 4}) {
        flat.assign(m.data->begin(), m.data->end());
    } else if (m.kind == Value::List && m.list.size() == 4) {
        for (const Value& r : m.list)
            if (r.kind == Value::List && r.list.size() == 4)
                for (const Value& x : r.list)
                    if (x.is_number()) flat.push_back(x.num);
    }
    if (flat.size() != 16) fail(what + " must be a 4x4 matrix");
    Affine a;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) a.m[i][j] = float(flat[i * 4 + j]);
    return a;
}

py::dict stats_dict(const Stats& s) {
    py::dict d;
    d["max_weight"] = s.max_weight;
    d["lookups"] = s.lookups;
    d["free_path_lookups"] = s.lookups - s.shadow_lookups;
    d["shadow_lookups"] = s.shadow_lookups;
    d["node_visits"] = s.node_visits;
    d["mesh_casts"] = s.mesh_casts;
    d["real_collisions"] = s.real_collisions;
    d["null_collisions"] = s.null_collisions;
    d["paths"] = s.paths;
    d["shadow_rays"] = s.shadow_rays;
    d["scatter_events"] = s.scatter_events;
    d["nonfinite"] = s.nonfinite;
    d["diverged"] = s.diverged;
    d["adjoint_splits"] = s.adjoint_splits;
    d["adjoint_ended"] = s.adjoint_ended;
    d["empty_pixels"] = s.empty_pixels;
    return d;
}

int pass_index(const std::string& name) {
    if (name == "combined") return kCombined;
    if (name == "volume_direct") return kVolumeDirect;
    if (name == "volume_indirect") return kVolumeIndirect;
    if (name == "emission") return kEmission;
    if (name == "denoising_albedo") return kDenoisingAlbedo;
    if (name == "denoising_normal") return kDenoisingNormal;
    if (name == "mist") return kMistPass;
    fail("unknown pass '" + name +
         "' (combined, volume_direct, volume_indirect, emission, denoising_albedo, denoising_normal, mist)");
}

// One value per pixel as an H x W array, rows top-down.
template <class T>
py::array_t<T> pixel_image(const Session& s, const std::vector<T>& v) {
    py::array_t<T> out({s.scene().camera.height, s.scene().camera.width});
    std::copy(v.begin(), v.end(), out.mutable_data());
    return out;
}

py::array_t<float> tile_array(const Session& s, const Tile& t, const std::string& pass = "combined") {
    const int p = pass_index(pass);
    py::array_t<float> out({t.h, t.w, 4});
    s.read_pixels(t, out.mutable_data(), p);
    return out;
}

py::object py_estimate(py::handle scene_dict, py::handle origin, py::handle direction, float tmin, float tmax,
                       const std::string& estimator, int channel, int n, uint64_t seed, bool with_stats) {
    auto scene = build(scene_dict);
    Ray ray{vec3(origin, "origin"), normalize(vec3(direction, "direction"))};
    const ShadowEstimator est = parse_estimator(estimator);
    if (n < 0) fail("n must be >= 0");
    py::array_t<float> out({n, 3});
    Stats stats;
    {
        py::gil_scoped_release nogil;
        estimate_transmittance(*scene, ray, tmin, tmax, est, channel, n, seed, out.mutable_data(), stats);
    }
    if (with_stats) return py::make_tuple(out, stats_dict(stats));
    return std::move(out);
}

py::dict py_sample_free_paths(py::handle scene_dict, py::handle origin, py::handle direction, float tmin, float tmax,
                              int n, uint64_t seed) {
    auto scene = build(scene_dict);
    Ray ray{vec3(origin, "origin"), normalize(vec3(direction, "direction"))};
    if (n < 0) fail("n must be >= 0");
    py::array_t<int> ev(n);
    py::array_t<float> t(n), w({n, 3});
    Stats stats;
    {
        py::gil_scoped_release nogil;
        nimbus::sample_free_paths(*scene, ray, tmin, tmax, n, seed, ev.mutable_data(), t.mutable_data(),
                                  w.mutable_data(), stats);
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
    d["sampler"] = s.settings.sobol ? "sobol" : "random";
    d["scatter"] = s.plan.reservoir ? "reservoir" : "free-path";
    d["volume_sampling"] = s.settings.equiangular ? "multiple-importance" : "distance";
    d["equiangular"] = s.plan.equiangular;  // whether it runs (a local light reaches the media)
    d["majorant_scale"] = s.settings.majorant_scale;
    d["octree_depth"] = s.settings.octree_depth;
    d["octree_visit_cost"] = s.settings.octree_visit_cost;
    d["majorant_thinning"] = s.settings.majorant_thinning;
    d["adjoint_splitting"] = s.settings.adjoint_splitting;
    d["adjoint_window"] = s.settings.adjoint_window;
    d["volumes"] = s.plan.volume_models;
    d["build_seconds"] = s.build_seconds;
    d["load_seconds"] = s.load_seconds;
    // Memory of what the volumes hold, each shared grid and structure counted once.
    std::set<const void*> seen;
    size_t grid_bytes = 0, huge_bytes = 0, majorant_bytes = 0, vdb_bytes = 0, grids = 0;
    for (const Volume& v : s.volumes) {
        for (const Grid* g : {v.grid.get(), v.colour.get()})
            if (g && seen.insert(g).second) {
                grid_bytes += g->bytes();
                huge_bytes += g->huge_page_bytes();
                vdb_bytes += g->vdb_bytes;
                ++grids;
            }
        if (v.majorants && seen.insert(v.majorants.get()).second) majorant_bytes += v.majorants->bytes();
    }
    d["grids"] = grids;
    d["grid_bytes"] = grid_bytes;
    d["grid_huge_page_bytes"] = huge_bytes;  // of grid_bytes, on 2 MB pages (PageBytes)
    d["majorant_bytes"] = majorant_bytes;
    d["volume_bytes"] = grid_bytes + majorant_bytes;
    d["vdb_bytes"] = vdb_bytes;
    return d;
}

py::dict py_unit_costs(py::handle scene_dict, int n, uint64_t seed) {
    auto scene = build(scene_dict);
    UnitCosts c;
    {
        py::gil_scoped_release nogil;
        c = nimbus::unit_costs(*scene, n, seed);
    }
    py::dict d;
    d["lookup_ns"] = c.lookup_ns;
    d["visit_ns"] = c.visit_ns;
    d["lookup_ray_ns"] = c.lookup_ray_ns;
    d["lookup_track_ns"] = c.lookup_track_ns;
    d["track_lookups"] = c.track_lookups;
    d["lookup_render_ns"] = c.lookup_render_ns;
    d["render_lookups"] = c.render_lookups;
    d["ray_setup_ns"] = c.ray_setup_ns;
    d["visits_measured"] = c.visits;
    return d;
}

}  // namespace

PYBIND11_MODULE(_nimbus_core, m) {
    m.doc() = "Nimbus volume tracker core";
    m.attr("methods") = py::cast(method_names());

    py::register_exception<Cancelled>(m, "Cancelled", PyExc_RuntimeError);

    py::class_<Scene, std::shared_ptr<Scene>>(m, "Scene", "A built scene (SceneLoader.scene()); Session accepts it")
        .def_property_readonly("warnings", [](const Scene& s) { return s.warnings; })
        .def_property_readonly("errors", [](const Scene& s) { return s.errors; })
        .def_property_readonly("plan", [](const Scene& s) { return plan_dict(s); })
        .def(
            "with_view",
            [](const Scene& s, py::object view) {
                Value v = to_value(view, "view", 0);
                py::gil_scoped_release release;
                return view_scene(s, v);
            },
            py::arg("view"),
            "This scene through another view {camera, resolution, settings}: shares the grids and "
            "structures (nothing is read or built); raises if a setting the structures were built for changes");

    py::class_<SceneLoader>(m, "SceneLoader",
                            "Builds a scene on a background thread: validates at once (raises on schema errors), "
                            "then loads and builds without the GIL; cancellable")
        .def(py::init([](py::object d) {
                 Value v = to_value(d, "", 0);
                 return std::make_unique<SceneLoader>(std::move(v));
             }),
             py::arg("scene"))
        .def_property_readonly("done", &SceneLoader::done)
        .def_property_readonly("progress", &SceneLoader::progress)
        .def_property_readonly("stage", &SceneLoader::stage)
        .def("cancel", &SceneLoader::cancel)
        .def("wait", &SceneLoader::wait, py::arg("timeout_s"), py::call_guard<py::gil_scoped_release>())
        .def("scene", &SceneLoader::scene, py::call_guard<py::gil_scoped_release>());

    m.def("schema", [] {
        // The scene description's schema as data, for docs and tests.
        py::list out;
        for (const KindSpec& k : schema())
            for (const KeySpec& key : k.keys) {
                py::dict d;
                d["kind"] = k.name;
                d["key"] = key.name;
                d["type"] = key_type_name(key.type);
                d["required"] = key.required;
                if (key.type == KeyType::Int || key.type == KeyType::Number) d["range"] = py::make_tuple(key.lo, key.hi);
                if (!key.choices.empty()) d["choices"] = key.choices;
                if (!key.def.empty()) d["default"] = key.def.size() == 1 ? py::object(py::float_(key.def[0])) : py::object(py::cast(key.def));
                else if (!key.def_text.empty()) d["default"] = key.def_text;
                d["doc"] = key.doc;
                out.append(d);
            }
        return out;
    });

    py::class_<Session, std::shared_ptr<Session>>(m, "Session")
        .def(py::init([](std::shared_ptr<Scene> s) { return std::make_shared<Session>(std::move(s)); }),
             py::arg("scene"))
        .def(py::init([](py::object d) { return std::make_shared<Session>(build(d)); }), py::arg("scene"))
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
        .def_property_readonly("has_denoising_passes",
                               [](const Session& s) { return s.scene().settings.denoising_passes; })
        .def_property_readonly("has_mist_pass", [](const Session& s) { return s.scene().settings.mist_pass; })
        .def_property_readonly("has_cryptomatte", &Session::has_cryptomatte)
        .def("cryptomatte",
             [](const Session& s, int x, int y, int w, int h) {
                 const Camera& cam = s.scene().camera;
                 if (x < 0 || y < 0 || w < 0 || h < 0 || x + w > cam.width || y + h > cam.height)
                     fail("cryptomatte: the rectangle lies outside the image");
                 py::array_t<float> out({h, w, kCryptoSlots, 2});
                 s.read_cryptomatte(Tile{x, y, w, h}, out.mutable_data());
                 return out;
             },
             py::arg("x"), py::arg("y"), py::arg("w"), py::arg("h"),
             "Per pixel, (volume description index, coverage) pairs, largest coverage first (-1, 0: unused)")
        .def("lookups_image", [](const Session& s) { return pixel_image(s, s.lookups_per_pixel()); })
        .def("samples_image", [](const Session& s) { return pixel_image(s, s.samples_per_pixel()); })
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
            if (st.adaptive_threshold > 0) return std::min(1.0, double(s.samples_done()) / st.spp);  // (in passes)
            return double(s.tiles_finished()) / std::max<size_t>(1, s.tiles().size());
        })
        .def_property_readonly("method", [](const Session& s) { return method_name(s.scene().plan.method); })
        .def_property_readonly("plan", [](const Session& s) { return plan_dict(s.scene()); })
        .def_property_readonly("chromatic", [](const Session& s) { return s.scene().chromatic; })
        .def_property_readonly("warnings", [](const Session& s) { return s.scene().warnings; })
        .def_property_readonly("errors", [](const Session& s) { return s.scene().errors; });

    m.def("grid_cache", [] {
        // Grids alive in this process (shared by every scene holding them) and the cache's counters.
        const GridCacheStats c = grid_cache_stats();
        py::dict d;
        d["grids"] = c.grids;
        d["bytes"] = c.bytes;
        d["loads"] = c.loads;
        d["hits"] = c.hits;
        return d;
    });
    m.def("majorant_builds", &majorant_builds, "majorant structures built in this process so far");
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
        "vdb_to_nano_check",
        [](const std::string& path, const std::string& name, const std::string& precision) {
            // (Tests.) Nimbus' OpenVDB -> NanoVDB converter against NanoVDB's own on one grid
            // of a trusted file, read in this process: sizes and differing bytes.
            if (precision != "full" && precision != "half")
                throw std::invalid_argument("precision must be 'full' or 'half'");
            NanoConversionCheck c;
            {
                py::gil_scoped_release nogil;
                c = check_vdb_to_nano(path, name, precision == "full" ? Precision::Full : Precision::Half);
            }
            py::dict d;
            d["bytes"] = c.bytes;
            d["reference_bytes"] = c.reference_bytes;
            d["differing_bytes"] = c.differing_bytes;
            d["first_difference"] = c.first_difference;
            return d;
        },
        py::arg("path"), py::arg("name"), py::arg("precision"));

    m.def(
        "read_grid",
        [](const std::string& path, const std::string& name) {
            // One grid of a VDB file as arrays (the add-on's readers of simulation caches):
            // "array" [x][y][z] (or [x][y][z][3]) over its active box from "index_min", and
            // "index_to_file", its own index -> file map (4 rows of 4). Loaded as render loads do
            // (NaN/Inf and negative scalars read as 0, counted in "nonfinite" and "negative").
            GridPtr g;
            std::vector<float> values;
            int n[3];
            {
                py::gil_scoped_release nogil;
                g = load_vdb_grid(path, name, Precision::Full);
                values = dense_from_grid(*g, n);
            }
            std::vector<ssize_t> shape = {n[0], n[1], n[2]};
            if (g->is_vector()) shape.push_back(3);
            py::array_t<float> arr(shape);
            std::copy(values.begin(), values.end(), arr.mutable_data());
            py::list rows;
            for (int r = 0; r < 3; ++r)
                rows.append(py::make_tuple(g->index_to_file.m[r][0], g->index_to_file.m[r][1],
                                           g->index_to_file.m[r][2], g->index_to_file.m[r][3]));
            rows.append(py::make_tuple(0.0f, 0.0f, 0.0f, 1.0f));
            py::dict d;
            d["array"] = arr;
            d["index_min"] = py::make_tuple(g->active.lo[0], g->active.lo[1], g->active.lo[2]);
            d["index_to_file"] = rows;
            d["nonfinite"] = g->nonfinite_replaced;  // NaN/Inf values, read as 0
            d["negative"] = g->negative_voxels;      // negative scalars, read as 0
            return d;
        },
        py::arg("path"), py::arg("name"));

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

    m.def("estimate", &py_estimate, py::arg("scene"), py::arg("origin"), py::arg("direction"), py::arg("tmin"),
          py::arg("tmax"), py::arg("estimator"), py::arg("channel") = -1, py::arg("n") = 10000, py::arg("seed") = 0,
          py::arg("with_stats") = false);
    m.def(
        "sobol_dims",
        [](uint64_t seed, uint64_t pixel, int n, int pairs) {
            // The structured numbers of samples 0..n-1 of a pixel with the Sobol sampler: n x
            // pairs x 2 (for tests of the sequence's stratification).
            if (n < 0 || pairs < 0) fail("n and pairs must be >= 0");
            py::array_t<float> out({n, pairs, 2});
            float* o = out.mutable_data();
            for (int s = 0; s < n; ++s) {
                Rng rng(seed, pixel, uint64_t(s), true);
                for (int k = 0; k < pairs; ++k, o += 2) rng.dims2(o[0], o[1]);
            }
            return out;
        },
        py::arg("seed"), py::arg("pixel"), py::arg("n"), py::arg("pairs"));
    m.def(
        "sample_environment",
        [](py::handle scene_dict, int n, uint64_t seed) {
            auto scene = build(scene_dict);
            if (n < 0) fail("n must be >= 0");
            py::array_t<float> dir({n, 3}), rad({n, 3}), pdf(n);
            {
                py::gil_scoped_release nogil;
                nimbus::sample_environment(*scene, n, seed, dir.mutable_data(), rad.mutable_data(), pdf.mutable_data());
            }
            return py::make_tuple(dir, rad, pdf);
        },
        py::arg("scene"), py::arg("n") = 100000, py::arg("seed") = 0);
    m.def("unit_costs", &py_unit_costs, py::arg("scene"), py::arg("n") = 2000000, py::arg("seed") = 0);
    m.def("sample_free_paths", &py_sample_free_paths, py::arg("scene"), py::arg("origin"), py::arg("direction"),
          py::arg("tmin"), py::arg("tmax"), py::arg("n") = 10000, py::arg("seed") = 0);
    m.def(
        "majorant_cells",
        [](py::handle scene_dict, int volume) {
            auto scene = build(scene_dict);
            if (volume < 0 || volume >= int(scene->volumes.size())) fail("no such volume");
            auto leaves = scene->volumes[volume].maj().leaf_list();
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
        [](py::handle scene_dict, int volume, py::array_t<float, py::array::c_style | py::array::forcecast> pts) {
            // Density at points given in the volume's index coordinates (where its majorant cells are).
            auto scene = build(scene_dict);
            if (volume < 0 || volume >= int(scene->volumes.size())) fail("no such volume");
            if (pts.ndim() != 2 || pts.shape(1) != 3) fail("points must be an n x 3 array");
            py::array_t<float> out(pts.shape(0));
            VolumeReader rd(scene->volumes[volume]);
            for (ssize_t i = 0; i < pts.shape(0); ++i)
                out.mutable_data()[i] = rd.density(Vec3(pts.at(i, 0), pts.at(i, 1), pts.at(i, 2)));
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
