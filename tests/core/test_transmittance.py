"""Every transmittance estimator (track-length, ratio, residual ratio), per
channel and tracking one channel or all, against closed forms and fine
quadrature: estimates within 4 standard errors of the exact value."""
import numpy as np
import pytest
from scenes import CHROMATIC, GREY, _quadrature_medium, grid_volume, homogeneous, layers, ramp, scene, vdb_grid

N = 30000
ESTIMATORS = ["ratio", "track-length", "residual-ratio", "unbiased-ray-marching", "telescoping"]


def sigma_t(core, material):
    return np.array(core.native.principled_coefficients(material["density"], material["color"],
                                                        material["absorption_color"])["sigma_t"])


def check_mean(values, expected, what):
    mean = float(np.mean(values))
    se = float(np.std(values, ddof=1)) / np.sqrt(len(values))
    assert abs(mean - expected) <= 4 * se + 1e-7, f"{what}: {mean:.5f} vs exact {expected:.5f} (se {se:.2e})"


def media(core, tmp_path, material):
    return [homogeneous(material), layers(material), ramp(material), vdb_grid(core, tmp_path, material)]


@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("depth", [1, 12])
def test_estimators_per_channel(core, tmp_path, estimator, depth):
    sig = sigma_t(core, CHROMATIC)
    assert len(set(np.round(sig, 6))) == 3, "the medium must really be chromatic"
    for k, med in enumerate(media(core, tmp_path, CHROMATIC)):
        sc = scene([med.volume], octree_depth=depth)
        exact = np.exp(-sig * med.tau1(med.length))
        assert np.all((exact > 0.02) & (exact < 0.98)), (med.name, exact)
        # All channels in one estimate (spectral paths) ...
        v = core.native.estimate(sc, med.origin, med.direction, 0.0, med.length, estimator, -1, N, 7 + k)
        assert np.isfinite(v).all()
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"{med.name} {estimator} all-channel ch{ch}")
        # ... and one channel at a time (one-channel-per-path methods).
        for ch in range(3):
            v = core.native.estimate(sc, med.origin, med.direction, 0.0, med.length, estimator, ch, N, 20 + ch)
            check_mean(v[:, ch], exact[ch], f"{med.name} {estimator} channel {ch}")


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_grey_and_partial_segments(core, estimator):
    # Grey medium, ray segment that starts and ends inside the medium.
    med = layers(GREY)
    sig = sigma_t(core, GREY)[0]
    t0, t1 = 4.3, 6.1
    exact = np.exp(-sig * (med.tau1(t1) - med.tau1(t0)))
    v = core.native.estimate(scene([med.volume]), med.origin, med.direction, t0, t1, estimator, 0, N, 3)
    check_mean(v[:, 0], exact, f"grey {estimator}")


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_overlapping_volumes_add(core, estimator):
    a = grid_volume(np.ones((10, 6, 6), np.float32), voxel=0.1, material={"density": 1.0, "color": (1, 1, 1)})
    b = grid_volume(np.ones((6, 6, 6), np.float32), voxel=0.1, center=(0.3, 0, 0),
                    material={"density": 2.5, "color": (0.2, 0.5, 1.0)}, name="b")
    sig_b = sigma_t(core, {"density": 2.5, "color": (0.2, 0.5, 1.0), "absorption_color": (0, 0, 0)})
    for ch in range(3):
        exact = np.exp(-(1.0 * 1.0 + sig_b[ch] * 0.6))
        v = core.native.estimate(scene([a, b]), (-5, 0, 0), (1, 0, 0), 0.0, 10.0, estimator, -1, N, 11)
        check_mean(v[:, ch], exact, f"overlap {estimator} ch{ch}")


def test_residual_ratio_uses_the_control(core):
    # A medium with a large minimum density: the control covers most of the
    # majorant, so residual ratio tracking needs fewer lookups and has less
    # variance than ratio tracking, and both stay unbiased.
    rng = np.random.default_rng(9)
    dens = (1.0 + 0.3 * rng.random((64, 64, 64))).astype(np.float32)
    vol = grid_volume(dens, voxel=0.02, material={"density": 20.0, "color": (1, 1, 1)})
    med = _quadrature_medium("offset", vol, (-0.3, -0.05, -0.02), (1.0, 0.2, 0.1), 0.12)  # inside
    exact = np.exp(-20.0 * med.tau1(med.length))
    assert 0.02 < exact < 0.5
    out = {}
    for est in ("ratio", "residual-ratio"):
        # A fine hierarchy (cheap node visits) so that interior nodes have a control.
        v, st = core.native.estimate(scene([vol], octree_visit_cost=0.25), med.origin, med.direction, 0,
                                     med.length, est, 0, N, 2, with_stats=True)
        check_mean(v[:, 0], exact, est)
        out[est] = (v[:, 0].std(), st["lookups"])
    assert out["residual-ratio"][1] < 0.5 * out["ratio"][1], out
    assert out["residual-ratio"][0] < 0.5 * out["ratio"][0], out


