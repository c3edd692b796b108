"""Tracking faults kept as tests (issue 9): dense media must terminate and stay
exact, more than 16 overlapping volumes all count, track-length shadows
attenuate every channel, and octree bounds hold for nearest-voxel (mask) reads.

Closed forms throughout; Monte Carlo checks within 4 standard errors."""
import json
import textwrap

import numpy as np
import pytest
from conftest import run_python
from scenes import camera_looking_along_y, grid_volume, homogeneous, layers, scene, trilinear

FREE_PATH = ["delta", "decomposition", "spectral", "spectral-mis", "spectral-decomposition", "weighted-delta",
             "ray-marching"]
SHADOW = ["track-length", "ratio", "residual-ratio", "ray-marching", "unbiased-ray-marching", "telescoping"]


def check_mean(values, expected, what, floor=1e-7):
    values = np.asarray(values, float)
    mean = float(values.mean())
    se = float(values.std(ddof=1)) / np.sqrt(len(values))
    assert abs(mean - expected) <= 4 * se + floor, f"{what}: {mean:.6g} vs exact {expected:.6g} (se {se:.2e})"


# ---------------------------------------------------------------- dense media (item 1)

# Runs in a fresh process: on the old code every free-path tracker looped
# forever at these densities (the tentative step fell below the float
# resolution of t), so a hang must fail the test, not stall the run.
DENSE_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from nimbus import core
    from scenes import grid_volume, scene
    out = {{}}
    for label, density, value in {cases!r}:
        mat = {{"density": density, "color": (0.9, 0.7, 0.5), "absorption_color": (0, 0, 0)}}
        vol = grid_volume(np.full((16, 16, 16), value, np.float32), voxel=0.1, material=mat)
        for m in {free!r}:
            r = core.native.sample_free_paths(scene([vol], method=m), (-5, 0.01, 0.02), (1, 0, 0), 0, 10, {n}, 5)
            out[f"{{label}} free {{m}}"] = {{"event": r["event"].tolist(), "t": r["t"].tolist(),
                                      "w": r["weight"].tolist()}}
        for e in {shadow!r}:
            v = core.native.estimate(scene([vol]), (-5, 0.01, 0.02), (1, 0, 0), 0, 10, e, -1, {n}, 6)
            out[f"{{label}} shadow {{e}}"] = {{"T": v.tolist()}}
    print("RESULT " + json.dumps(out), flush=True)
