"""Delta tracking (track-length) and ratio tracking against closed forms and
fine quadrature, within 4 standard errors of the Monte Carlo estimate."""
import numpy as np
import pytest
from scenes import grid_volume, optical_depth, scene

N = 40000
ESTIMATORS = ["ratio", "track-length"]


def check(core, sc, origin, direction, t0, t1, expected, estimator, channel=0, seed=3):
    v = core.native.estimate(sc, origin, direction, t0, t1, estimator, channel, N, seed)
    mean = float(v.mean())
    se = float(v.std(ddof=1)) / np.sqrt(len(v))
    assert se > 0, "degenerate estimator: no variance at all"
    assert abs(mean - expected) <= 4 * se, f"{estimator}: {mean:.5f} vs exact {expected:.5f} (se {se:.5f})"
    return mean, se


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_homogeneous_slab(core, estimator):
    # Constant voxels 0..n-1 along x; with the zero border the trilinear profile
    # ramps linearly over one voxel at each end, so tau = sigma * n * voxel exactly.
    n, voxel, sigma = 20, 0.1, 1.3
    dens = np.ones((n, 8, 8), np.float32)
    vol = grid_volume(dens, voxel=voxel, material={"density": sigma, "color": (0.5, 0.5, 0.5)})
    sigma_t = core.native.principled_coefficients(sigma, (0.5,) * 3, (0,) * 3)["sigma_t"][0]
    assert sigma_t == pytest.approx(sigma)  # Color 0.5, no absorption colour: sigma_t = density
    check(core, scene([vol]), (-5.0, 0.0, 0.0), (1, 0, 0), 0.0, 10.0, np.exp(-sigma * n * voxel), estimator)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_piecewise_constant_layers(core, estimator):
    # Layers of different density along x; along an axis-aligned ray through
    # voxel centres the trilinear profile is piecewise linear, so the optical
    # depth is the trapezoid sum of the voxel values (plus the border ramps).
    layers = np.array([0.2, 0.2, 3.0, 3.0, 3.0, 0.0, 0.0, 1.5, 1.5, 0.7])
    voxel = 0.2
    dens = np.repeat(layers[:, None, None], 6, axis=1).repeat(6, axis=2).astype(np.float32)
    vol = grid_volume(dens, voxel=voxel, material={"density": 1.0, "color": (1, 1, 1)})
    padded = np.r_[0.0, layers, 0.0]
    tau = voxel * np.sum(0.5 * (padded[1:] + padded[:-1]))
    # y, z at a voxel centre (index 2 of 6 -> offset -0.5 voxel from the centre)
    o = (-5.0, -0.5 * voxel, -0.5 * voxel)
    check(core, scene([vol], majorant_cell=3), o, (1, 0, 0), 0.0, 10.0, np.exp(-tau), estimator)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_linear_ramp_oblique_ray(core, estimator):
    # Density rising linearly in x, oblique ray: compare with fine quadrature.
    n = 24
    ramp = np.linspace(0.0, 2.0, n)[:, None, None] * np.ones((1, n, n))
    vol = grid_volume(ramp.astype(np.float32), voxel=0.1, material={"density": 1.5, "color": (1, 1, 1)})
    o, d = np.array([-2.0, -1.7, -1.1]), np.array([1.0, 0.8, 0.5])
    d /= np.linalg.norm(d)
    tau = optical_depth(vol, 1.5, o, d, 0.0, 6.0)
    check(core, scene([vol], majorant_cell=4), o, d, 0.0, 6.0, np.exp(-tau), estimator)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_random_grid_rotated_transform(core, estimator):
    # Random voxels under a rotated, non-uniformly scaled transform.
    rng = np.random.default_rng(5)
    dens = rng.random((14, 11, 9)).astype(np.float32)
    vol = grid_volume(dens, voxel=0.1, material={"density": 2.0, "color": (1, 1, 1)})
    c, s = np.cos(0.6), np.sin(0.6)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, 1.6, 0.7])
    m = np.asarray(vol["index_to_world"])
    m[:3, :3] = rot @ m[:3, :3]
    m[:3, 3] = rot @ m[:3, 3]
    vol["index_to_world"] = m
    o, d = np.array([-1.5, -1.0, -0.3]), np.array([1.0, 0.6, 0.15])
    d /= np.linalg.norm(d)
    tau = optical_depth(vol, 2.0, o, d, 0.0, 5.0)
    assert 0.3 < tau < 4, "the ray should cross the volume"
    check(core, scene([vol], majorant_cell=2), o, d, 0.0, 5.0, np.exp(-tau), estimator)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_chromatic_channels(core, estimator):
    # Non-grey Color and Absorption Color: every channel has its own sigma_t.
    mat = {"density": 2.0, "color": (0.9, 0.4, 0.1), "absorption_color": (0.1, 0.6, 0.9)}
    sig = core.native.principled_coefficients(2.0, mat["color"], mat["absorption_color"])["sigma_t"]
    assert len(set(np.round(sig, 6))) == 3
    n, voxel = 10, 0.1
    vol = grid_volume(np.ones((n, 6, 6), np.float32), voxel=voxel, material=mat)
    for ch in range(3):
        check(core, scene([vol]), (-5, 0, 0), (1, 0, 0), 0.0, 10.0, np.exp(-sig[ch] * n * voxel), estimator,
              channel=ch, seed=10 + ch)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_overlapping_volumes_add(core, estimator):
    a = grid_volume(np.ones((10, 6, 6), np.float32), voxel=0.1, material={"density": 1.0, "color": (1, 1, 1)})
    b = grid_volume(np.ones((6, 6, 6), np.float32), voxel=0.1, center=(0.3, 0, 0),
                    material={"density": 2.5, "color": (1, 1, 1)}, name="b")
    tau = 1.0 * 10 * 0.1 + 2.5 * 6 * 0.1
    check(core, scene([a, b]), (-5, 0, 0), (1, 0, 0), 0.0, 10.0, np.exp(-tau), estimator)


def test_free_path_distribution(core):
    # Delta tracking's free path: P(t < s) = 1 - exp(-tau(s)) at several depths.
    n, voxel, sigma = 30, 0.1, 0.8
    vol = grid_volume(np.ones((n, 6, 6), np.float32), voxel=voxel, material={"density": sigma, "color": (1, 1, 1)})
    t = core.native.estimate(scene([vol]), (-5, 0, 0), (1, 0, 0), 0.0, 10.0, "free-path", 0, N, 4)
    entry = 5.0 - 0.5 * (n - 1) * voxel - voxel  # where the border ramp starts
    for s in (0.5, 1.5, 2.5):
        # tau over the first ramp (voxel/2 * sigma) then constant
        tau = sigma * (0.5 * voxel + (s - voxel))
        p = 1 - np.exp(-tau)
        frac = float(np.mean(t < entry + s))
        se = np.sqrt(p * (1 - p) / len(t))
        assert abs(frac - p) <= 4 * se, (s, frac, p)
