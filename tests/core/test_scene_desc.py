"""The scene description's schema, the cancellable SceneLoader, per-grid transforms,
degenerate camera frames and grid messages (issue 9, items 3, 6c, 6d, 7)."""
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
from scenes import camera_looking_along_y, grid_volume, optical_depth, scene

DOC = Path(__file__).resolve().parents[2] / "docs" / "scene-description.md"


def session_error(core, desc):
    with pytest.raises(RuntimeError) as e:
        core.Session(desc)
    return str(e.value)


# ---------------------------------------------------------------- schema

def test_unknown_key_names_the_path_and_a_suggestion(core):
    desc = scene([grid_volume(np.ones((4, 4, 4), np.float32)), grid_volume(np.ones((4, 4, 4), np.float32))])
    desc["volumes"][1]["material"] = {"densty": 2.0}
    msg = session_error(core, desc)
    assert msg == "volumes[1].material: unknown key 'densty' (did you mean 'density'?)"


def test_unknown_top_level_and_closure_keys(core):
    desc = scene([])
    desc["sunz"] = []
    assert "unknown key 'sunz' (did you mean 'suns'?)" in session_error(core, desc)
    v = grid_volume(np.ones((4, 4, 4), np.float32))
    del v["material"]
    v["shader"] = [{"type": "scatter", "emission_strength": 1.0}]
    assert session_error(core, scene([v])).startswith("volumes[0].shader[0]: unknown key 'emission_strength'")
    v["shader"] = [{"type": "scater"}]
    assert "volumes[0].shader[0].type: unknown closure type 'scater' (did you mean 'scatter'?)" in \
        session_error(core, scene([v]))


@pytest.mark.parametrize("change, message", [
    ({"spp": 16.5}, "settings.spp: must be an integer, got 16.5"),
    ({"spp": "16"}, "settings.spp: must be an integer, got str"),
    ({"octree_depth": 0}, "settings.octree_depth: octree depth must be between 1 and 16, got 0"),
    ({"majorant_scale": 1e300}, "settings.majorant_scale: majorant scale must be between 0.01 and 100"),
    ({"shadow": "rato"}, "settings.shadow: unknown shadow estimator 'rato' (did you mean 'ratio'?)"),
    ({"threads": True}, "settings.threads: must be an integer, got bool"),
])
def test_wrong_types_and_ranges_name_the_key(core, change, message):
    desc = scene([])
    desc["settings"].update(change)
    assert message in session_error(core, desc)


def test_wrong_nested_types_name_the_key(core):
    desc = scene([grid_volume(np.ones((4, 4, 4), np.float32))])
    desc["volumes"][0]["material"]["color"] = (1, 2)
    assert session_error(core, desc).startswith("volumes[0].material.color: must be 3 numbers")
    desc = scene([])
    desc["lights"] = [{"type": "POINT", "position": (0, 0, 0), "normalize": "yes"}]
    assert session_error(core, desc) == "lights[0].normalize: must be true or false, got str"
    desc = scene([])
    desc["world"] = {"color": (0, 0, 0), "environment": np.zeros((0, 4, 3))}
    assert "world.environment: is empty" in session_error(core, desc)