""")

# (label, Density input, voxel value): sigma x density 1e10, 1e20, 3e38 and
# one that overflows float to inf (1e30 x 3e38). The scene description takes Density
# inputs up to 1e30, voxels up to the largest float.
DENSE = [("1e10", 1e10, 1.0), ("1e20", 1e20, 1.0), ("3e38", 1.0, 3e38), ("overflow", 1e30, 3e38)]


@pytest.fixture(scope="module")
def dense_results():
    from conftest import ROOT
    n = 3000
    code = DENSE_SCRIPT.format(tests=str(ROOT / "tests" / "core"), cases=DENSE, free=FREE_PATH, shadow=SHADOW, n=n)
    proc = run_python(code, timeout=180)
    line = next(l for l in reversed(proc.stdout.splitlines()) if l.startswith("RESULT "))
    return json.loads(line[7:])


@pytest.mark.parametrize("label", [c[0] for c in DENSE])
def test_dense_box_free_paths_collide_in_the_first_voxel(dense_results, label):
    # The box's first voxel (with its trilinear ramp from the zero border)
    # starts 4.15 along the ray: every path collides there, none escapes, and
    # scatters versus absorptions follow the albedo 0.9 / 0.7 / 0.5 per channel.
    albedo = np.array([0.9, 0.7, 0.5])
    for m in FREE_PATH:
        r = dense_results[f"{label} free {m}"]
        ev, t, w = np.array(r["event"]), np.array(r["t"]), np.array(r["w"])
        assert np.isfinite(w).all(), (label, m)
        assert (ev != 0).all(), f"{label} {m}: {np.sum(ev == 0)} paths escaped a box of optical depth >= 1e10"
        assert ((t >= 4.15 - 1e-5) & (t <= 4.25)).all(), (label, m, t.min(), t.max())
        if m == "ray-marching":
            continue  # biased baseline: its event split is not a closed form
        for ch in range(3):
            check_mean(w[:, ch] * (ev == 2), albedo[ch], f"{label} {m} scatter ch{ch}")
            check_mean(w[:, ch] * (ev == 1), 1 - albedo[ch], f"{label} {m} absorb ch{ch}")


@pytest.mark.parametrize("label", [c[0] for c in DENSE])
def test_dense_box_is_opaque_to_shadow_rays(dense_results, label):
    for e in SHADOW:
        T = np.array(dense_results[f"{label} shadow {e}"]["T"])
        assert np.isfinite(T).all() and (T == 0).all(), (label, e, T.mean(axis=0))


def test_slab_of_optical_depth_30(core):
    # exp(-30) = 9.4e-14: finite, far below what 20000 samples resolve; every
    # estimator must give (almost) zero and never a NaN.
    med = homogeneous({"density": 15.0, "color": (0.7, 0.7, 0.7), "absorption_color": (0, 0, 0)})
    assert med.tau1(med.length) == pytest.approx(2.0)
    exact = np.exp(-30.0)
    for e in ("track-length", "ratio", "residual-ratio"):
        v = core.native.estimate(scene([med.volume]), med.origin, med.direction, 0, med.length, e, -1, 20000, 3)
        assert np.isfinite(v).all()
        for ch in range(3):
            check_mean(v[:, ch], exact, f"depth 30 {e} ch{ch}", floor=1e-12)
    for m in ("delta", "spectral", "spectral-mis", "weighted-delta"):
        r = core.native.sample_free_paths(scene([med.volume], method=m), med.origin, med.direction, 0, med.length,
                                          20000, 4)
        for ch in range(3):
            check_mean(r["weight"][:, ch] * (r["event"] == 0), exact, f"depth 30 {m} escape ch{ch}", floor=1e-12)


def spike_medium(material):
    """A smooth medium with one voxel 1e10 times denser in a far corner, under a
    one-node octree: the majorant is ~1e12 per unit along a ray that only sees
    the smooth part, so every tentative step is far below the float resolution
    of t ~ 5 and the tracker must pass float cells in closed form."""
    n = 24
    i = np.arange(n, dtype=float)
    dens = (1.0 + 0.5 * np.sin(i / 3.0)[:, None, None] * np.cos(i / 4.0)[None, :, None]
            * np.ones((1, 1, n))).astype(np.float32)
    dens[1, 1, 1] = 1e10
    return grid_volume(dens, voxel=0.1, material=material)


def exact_along(vol, sigma, origin, direction, t0, t1, n=20001):
    # The core receives tmin/tmax as floats: at a density of ~1e3 per unit the
    # rounding of 5.0015 to float already moves T by 1e-4.
    inv = np.linalg.inv(np.asarray(vol["index_to_world"], float))
    t = np.linspace(float(np.float32(t0)), float(np.float32(t1)), n)
    pw = np.asarray(origin, float)[None, :] + t[:, None] * np.asarray(direction, float)[None, :]
    pi = (inv[:3, :3] @ pw.T).T + inv[:3, 3]
    vals = trilinear(np.asarray(vol["density_array"], float), pi)
    tau1 = np.trapz(vals, t)
    return np.exp(-np.asarray(sigma) * tau1)


CHROMA = {"density": 600.0, "color": (0.9, 0.5, 0.2), "absorption_color": (0.1, 0.4, 0.8)}


# In a fresh process for the same reason as the dense box: the old code never returned.
STALLED_SCRIPT = textwrap.dedent("""
    import json, os, sys
    sys.path[:0] = [{tests!r}, os.path.dirname({tests!r})]
    from nimbus import core
    from scenes import scene
    from test_tracking_faults import spike_medium, CHROMA, STALLED_RAY
    vol = spike_medium(CHROMA)
    origin, d, t0, t1 = STALLED_RAY
    n, out = 3000, {{}}
    sc = scene([vol], octree_depth=1)
    for e in ("track-length", "ratio", "residual-ratio"):
        out[e] = core.native.estimate(sc, origin, d, t0, t1, e, -1, n, 11).tolist()
    out["track-length channel 1"] = core.native.estimate(sc, origin, d, t0, t1, "track-length", 1, n, 12).tolist()
    for m in ("delta", "decomposition", "spectral", "spectral-mis", "spectral-decomposition", "weighted-delta"):
        r = core.native.sample_free_paths(scene([vol], method=m, octree_depth=1), origin, d, t0, t1, n, 21)
        out[m] = (r["weight"] * (r["event"] == 0)[:, None]).tolist()
    print("RESULT " + json.dumps(out), flush=True)
