"""Every free-path sampler against closed forms and fine quadrature, per channel.

For a path weight w and the sampled event, the expectations are exact:
  E[w_l 1(escape)]           = T_l(L)
  E[w_l 1(scatter)]          = albedo_l (1 - T_l(L))
  E[w_l 1(absorb)]           = (1 - albedo_l) (1 - T_l(L))
  E[w_l 1(collision < s)]    = 1 - T_l(s)
(single volume: albedo is constant). Each must hold within 4 standard errors.
"""
import numpy as np
import pytest
from scenes import CHROMATIC, GREY, homogeneous, layers, ramp, scene, vdb_grid

N = 20000
METHODS = [
    ("delta", {}),
    ("decomposition", {}),
    ("spectral", {"spectral_scheme": "max"}),
    ("spectral", {"spectral_scheme": "average"}),
    ("spectral", {"spectral_scheme": "history"}),
    ("spectral", {"spectral_scheme": "mis"}),
    ("spectral", {"spectral_scheme": "mis", "majorant_scale": 0.5}),  # non-bounding: still unbiased
    ("spectral-decomposition", {}),
    ("weighted-delta", {}),
    ("weighted-delta", {"majorant_scale": 0.5}),  # non-bounding majorants: still unbiased
    ("auto", {}),
]


def coefficients(core, material):
    c = core.native.principled_coefficients(material["density"], material["color"], material["absorption_color"])
    return np.array(c["sigma_t"]), np.array(c["sigma_s"])


def check(values, expected, what):
    mean = float(np.mean(values))
    se = float(np.std(values, ddof=1)) / np.sqrt(len(values))
    assert abs(mean - expected) <= 4 * se + 1e-7, f"{what}: {mean:.5f} vs exact {expected:.5f} (se {se:.2e})"


def check_medium(core, med, material, method, extra, seed):
    sig_t, sig_s = coefficients(core, material)
    albedo = sig_s / sig_t
    sc = scene([med.volume], method=method, **extra)
    r = core.native.sample_free_paths(sc, med.origin, med.direction, 0.0, med.length, N, seed)
    ev, t, w = r["event"], r["t"], r["weight"]
    assert np.isfinite(w).all()
    T = np.exp(-sig_t * med.tau1(med.length))
    s_mid = 0.5 * med.length
    T_mid = np.exp(-sig_t * med.tau1(s_mid))
    name = f"{method}{extra} on {med.name}"
    for ch in range(3):
        check(w[:, ch] * (ev == 0), T[ch], f"{name}: escape ch{ch}")
        check(w[:, ch] * (ev == 2), albedo[ch] * (1 - T[ch]), f"{name}: scatter ch{ch}")
        check(w[:, ch] * (ev == 1), (1 - albedo[ch]) * (1 - T[ch]), f"{name}: absorb ch{ch}")
        check(w[:, ch] * ((ev != 0) & (t < s_mid)), 1 - T_mid[ch], f"{name}: collision before L/2 ch{ch}")
    return r


@pytest.mark.parametrize("method, extra", METHODS, ids=[m + "".join(f"-{v}" for v in e.values()) for m, e in METHODS])
def test_chromatic_media(core, tmp_path, method, extra):
    for k, med in enumerate([homogeneous(CHROMATIC), layers(CHROMATIC), ramp(CHROMATIC),
                             vdb_grid(core, tmp_path, CHROMATIC)]):
        check_medium(core, med, CHROMATIC, method, extra, seed=100 + k)


@pytest.mark.parametrize("method, extra", METHODS[:2] + METHODS[8:],
                         ids=["delta", "decomposition", "weighted-delta", "weighted-delta-0.5", "auto"])
def test_grey_media(core, tmp_path, method, extra):
    for k, med in enumerate([layers(GREY), vdb_grid(core, tmp_path, GREY)]):
        r = check_medium(core, med, GREY, method, extra, seed=200 + k)
        if extra.get("majorant_scale", 1.0) == 1.0 and method != "weighted-delta":
            # Delta and decomposition on grey media: every weight is exactly 1.
            np.testing.assert_array_equal(r["weight"], 1.0)


def test_auto_picks_the_model_the_scene_needs(core, tmp_path):
    grey = core.Session(scene([vdb_grid(core, tmp_path, GREY).volume]))
    chroma = core.Session(scene([vdb_grid(core, tmp_path, CHROMATIC).volume]))
    assert grey.plan["method"] in ("decomposition", "delta") and not grey.plan["spectral"]
    assert chroma.plan["method"] == "spectral-decomposition" and chroma.plan["spectral"]
    assert chroma.plan["scheme"] == "history"
    assert any("chromatic" in v for v in chroma.plan["volumes"])
    assert any("grey" in v for v in grey.plan["volumes"])


def test_decomposition_saves_lookups(core, tmp_path):
    # Same medium, same hierarchy: sampling the control first means the
    # residual is only tracked up to the control's collision.
    rng = np.random.default_rng(1)
    from scenes import grid_volume
    dens = (0.8 + 0.4 * rng.random((48, 48, 48))).astype(np.float32)
    vol = grid_volume(dens, voxel=0.02, material={"density": 30.0, "color": (0.9, 0.9, 0.9)})
    look = {}
    for m in ("delta", "decomposition"):  # a fine hierarchy (cheap visits), so nodes have a control
        r = core.native.sample_free_paths(scene([vol], method=m, octree_visit_cost=0.25), (0.01, 0.01, 0.02), (1, 0.1, 0.05), 0, 10, 4000, 3)
        look[m] = r["stats"]["lookups"]
    assert look["decomposition"] < 0.5 * look["delta"], look
