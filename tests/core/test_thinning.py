"""Thinning by finer majorant cells (issue 10: Majorants::fine, `majorant_thinning`, on by
default): a free path walks the coarser cells and keeps each tentative collision with the
finer bounds' share at its point, and, with a control, takes the finer control's collisions
without a lookup. Of the transmittance estimators only residual ratio tracking thins (a
tighter majorant raises a ratio-tracked estimate's variance; a control keeps the residual
small), reading no grid where the finer cell holds one value. Every free-path sampler and
transmittance estimator must stay exact (closed forms by quadrature, within 4 standard
errors), and the lookups must fall (a count)."""
import re

import numpy as np
import pytest
from scenes import CHROMATIC, GREY, _quadrature_medium, grid_volume, scene, smooth_random
from test_free_paths import METHODS, check_medium
from test_transmittance import check_mean, sigma_t

N = 20000


def cloud(material):
    """A thin cloud-like grid (large and small values side by side) around a box of constant
    density (exact finer cells), and a ray through both."""
    dens = np.maximum(smooth_random((40, 36, 32), seed=7) - 0.5, 0)
    dens[8:30, 8:26, 6:24] = np.maximum(dens[8:30, 8:26, 6:24], 0.6)
    vol = grid_volume(dens.astype(np.float32), voxel=0.05, material=material)
    return _quadrature_medium("cloud", vol, (-1.2, -0.9, -0.75), (1.0, 0.75, 0.6), 2.8)


def volumes(core, med, **settings):
    return core.Session(scene([med.volume], **settings)).plan["volumes"]


ON = {"majorant_thinning": True}


@pytest.mark.parametrize("method", ["delta", "decomposition", "auto"])
@pytest.mark.parametrize("material", [GREY, CHROMATIC], ids=["grey", "chromatic"])
def test_thinning_is_on_by_default_and_keeps_the_walked_cells(core, method, material):
    med = cloud(material)
    on, default = volumes(core, med, method=method, **ON), volumes(core, med, method=method)
    off = volumes(core, med, method=method, majorant_thinning=False)
    assert all("thinned by" in v for v in on) and default == on, (on, default)
    assert not any("thinned by" in v for v in off), off
    # The finer cells are added to the cells chosen without thinning (shadow rays walk those).
    # (auto tunes for whichever of delta and decomposition costs less, thinning counted: its
    # choice, and so its cells, may change.)
    if method != "auto":
        cells = [re.search(r"\d+ cells of \d+\^3 voxels", v).group(0) for v in on]
        assert cells == [re.search(r"\d+ cells of \d+\^3 voxels", v).group(0) for v in off], (on, off)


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
    assert look[True] < look[False], look


def transmittance(core, med, estimator, thin, method="auto"):
    sc = scene([med.volume], method=method, majorant_thinning=thin)
    return core.native.estimate(sc, med.origin, med.direction, 0.0, med.length, estimator, -1, N, 9, with_stats=True)


@pytest.mark.parametrize("estimator", ["ratio", "track-length"])
def test_transmittance_does_not_thin(core, estimator):
    """Ratio tracking and the track-length estimator meet the walked cells' tentative
    collisions, thinning on or off: the same estimates, sample for sample, and lookups."""
    med = cloud(CHROMATIC)
    assert all("thinned by" in v for v in volumes(core, med, **ON))
    exact = np.exp(-sigma_t(core, CHROMATIC) * med.tau1(med.length))
    assert np.all((exact > 0.02) & (exact < 0.98)), exact
    (v_on, st_on), (v_off, st_off) = transmittance(core, med, estimator, True), transmittance(core, med, estimator, False)
    for ch in range(3):
        check_mean(v_on[:, ch], exact[ch], f"{estimator}, thinning, ch{ch}")
    assert np.array_equal(v_on, v_off) and st_on["lookups"] == st_off["lookups"], (st_on["lookups"], st_off["lookups"])


@pytest.mark.parametrize("method", ["decomposition", "spectral-decomposition"])
def test_residual_ratio_tracking_stays_exact_and_reads_less(core, method):
    """A walked cell with no control, thinned by finer cells some of which are exact (the box)."""
    med = cloud(CHROMATIC)
    assert all("thinned by" in v for v in volumes(core, med, method=method, **ON))
    exact = np.exp(-sigma_t(core, CHROMATIC) * med.tau1(med.length))
    look = {}
    for thin in (True, False):
        v, st = transmittance(core, med, "residual-ratio", thin, method)
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"residual ratio, thinning {thin}, ch{ch}")
        look[thin] = st["lookups"]
    assert look[True] < look[False], look


def cumulus_core(material, origin, direction, length):
    """The shipped cloud's grid and density (walked in 4^3 cells with controls, thinned by
    2^3), and a short segment through its dense core."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "blender_scenes"))
    import make_scenes
    dens = make_scenes.cumulus((120, 90, 80), 7, make_scenes.CLOUD_BLOBS).astype(np.float32)
    vol = grid_volume(dens, voxel=0.025, material=dict(material, density=18.0))
    return _quadrature_medium("cumulus", vol, origin, direction, length)


@pytest.mark.parametrize("origin, direction, length", [((0.0, 0.0, 0.0), (1, 0.3, 0.2), 0.15),
                                                       ((0.2, 0.1, 0.0), (0.3, 1, 0.2), 0.2)])
def test_residual_ratio_tracking_thins_where_a_control_is(core, origin, direction, length):
    """Walked cells with controls: residual ratio tracking thinned by the finer bounds gives
    the transmittance it gives without thinning (4 standard errors of the difference of two
    independent estimates, so no quadrature enters), with fewer lookups."""
    med = cumulus_core(CHROMATIC, origin, direction, length)
    plan = volumes(core, med, method="decomposition")
    assert all("cells of 4^3 voxels, thinned by" in v for v in plan), plan
    est, look = {}, {}
    for thin in (True, False):
        v, st = transmittance(core, med, "residual-ratio", thin, "decomposition")
        est[thin], look[thin] = v, st["lookups"]
    for ch in range(3):
        a, b = est[True][:, ch], est[False][:, ch]
        se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
        assert 0.02 < b.mean() < 0.98 and abs(a.mean() - b.mean()) <= 4 * se, (ch, a.mean(), b.mean(), se)
    assert look[True] < look[False], look