def test_residual_ratio_stops_in_a_dense_core(core):
    # Through a dense medium whose control covers the majorant, the closed form makes the
    # estimate negligible long before the far side: roulette must end the ray there (a ray
    # that walked on would visit every cell to the far side for a weight of e^-25).
    # Moderate depths stay unbiased (the tests above; roulette is on there too).
    # A constant core (a mesh-derived fog): its cells are exact, so no residual collision
    # (and no roulette at one) interrupts the closed form there.
    dens = np.ones((64, 64, 64), np.float32)
    n, visits, structure = 4000, {}, {}
    for name, density in (("thin", 0.5), ("dense", 20.0)):
        vol = grid_volume(dens, voxel=0.02, material={"density": density, "color": (1, 1, 1)})
        sc = scene([vol], method="decomposition", octree_depth=6, octree_visit_cost=0.01)
        v, st = core.native.estimate(sc, (-2.0, 0.013, -0.007), (1.0, 0.0, 0.0), 0.0, 4.0, "residual-ratio", 0, n,
                                     5, with_stats=True)
        assert np.isfinite(v).all() and np.all(v >= 0)
        visits[name] = st["node_visits"] / n
        structure[name] = core.native.majorant_cells(sc)
    # The same cells for both (the comparison is of how far the rays walk) ...
    assert np.array_equal(structure["thin"][:, :6], structure["dense"][:, :6])
    # ... which the thin medium's rays cross whole (T = e^-0.64, no roulette), and the
    # dense one's leave early: the control alone reaches 2.3 (T = 0.1) a tenth of the way in.
    assert visits["thin"] >= 3, visits
    assert visits["dense"] < 0.5 * visits["thin"], visits


@pytest.mark.parametrize("estimator", ["unbiased-ray-marching", "telescoping"])
def test_ray_marching_estimators_are_exact_in_a_constant_medium(core, estimator):
    # Inside a constant medium every cell is its own control: the estimate is exact, with no
    # lookups.
    vol = grid_volume(np.ones((40, 40, 40), np.float32), voxel=0.05, material={"density": 3.0, "color": (1, 1, 1)})
    v, st = core.native.estimate(scene([vol], method="decomposition"), (-0.6, 0.01, 0.02), (1, 0, 0), 0.3, 1.1,
                                 estimator, 0, 2000, 4, with_stats=True)
    assert np.all(v[:, 0] == v[0, 0]) and st["lookups"] == 0
    assert abs(v[0, 0] - np.exp(-3.0 * 0.8)) < 1e-5 * np.exp(-3.0 * 0.8)


def test_unbiased_ray_marching_variance(core, tmp_path):
    # On varying media its combs make far less variance than ratio tracking (means are
    # checked against the closed forms above).
    for med in (layers(GREY), vdb_grid(core, tmp_path, GREY)):
        sd = {est: core.native.estimate(scene([med.volume]), med.origin, med.direction, 0.0, med.length, est, 0,
                                        N, 3)[:, 0].std() for est in ("ratio", "unbiased-ray-marching")}
        assert sd["unbiased-ray-marching"] < 0.25 * sd["ratio"], (med.name, sd)


def test_telescoping_ray_marching_variance(core, tmp_path):
    # On a varying medium less variance than ratio tracking, for a few more lookups (about
    # 1.1 per unit of the residual majorant's optical depth; means: the closed forms above).
    med = vdb_grid(core, tmp_path, GREY)
    out = {}
    for est in ("ratio", "telescoping"):
        v, st = core.native.estimate(scene([med.volume]), med.origin, med.direction, 0.0, med.length, est, 0, N, 3,
                                     with_stats=True)
        out[est] = (v[:, 0].std(), st["lookups"] / N)
    assert out["telescoping"][0] < 0.7 * out["ratio"][0], out
    assert out["telescoping"][1] < 2 * out["ratio"][1], out


def test_ray_marching_bias_shrinks_with_step(core, tmp_path):
    med = vdb_grid(core, tmp_path, GREY)
    sig = sigma_t(core, GREY)[0]
    exact = np.exp(-sig * med.tau1(med.length))
    errors, ses = [], []
    for step in (8.0, 4.0, 2.0, 1.0, 0.5):
        sc = scene([med.volume], step=step, method="ray-marching")
        v = core.native.estimate(sc, med.origin, med.direction, 0.0, med.length, "ray-marching", 0, 20000, 5)[:, 0]
        errors.append(abs(v.mean() - exact))
        ses.append(v.std(ddof=1) / np.sqrt(len(v)))
    assert errors[0] > 4 * ses[0], f"coarse ray marching should be visibly biased: {errors[0]} vs se {ses[0]}"
    assert errors[0] > errors[2] > errors[4] or errors[4] < 4 * ses[4], errors
    assert errors[-1] < errors[0] / 4, errors
