"""Spectral MIS (spectral_scheme 'mis', issue 11 item 4): what test_free_paths' closed forms
do not reach. Overlapping volumes of different colours (the channels' majorants are sums),
a channel without extinction (its technique never collides), the lookups it saves, whole
renders against history-aware spectral tracking, and the settings it refuses.

Monte Carlo checks within 4 standard errors of the estimate."""
import numpy as np
import pytest
from scenes import (CHROMATIC, assert_same_means, camera_looking_along_y, homogeneous, layers, scene, seed_means,
                    vdb_grid)

from test_free_paths import check, coefficients

N = 20000
BLUE = {"density": 1.2, "color": (0.2, 0.5, 0.9), "absorption_color": (0.9, 0.5, 0.1)}


def closed_forms(r, sig_t, sig_s, tau, what):
    ev, w = r["event"], r["weight"]
    assert np.isfinite(w).all()
    T = np.exp(-sig_t * tau)
    albedo = np.divide(sig_s, sig_t, out=np.zeros(3), where=sig_t > 0)
    for ch in range(3):
        check(w[:, ch] * (ev == 0), T[ch], f"{what}: escape ch{ch}")
        check(w[:, ch] * (ev == 2), albedo[ch] * (1 - T[ch]), f"{what}: scatter ch{ch}")
        check(w[:, ch] * (ev == 1), (1 - albedo[ch]) * (1 - T[ch]), f"{what}: absorb ch{ch}")


@pytest.mark.parametrize("shape", [homogeneous, layers])
def test_overlapping_volumes_of_different_colours(core, shape):
    # Two coincident volumes, one reddish and one bluish: each channel's majorant is the sum
    # of both volumes' bounds, and its order across channels differs from either volume's.
    a, b = shape(CHROMATIC), shape(BLUE)
    b.volume = dict(b.volume, name="blue")
    (ta, sa), (tb, sb) = coefficients(core, CHROMATIC), coefficients(core, BLUE)
    sc = scene([a.volume, b.volume], method="spectral-mis")
    r = core.native.sample_free_paths(sc, a.origin, a.direction, 0.0, a.length, N, 31)
    closed_forms(r, ta + tb, sa + sb, a.tau1(a.length), f"two colours on {a.name}")


def test_a_channel_without_extinction(core):
    # Volume Scatter with a zero blue colour: sigma_t,blue = 0. A free path with the blue
    # hero makes no tentative collision; blue still escapes with weight 1 in expectation.
    mat = {"density": 0.6, "color": (0.9, 0.5, 0.0), "absorption_color": (1, 1, 1)}
    sig_t, sig_s = coefficients(core, mat)
    assert sig_t[2] == 0 and sig_t[0] > 0
    for k, med in enumerate((homogeneous(mat), layers(mat))):
        r = core.native.sample_free_paths(scene([med.volume], method="spectral-mis"), med.origin, med.direction,
                                          0.0, med.length, N, 40 + k)
        closed_forms(r, sig_t, sig_s, med.tau1(med.length), f"zero blue on {med.name}")


def test_each_channel_tracks_with_its_own_majorant(core, tmp_path):
    # With all weights equal a free path is tracked at the mean of the channels' majorants,
    # history-aware tracking at their max: on CHROMATIC (sigma_t 0.78, 0.55, 0.23) the
    # expected ratio of tentative collisions is mean / max = 0.67 for paths that pass.
    # (Paths that collide stop earlier under either scheme; the bound 0.85 holds with room.)
    med = vdb_grid(core, tmp_path, CHROMATIC)
    looks = {}
    for scheme in ("history", "mis"):
        sc = scene([med.volume], method="spectral", spectral_scheme=scheme)
        r = core.native.sample_free_paths(sc, med.origin, med.direction, 0.0, med.length, N, 5)
        looks[scheme] = r["stats"]["lookups"]
    assert looks["mis"] < 0.85 * looks["history"], looks


def test_renders_agree_with_history_aware_spectral_tracking(core):
    # Multiple scattering in a chromatic layered medium under a sun: the two schemes
    # estimate the same image (per-pixel means over seeds, their mean difference within 4 se).
    med = layers({"density": 3.0, "color": (0.9, 0.6, 0.3), "absorption_color": (0.1, 0.3, 0.7)})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.1}
    cam = camera_looking_along_y(half=1.2)

    def desc(scheme):
        return lambda k: scene([med.volume], camera=cam, res=(12, 12), world=(0.2, 0.2, 0.2), suns=[sun], spp=8,
                               seed=100 + k, method="spectral", spectral_scheme=scheme, scatter="free-path")
    a, b = seed_means(core, desc("mis")), seed_means(core, desc("history"))
    assert a.mean() > 0.01, "the image must not be black"
    assert_same_means(a, b)


def test_settings(core):
    med = homogeneous(CHROMATIC)
    with pytest.raises(RuntimeError, match="spectral MIS .* not 'spectral-decomposition'"):
        core.Session(scene([med.volume], method="spectral-decomposition", spectral_scheme="mis"))
    # Auto with the MIS scheme on a chromatic scene: spectral tracking (MIS has no control) where
    # free paths give the scatter vertices; under the reservoir, spectral decomposition as without it.
    s = core.Session(scene([med.volume], method="auto", spectral_scheme="mis", scatter="free-path"))
    assert s.plan["method"] == "spectral" and s.plan["scheme"] == "mis" and s.plan["spectral"]
    s = core.Session(scene([med.volume], method="auto", spectral_scheme="mis"))
    assert s.plan["method"] == "spectral-decomposition" and s.plan["scheme"] == "mis"