def test_every_key_the_add_on_exports_is_accepted(core):
    """The keys addon/nimbus/export/*.py writes (one of each closure and light)."""
    principled = {"type": "principled", "weight": 1.0, "density": 1.0, "grid": "density", "color": (0.5, 0.5, 0.5),
                  "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.0, "emission_strength": 0.0,
                  "emission_color": (1.0, 1.0, 1.0), "blackbody_intensity": 0.0, "blackbody_tint": (1.0, 1.0, 1.0),
                  "temperature": 1000.0, "temperature_grid": "", "color_grid": ""}
    shader = [principled,
              {"type": "scatter", "color": (0.8, 0.8, 0.8), "density": 1.0, "grid": "", "anisotropy": 0.0,
               "weight": 0.5},
              {"type": "absorption", "color": (0.8, 0.8, 0.8), "density": 1.0, "grid": "", "weight": 0.5},
              {"type": "emission", "color": (1.0, 1.0, 1.0), "strength": 0.0, "weight": 1.0}]
    v = grid_volume(np.ones((4, 4, 4), np.float32))
    del v["material"]
    v.update(shader=shader, domain_grids=["density"], density_scale=1.0, clipping=0.001, precision="half")
    common = {"name": "l", "normalize": True, "visible_camera": False, "visible_volume": True, "volume_factor": 1.0}
    desc = scene([v], suns=[dict(common, to_light=(0, 0, 1), irradiance=(1, 1, 1), angle=0.1)])
    desc["lights"] = [
        dict(common, type="POINT", position=(0, 0, 2), power=(1, 1, 1), radius=0.1, soft_falloff=True),
        dict(common, type="SPOT", position=(0, 0, 2), power=(1, 1, 1), radius=0.1, soft_falloff=True,
             matrix=tuple(tuple(r) for r in np.eye(4)), spot_size=0.8, spot_blend=0.1),
        dict(common, type="AREA", position=(0, 0, 2), power=(1, 1, 1), u=(0.5, 0, 0), v=(0, 0.5, 0),
             normal=(0, 0, -1), ellipse=False, spread=math.pi)]
    desc["camera"].update(aperture=0.01, focus_distance=5.0, blades=0, rotation=0.0, ratio=1.0)
    desc["world"] = {"color": (0.0, 0.0, 0.0), "environment": np.ones((4, 8, 3), np.float32), "strength": 1.0}
    desc["settings"].update(time_limit=0.0, method="auto", spectral_scheme="history", shadow="auto",
                            octree_depth=12, octree_visit_cost=4.0, majorant_scale=1.0, step=1.0,
                            sampler="sobol", scatter="reservoir")
    s = core.Session(desc)
    assert not s.errors


def test_none_means_the_default(core):
    desc = scene([grid_volume(np.ones((4, 4, 4), np.float32))])
    desc["settings"]["time_limit"] = None
    desc["volumes"][0]["material"]["anisotropy"] = None
    core.Session(desc)


def test_docs_describe_every_key_of_the_schema(core):
    text = DOC.read_text()
    sections = dict(re.findall(r"^### `(\w+)`\n(.*?)(?=^### |\Z)", text, re.M | re.S))
    for row in core.native.schema():
        assert row["kind"] in sections, f"docs/scene-description.md lacks a section for '{row['kind']}'"
        assert f"| `{row['key']}` |" in sections[row["kind"]], f"{row['kind']}.{row['key']} is not documented"


# ---------------------------------------------------------------- SceneLoader

def many_volumes(n=60, size=40):
    rng = np.random.default_rng(3)
    return scene([grid_volume(rng.random((size, size, size), dtype=np.float32), name=f"v{i}") for i in range(n)])


def test_loader_builds_what_session_builds(core):
    desc = scene([grid_volume(np.ones((6, 6, 6), np.float32))], world=(0.1, 0.2, 0.3))
    loader = core.native.SceneLoader(desc)
    assert loader.wait(60)
    assert loader.done and loader.progress == 1.0 and isinstance(loader.stage, str)
    sc = loader.scene()
    assert sc.errors == [] and sc.plan["method"] == core.Session(desc).plan["method"]
    a, b = core.Session(sc), core.Session(desc)
    for s in (a, b):
        s.start()
        s.wait()
    np.testing.assert_array_equal(a.image(), b.image())


def test_loader_raises_schema_errors_at_once(core):
    desc = scene([])
    desc["settings"]["sspp"] = 4
    with pytest.raises(RuntimeError, match=r"settings: unknown key 'sspp' \(did you mean 'spp'\?\)"):
        core.native.SceneLoader(desc)


def test_loader_reports_a_failed_build(core):
    desc = scene([])
    desc["lights"] = [{"type": "AREA", "position": (0, 0, 0), "u": (1, 0, 0), "v": (0, 1, 0), "normal": (0, 0, 0)}]
    loader = core.native.SceneLoader(desc)
    with pytest.raises(RuntimeError, match="zero normal"):
        loader.scene()


def test_loader_cancel(core):
    loader = core.native.SceneLoader(many_volumes())
    # Stage and progress while it runs: it names the volume it is at.
    seen = None
    while not loader.done:
        st = loader.stage
        if "'v" in st:
            seen = (st, loader.progress)
            break
        time.sleep(0.0005)
    loader.cancel()
    assert loader.wait(30)  # generous: only catches a hang
    assert seen is not None and 0.0 <= seen[1] < 1.0
    assert re.match(r"(building|reading) 'v\d+", seen[0]), seen
    with pytest.raises(core.native.Cancelled):
        loader.scene()
    assert issubclass(core.native.Cancelled, RuntimeError)