""")
STALLED_RAY = ((-5.0, 0.03, -0.04), (1.0, 0.0, 0.0), 5.0, 5.0015)  # ~3000 float cells of t


def test_stalled_tracking_is_unbiased(core):
    from conftest import ROOT
    vol = spike_medium(CHROMA)
    sig = np.array(core.native.principled_coefficients(CHROMA["density"], CHROMA["color"],
                                                       CHROMA["absorption_color"])["sigma_t"])
    origin, d, t0, t1 = STALLED_RAY
    exact = exact_along(vol, sig, origin, d, t0, t1)
    assert np.all((exact > 0.05) & (exact < 0.95)), exact
    proc = run_python(STALLED_SCRIPT.format(tests=str(ROOT / "tests" / "core")), timeout=300)
    res = json.loads(next(l for l in reversed(proc.stdout.splitlines()) if l.startswith("RESULT "))[7:])
    # Ratio tracking passes each float cell with its exact factor, so its
    # spread is tiny: what remains is float rounding of positions and
    # coefficients (~1e-7 relative per cell, a random walk over ~3000 cells).
    floor = 1e-5 * exact
    for e in ("track-length", "ratio", "residual-ratio"):
        v = np.array(res[e])
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"stalled {e} all-channel ch{ch}", floor[ch])
    v = np.array(res["track-length channel 1"])  # one channel tracked
    check_mean(v[:, 1], exact[1], "stalled track-length channel 1", floor[1])
    for m in ("delta", "decomposition", "spectral", "spectral-mis", "spectral-decomposition", "weighted-delta"):
        est = np.array(res[m])  # E[w 1(escape)] = T per channel
        assert np.isfinite(est).all()
        for ch in range(3):
            check_mean(est[:, ch], exact[ch], f"stalled {m} escape ch{ch}")


# ---------------------------------------------------------------- overlap (item 4)

def test_twenty_coincident_volumes_act_as_one_twenty_times_denser(core):
    # On the old code only 16 overlapping volumes counted: 20 copies
    # attenuated like 16, and 4/20 of the emission was missing.
    k = 20
    mat = {"density": 0.025, "color": (0.7, 0.7, 0.7), "absorption_color": (0, 0, 0)}  # sigma_t = 0.025 each
    med = homogeneous(mat)
    copies = [dict(med.volume, name=f"copy {i}") for i in range(k)]
    exact = np.exp(-k * 0.025 * med.tau1(med.length))
    assert 0.2 < exact < 0.5
    for e in ("track-length", "ratio", "residual-ratio"):
        v = core.native.estimate(scene(copies), med.origin, med.direction, 0, med.length, e, -1, 20000, 8)
        check_mean(v[:, 0], exact, f"{k} copies {e}")
    for m in ("delta", "spectral", "spectral-mis", "weighted-delta"):
        r = core.native.sample_free_paths(scene(copies, method=m), med.origin, med.direction, 0, med.length, 20000, 9)
        check_mean(r["weight"][:, 0] * (r["event"] == 0), exact, f"{k} copies {m}")


def test_twenty_overlapping_emitters_all_count(core):
    # Emission-only boxes (no extinction): a pixel sees k E L.
    n, voxel, k = 8, 0.1, 20
    E = np.array([1.0, 0.5, 0.25])
    boxes = []
    for i in range(k):
        vol = grid_volume(np.ones((n, n, n), np.float32), voxel=voxel, name=f"emitter {i}")
        vol.pop("material")
        vol.update(shader=[{"type": "emission", "color": tuple(E), "strength": 1.0}], padding=0)
        boxes.append(vol)
    img, s = core.render(scene(boxes, res=(8, 8), spp=32, camera=camera_looking_along_y(half=0.3)))
    px = img[2:6, 2:6, :3].reshape(-1, 3)
    mean, se = px.mean(0), px.std(0, ddof=1) / np.sqrt(len(px))
    expect = k * E * n * voxel
    assert np.all(np.abs(mean - expect) <= 4 * se + 1e-4 * expect), (mean, expect, se)


# ---------------------------------------------------------------- track-length, zero channel (item 6a)

def test_track_length_shadows_with_a_zero_extinction_channel(core):
    # Volume Scatter-like: sigma_t = sigma_s = colour x density, blue 0. On the
    # old code the all-channel track-length estimator never attenuated (its
    # real-collision probability is the smallest channel's, 0).
    mat = {"density": 0.6, "color": (0.9, 0.5, 0.0), "absorption_color": (1, 1, 1)}
    c = core.native.principled_coefficients(mat["density"], mat["color"], mat["absorption_color"])
    sig = np.array(c["sigma_t"])
    assert sig[2] == 0 and sig[0] > 0 and sig[1] > 0
    for med in (homogeneous(mat), layers(mat)):
        exact = np.exp(-sig * med.tau1(med.length))
        assert exact[0] < 0.5 and exact[2] == 1.0
        v = core.native.estimate(scene([med.volume]), med.origin, med.direction, 0, med.length, "track-length", -1,
                                 30000, 13)
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"track-length zero-blue {med.name} ch{ch}")
        assert np.all(v[:, 2] == 1.0)


# ---------------------------------------------------------------- mask bounds (item 6b)

def test_majorant_bounds_hold_for_nearest_voxel_masks(core):
    # A medium that names no grid fills the domain, read as the nearest voxel.
    # Dense enough that the structure uses fine cells at the domain's border,
    # where trilinear bounds would fall below the value the nearest read returns.
    rng = np.random.default_rng(5)
    dens = np.zeros((12, 10, 9), np.float32)
    dens[3:9, 2:8, 2:7] = 1.0
    vol = grid_volume(dens, voxel=0.1)
    vol.pop("material")
    vol.update(shader=[{"type": "scatter", "color": (1, 1, 1), "density": 5000.0}], padding=0)
    sc = scene([vol], octree_depth=16, octree_visit_cost=0.25)
    leaves = core.native.majorant_cells(sc)
    lo, hi, dmin, dmax = leaves[:, 0:3], leaves[:, 3:6], leaves[:, 6], leaves[:, 7]
    assert (hi - lo).min() <= 2.0, "the test needs cells of a voxel or two at the border"
    pts, owner = [], []
    for i in range(len(leaves)):
        pts.append(lo[i] + rng.random((16, 3)) * (hi[i] - lo[i]) * 0.999)
        owner.append(np.full(16, i))
    pts, owner = np.concatenate(pts).astype(np.float32), np.concatenate(owner)
    v = core.native.lookup(sc, 0, pts)
    assert v.max() == 1.0 and np.all((v == 0.0) | (v == 1.0))  # a domain: nearest reads give 0 or 1
    bad = (v < dmin[owner] - 1e-6) | (v > dmax[owner] + 1e-6)
    assert not bad.any(), f"{bad.sum()} mask lookups outside their leaf's bounds"


def test_extinction_beyond_float_range_is_scaled_with_a_warning(core):
    # sigma x density of 3e68 per unit length: scaled to 1e34 (same albedo, as opaque), said once.
    vol = grid_volume(np.full((4, 4, 4), 3e38, np.float32), voxel=0.1,
                      material={"density": 1e30, "color": (0.9, 0.7, 0.5), "absorption_color": (0, 0, 0)})
    s = core.Session(scene([vol]))
    hits = [w for w in s.warnings if "beyond float range" in w]
    assert len(hits) == 1 and "3e+68" in hits[0], s.warnings
    plain = core.Session(scene([grid_volume(np.ones((4, 4, 4), np.float32), voxel=0.1,
                                            material={"density": 1e20})]))
    assert not any("beyond float range" in w for w in plain.warnings), plain.warnings


# A ray starting (t = 0) where the density is exactly zero at the foot of a ramp under a
# huge majorant (1e32 per unit): before tracking crossed the lookups' float resolution in
# closed form, it stepped through every float value of t from ~1e-32 up (found by the
# scene-description fuzzer); each estimate took seconds. In a fresh process: a hang fails.
RAMP_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from nimbus import core
    from scenes import grid_volume, scene
    d = np.zeros((4, 3, 3), np.float32)
    d[2:] = 100.0  # x index 1 (world x = -0.05) is zero, index 2 (x = 0.05) 100
    vol = grid_volume(d, voxel=0.1, material={{"density": 1e30, "color": (1, 1, 1), "absorption_color": (0, 0, 0)}})
    out = {{}}
    for e in ("ratio", "residual-ratio", "track-length"):
        out[e] = core.native.estimate(scene([vol]), (-0.05, 0, 0), (1, 0, 0), 0, 1, e, -1, 200, 3).tolist()
    r = core.native.sample_free_paths(scene([vol], method="delta"), (-0.05, 0, 0), (1, 0, 0), 0, 1, 200, 4)
    out["t"] = r["t"].tolist()
    print("RESULT " + json.dumps(out), flush=True)
""")


def test_ray_from_the_foot_of_a_dense_ramp_terminates_exactly():
    from conftest import ROOT
    proc = run_python(RAMP_SCRIPT.format(tests=str(ROOT / "tests" / "core")), timeout=60)
    out = json.loads(next(l for l in reversed(proc.stdout.splitlines()) if l.startswith("RESULT "))[7:])
    for e in ("ratio", "residual-ratio", "track-length"):
        assert (np.array(out[e]) == 0).all(), e  # optical depth ~1e30 along the ramp: opaque
    t = np.array(out["t"])
    assert ((t >= 0) & (t < 1e-6)).all(), (t.min(), t.max())  # collides within the first micro-unit
