"""Thinning by finer majorant cells (issue 10: Majorants::fine, `majorant_thinning`): the
tracker walks the coarser cells and keeps each tentative collision with the finer bounds'
share at its point, and, with a control, takes the finer control's collisions without a
lookup. Every free-path sampler and transmittance estimator must stay exact (closed forms
by quadrature, within 4 standard errors), and the lookups must fall (a count)."""
import numpy as np
import pytest
from scenes import CHROMATIC, GREY, _quadrature_medium, grid_volume, scene, smooth_random
from test_free_paths import METHODS, check_medium
from test_transmittance import check_mean, sigma_t

N = 20000


def cloud(material):
    """A cloud-like grid (large and small values side by side), and a ray through it."""
    dens = 2.0 * smooth_random((40, 36, 32), seed=7)
    vol = grid_volume(dens, voxel=0.05, material=material)
    return _quadrature_medium("cloud", vol, (-1.2, -0.9, -0.75), (1.0, 0.75, 0.6), 2.8)


def volumes(core, med, **settings):
    return core.Session(scene([med.volume], **settings)).plan["volumes"]


ON = {"majorant_thinning": True}  # (off by default: see README, "Majorants and controls")


@pytest.mark.parametrize("method", ["delta", "decomposition", "auto"])
def test_the_switch_thins_the_cloud_and_is_off_by_default(core, method):
    med = cloud(GREY)
    on = volumes(core, med, method=method, **ON)
    assert all("thinned by" in v for v in on), on
    for off in (volumes(core, med, method=method, majorant_thinning=False), volumes(core, med, method=method)):
        assert not any("thinned by" in v for v in off), off


@pytest.mark.parametrize("method, extra", METHODS, ids=[m + "".join(f"-{v}" for v in e.values()) for m, e in METHODS])
def test_free_paths_stay_exact(core, method, extra):
    for k, material in enumerate([CHROMATIC, GREY]):
        check_medium(core, cloud(material), material, method, dict(extra, **ON), seed=300 + k)


@pytest.mark.parametrize("method", ["delta", "decomposition"])
def test_free_paths_read_the_grid_less(core, method):
    med = cloud(GREY)
    look = {}
    for thin in (True, False):
        sc = scene([med.volume], method=method, majorant_thinning=thin)
        r = core.native.sample_free_paths(sc, med.origin, med.direction, 0.0, med.length, N, 5)
        look[thin] = r["stats"]["lookups"]
    assert look[True] < 0.9 * look[False], look


@pytest.mark.parametrize("estimator", ["ratio", "track-length", "residual-ratio"])
def test_transmittance_stays_exact_and_reads_the_grid_less(core, estimator):
    med = cloud(CHROMATIC)
    exact = np.exp(-sigma_t(core, CHROMATIC) * med.tau1(med.length))
    assert np.all((exact > 0.02) & (exact < 0.98)), exact
    look = {}
    for thin in (True, False):
        sc = scene([med.volume], majorant_thinning=thin)
        v, st = core.native.estimate(sc, med.origin, med.direction, 0.0, med.length, estimator, -1, N, 9,
                                     with_stats=True)
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"{estimator}, thinning {thin}, ch{ch}")
        look[thin] = st["lookups"]
    assert look[True] < look[False], look