def test_loader_progress_rises_from_0_to_1(core):
    loader = core.native.SceneLoader(many_volumes(20, 24))
    seen = []
    while not loader.wait(0.0005):
        seen.append(loader.progress)
    seen.append(loader.progress)
    assert all(0.0 <= p <= 1.0 for p in seen)
    assert all(b >= a for a, b in zip(seen, seen[1:])), seen
    assert seen[-1] == 1.0 and loader.stage == "planning"
    assert len(loader.scene().plan["volumes"]) == 20


def test_loader_dropped_while_building(core):
    loader = core.native.SceneLoader(many_volumes(20))
    del loader  # cancels and joins; must not crash or hang


# ---------------------------------------------------------------- per-grid transforms (item 6c)

def box_optical_depth(lo, hi, origin, direction):
    """Length of a ray inside an axis-aligned box."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    with np.errstate(divide="ignore"):
        t0, t1 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
    tn, tf = np.minimum(t0, t1).max(), np.maximum(t0, t1).min()
    return max(0.0, tf - tn)


def placed(shape, voxel, lo_world, value=1.0):
    """A grid entry whose voxel centres start at lo_world with the given spacing."""
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = lo_world
    return {"array": np.full(shape, value, np.float32), "index_to_world": m}


def transmittance(core, desc, origin, direction, n=40000):
    t = core.native.estimate(desc, origin, direction, 0.0, 20.0, "ratio", 0, n, 7)[:, 0]
    return t.mean(), t.std(ddof=1) / math.sqrt(n)


def test_each_medium_uses_its_own_grids_transform(core):
    # Two density grids of different voxel sizes and offsets, one closure each.
    a = placed((8, 8, 8), 0.1, (-0.35, -0.35, -0.35))
    b = placed((10, 10, 10), 0.05, (0.4, -0.2, -0.2))
    v = {"name": "two", "density_array": np.zeros((2, 2, 2), np.float32), "grid": "unused",
         "grids": {"a": a, "b": b},
         "shader": [{"type": "absorption", "grid": "a", "density": 2.0, "color": (0, 0, 0)},
                    {"type": "absorption", "grid": "b", "density": 3.0, "color": (0, 0, 0)}]}
    origin, direction = (-3.0, 0.01, 0.02), (1.0, 0.0, 0.0)
    tau = 0.0
    for g, sigma in ((a, 2.0), (b, 3.0)):
        vol = {"density_array": g["array"], "index_to_world": g["index_to_world"]}
        tau += optical_depth(vol, sigma, origin, direction, 0.0, 6.0)
    mean, se = transmittance(core, scene([v]), origin, direction)
    assert abs(mean - math.exp(-tau)) < 4 * se + 1e-6, (mean, math.exp(-tau), se)


def test_domain_covers_the_union_of_grid_boxes_in_world_space(core):
    # A constant closure (no grid) fills the domain: the union box of both grids,
    # each padded by one voxel of its own size.
    a = placed((6, 6, 6), 0.1, (-0.25, -0.25, -0.25))
    b = placed((4, 4, 4), 0.2, (0.65, -0.35, -0.35))  # cell faces on a's lattice: no rounding
    v = {"name": "dom", "density_array": a["array"], "index_to_world": a["index_to_world"], "grids": {"b": b},
         "domain_grids": ["density", "b"],
         "shader": [{"type": "absorption", "grid": "", "density": 0.7, "color": (0, 0, 0)}]}
    # Voxel i's cell is [i, i + 1) in index space (Cycles' volume mesh). In world x, a's cells
    # span [-0.25, 0.35), padded [-0.35, 0.45); b's [0.65, 1.45), padded [0.45, 1.65).
    lo, hi = (-0.35, -0.55, -0.55), (1.65, 0.65, 0.65)
    for origin, direction in (((-3.0, 0.05, 0.02), (1.0, 0.0, 0.0)), ((0.9, -3.0, 0.1), (0.0, 1.0, 0.0))):
        tau = 0.7 * box_optical_depth(lo, hi, origin, direction)
        mean, se = transmittance(core, scene([v]), origin, direction)
        assert abs(mean - math.exp(-tau)) < 4 * se + 1e-6, (origin, mean, math.exp(-tau), se)


def colour_medium(colour_grid_entry):
    dens = np.ones((8, 8, 8), np.float32)
    v = grid_volume(dens, voxel=0.1)
    v["grids"] = {"col": colour_grid_entry}
    v["material"] = {"density": 2.0, "color": (0.9, 0.6, 0.3), "absorption_color": (0.2, 0.2, 0.2),
                     "color_grid": "col"}
    return v


def test_colour_grid_with_its_own_transform_reads_like_the_aligned_one(core):
    # The colour grid varies linearly in world x (trilinear reproduces it exactly), so any
    # sampling of it, aligned or not, gives the same colour at the same world point.
    def ramp_entry(voxel, lo, shape):
        x = lo[0] + voxel * np.arange(shape[0])
        arr = np.broadcast_to((0.5 + 0.4 * x)[:, None, None], shape).astype(np.float32)
        m = np.eye(4)
        m[:3, :3] *= voxel
        m[:3, 3] = lo
        return {"array": np.ascontiguousarray(arr), "index_to_world": m}
    aligned = colour_medium(ramp_entry(0.1, (-0.35, -0.35, -0.35), (8, 8, 8)))
    finer = colour_medium(ramp_entry(0.04, (-0.6, -0.5, -0.55), (31, 26, 28)))
    origin, direction = (-3.0, 0.03, -0.02), (1.0, 0.1, 0.05)
    m1, s1 = transmittance(core, scene([aligned]), origin, direction)
    m2, s2 = transmittance(core, scene([finer]), origin, direction)
    assert abs(m1 - m2) < 4 * math.hypot(s1, s2) + 1e-6, (m1, m2)
    assert m1 < 0.9  # the medium is there


# ---------------------------------------------------------------- camera (item 6d)

@pytest.mark.parametrize("ortho", [True, False])
def test_zero_area_view_frame_shows_the_world(core, ortho):
    cam = camera_looking_along_y(ortho=ortho)
    cam["frame"] = [(0.0, 0.0, -1.0)] * 4  # orthographic scale 0 (or a zero sensor)
    world = (0.25, 0.5, 0.75)
    vol = grid_volume(np.ones((10, 10, 10), np.float32), voxel=0.2, material={"density": 5.0})
    s = core.Session(scene([vol], camera=cam, res=(6, 5), world=world,
                           suns=[{"to_light": (0, -1, 0), "irradiance": (3, 3, 3), "visible_camera": True}]))
    s.start()
    s.wait()
    img = s.image()
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(world, img[..., :3].shape), rtol=1e-6)
    assert any("view frame has zero area" in w for w in s.warnings)


# ---------------------------------------------------------------- grid messages (item 7)

def test_unused_temperature_grid_is_not_read(core, tmp_path):
    """A material with Blackbody Intensity 0 names a temperature grid; the add-on lists it in
    domain_grids. When nothing fills the domain, the core never reads it, so a temperature
    grid of the wrong type gives no message."""
    p = tmp_path / "fire.vdb"
    core.native.write_vdb(str(p), {"density": np.ones((6, 6, 6), np.float32),
                                   "temperature": np.ones((6, 6, 6, 3), np.float32)}, np.eye(4) * 0.1)
    v = {"name": "fire", "filepath": str(p), "grid": "density", "domain_grids": ["density", "temperature"],
         "matrix": np.eye(4),
         "shader": [{"type": "principled", "grid": "density", "density": 2.0, "blackbody_intensity": 0.0,
                     "temperature_grid": "temperature"}]}
    s = core.Session(scene([v]))
    assert not s.errors
    assert not any("temperature" in m for m in s.warnings + s.errors), s.warnings
    assert len(s.plan["volumes"]) == 1


def test_vector_grid_in_the_domain_counts_by_its_box(core, tmp_path):
    # A constant closure fills the domain; a vector grid the shader requests widens it (Cycles).
    p = tmp_path / "vel.vdb"
    vel = np.zeros((10, 10, 10, 3), np.float32)
    vel[7:9, 4:6, 4:6, 0] = 1.0
    dens = np.zeros((10, 10, 10), np.float32)
    dens[2:4, 4:6, 4:6] = 1.0
    core.native.write_vdb(str(p), {"density": dens, "velocity": vel}, np.eye(4) * 0.1 + np.diag([0, 0, 0, 0.9]))
    v = {"name": "v", "filepath": str(p), "grid": "density", "domain_grids": ["density", "velocity"],
         "matrix": np.eye(4), "shader": [{"type": "absorption", "grid": "", "density": 1.0, "color": (0, 0, 0)}]}
    s = core.Session(scene([v]))
    assert not s.errors
    # Voxels 2..8 along x, padded by one: cells [1, 10) x 0.1 in world x.
    origin = (-1.0, 0.45, 0.45)
    mean, se = transmittance(core, scene([v]), origin, (1.0, 0.0, 0.0))
    assert abs(mean - math.exp(-0.9)) < 4 * se + 1e-6, mean
