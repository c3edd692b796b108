"""The world: equirectangular environment maps (Cycles' mapping) and their importance sampling."""
import numpy as np
import pytest
from scenes import grid_volume, scene
from test_render import blob


def camera_along_x():
    """Orthographic camera at x = -5 looking along +x (camera -Z = world +X, camera Y = world Z)."""
    m = [[0, 0, 1, -5], [-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
    frame = [(0.01, 0.01, -1), (0.01, -0.01, -1), (-0.01, -0.01, -1), (-0.01, 0.01, -1)]
    return {"type": "ORTHO", "matrix": m, "frame": frame, "clip_start": 0.01, "clip_end": 100.0}


def test_mapping_matches_cycles_convention(core):
    # +X looks at u = 0.5, v = 0.5: the bilinear mean of the four texels around the map's centre.
    h, w = 4, 8
    env = np.zeros((h, w, 3), np.float32)
    env[..., 0] = np.arange(w)[None, :]
    env[..., 1] = np.arange(h)[:, None]
    sc = scene([], camera=camera_along_x(), res=(2, 2), spp=1)
    sc["world"] = {"environment": env, "strength": 2.0}
    img, _ = core.render(sc)
    np.testing.assert_allclose(img[0, 0, :3], [2 * 3.5, 2 * 1.5, 0.0], rtol=1e-4)


@pytest.mark.parametrize("bounces", [6, 0])
def test_constant_map_equals_constant_world(core, bounces):
    # Importance sampling a uniform map must give the constant world's expectation, where
    # paths go on from their vertices (the phase function's sample is the next ray) and at a
    # last vertex (0 bounces: single scattering; its phase sample is a shadow ray of its own).
    vol = grid_volume(blob(), voxel=0.08, material={"density": 10.0, "color": (0.9, 0.9, 0.9), "anisotropy": 0.5})
    base = dict(res=(24, 24), spp=32, max_bounces=bounces)
    a, _ = core.render(scene([vol], world=(0.4, 0.5, 0.6), **base))
    sc = scene([vol], **base)
    sc["world"] = {"environment": np.tile(np.array([0.4, 0.5, 0.6], np.float32), (16, 32, 1))}
    b, _ = core.render(sc)
    d = (a - b)[..., :3].reshape(-1, 3)
    se = d.std(0, ddof=1) / np.sqrt(len(d))
    assert np.all(np.abs(d.mean(0)) <= 4 * se + 1e-6), (d.mean(0), se)
    assert not np.array_equal(a, b)  # different estimators, same mean


def test_bright_spot_is_found_by_importance_sampling(core):
    # A small, bright patch in a dark map: importance sampling must lower the noise
    # well below what phase-function sampling of the same map would give.
    h, w = 64, 128
    env = np.full((h, w, 3), 0.01, np.float32)
    env[40:44, 60:64] = 400.0
    vol = grid_volume(blob(), voxel=0.08, material={"density": 6.0, "color": (0.8, 0.8, 0.8)})
    sc = scene([vol], res=(16, 16), spp=16, max_bounces=0)
    sc["world"] = {"environment": env}
    img, s = core.render(sc)
    assert np.isfinite(img).all() and s.stats()["nonfinite"] == 0
    inside = img[4:12, 4:12, 0].ravel()
    # Phase sampling alone would hit the patch (solid angle ~ 4e-3 sr) on ~0.03 % of samples:
    # most pixels would see nothing of it. With importance sampling nearly every pixel does
    # (a few paths leave the blob unscattered or are shadowed).
    assert (inside > 0.05).mean() > 0.6, inside


def map_integral(env):
    """The integral over the sphere of the map's luminance as lookups read it (bilinear with
    repeat, Cycles' mapping), by the midpoint rule on cells 8x finer than the pixels."""
    lum = np.maximum(env @ np.array([0.2126, 0.7152, 0.0722]), 0.0)
    h, w = lum.shape
    k = 8
    u = (np.arange(w * k) + 0.5) / (w * k)
    v = (np.arange(h * k) + 0.5) / (h * k)
    fx, fy = u * w - 0.5, v * h - 0.5
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - x0, fy - y0
    L = lambda yy, xx: lum[np.ix_(yy % h, xx % w)]  # noqa: E731
    f = (np.outer(1 - ty, 1 - tx) * L(y0, x0) + np.outer(1 - ty, tx) * L(y0, x0 + 1) +
         np.outer(ty, 1 - tx) * L(y0 + 1, x0) + np.outer(ty, tx) * L(y0 + 1, x0 + 1))
    sin_theta = np.sin(np.pi * (1.0 - v))
    return float((f * sin_theta[:, None]).sum() * 2 * np.pi ** 2 / (w * k * h * k))


@pytest.mark.parametrize("h, w, bound", [
    # Maps narrower than 1024 pixels: cells of a power-of-two fraction of a pixel, each inside
    # one bilinear patch, whose largest value is at most 4x its mean over the cell.
    (16, 32, 4.0),
    # A map 1024 wide: one cell per pixel, weighted by the filter's mean over it (1/8, 3/4,
    # 1/8 per axis); a diagonal neighbour of a bright pixel reads a quarter of it at their
    # shared corner and 1/64 of it on average: 16x.
    (512, 1024, 16.0),
])
def test_importance_follows_the_filtered_map(core, h, w, bound):
    # A bright pixel in a dark map. The bilinear filter spreads it into its neighbours; the
    # importance table must follow that spill, or samples landing there are weighted by the
    # neighbours' dark values (luminance / pdf thousands of times the map's integral). Bound:
    # the table's value against the filtered map within a cell, times the spread of sin(theta)
    # within a row (below 2: at the poles). And the estimate of the integral is unbiased.
    env = np.full((h, w, 3), 0.01, np.float32)
    env[h * 5 // 8, w * 5 // 8] = (500.0, 450.0, 400.0)
    sc = scene([])
    sc["world"] = {"environment": env}
    d, L, pdf = core.native.sample_environment(sc, n=200000, seed=3)
    assert np.all(pdf > 0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    ratio = (L @ np.array([0.2126, 0.7152, 0.0722])) / pdf
    total = map_integral(env)
    assert ratio.max() <= 2 * bound * total, (ratio.max() / total, bound)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert abs(ratio.mean() - total) <= 4 * se + 1e-4 * total, (ratio.mean(), total, se)
