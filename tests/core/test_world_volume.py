"""The world volume (the World's Volume output): a homogeneous medium filling all space.
Free paths and transmittance against the closed forms (within 4 standard errors), its sum
with a mesh domain, rays to infinity, the suns and the background it hides (as in Cycles),
camera rays past the clip end, and the schema."""
import numpy as np
import pytest
from scenes import CHROMATIC, GREY, Medium, camera_looking_along_y, scene
from test_free_paths import METHODS, check_medium
from test_mesh_domains import box_mesh, check_mean
from test_transmittance import ESTIMATORS, sigma_t

N = 20000
HAZE = {"type": "principled", "density": 0.3, "color": (0.9, 0.5, 0.2), "absorption_color": (0.1, 0.4, 0.8)}


def with_world(desc, volume=(HAZE,), color=(0.3, 0.4, 0.6)):
    desc["world"] = {"color": color, "volume": [dict(c) for c in volume]}
    return desc


def world_medium(length=6.0):
    # Density 1 everywhere: the optical depth to s is sigma s. The volume list is empty; the
    # scene's world carries the medium (check_medium builds scene([med.volume]): see below).
    return Medium("world", None, (0.2, -0.1, 0.3), (0.3, 1.0, -0.2), length, lambda s: np.asarray(s, float))


@pytest.mark.parametrize("method, extra", METHODS, ids=[m + "".join(f"-{v}" for v in e.values()) for m, e in METHODS])
def test_free_paths(core, method, extra, monkeypatch):
    import test_free_paths as tfp
    monkeypatch.setattr(tfp, "scene", lambda vols, **kw: with_world(scene([], **kw)))
    mat = {k: HAZE[k] for k in ("density", "color", "absorption_color")}
    r = check_medium(core, world_medium(), mat, method, extra, seed=500)
    assert r["stats"]["lookups"] == 0, r["stats"]


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_transmittance_and_rays_to_infinity(core, estimator):
    mat = {k: HAZE[k] for k in ("density", "color", "absorption_color")}
    sig = sigma_t(core, mat)
    desc = with_world(scene([]))
    o, d = (0.2, -0.1, 0.3), np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    v, st = core.native.estimate(desc, o, d, 0.5, 4.0, estimator, -1, N, 61, with_stats=True)
    for ch in range(3):
        check_mean(v[:, ch], np.exp(-sig[ch] * 3.5), f"world {estimator} ch{ch}")
    assert st["lookups"] == 0, st
    # To infinity nothing passes (every channel has extinction).
    v = core.native.estimate(desc, o, d, 0.0, float("inf"), estimator, -1, 1000, 62)
    assert np.all(v == 0.0), v.max()


def test_adds_to_a_mesh_domain(core):
    sig_w = sigma_t(core, {k: HAZE[k] for k in ("density", "color", "absorption_color")})
    sig_m = sigma_t(core, GREY)
    v, t = box_mesh((-1, -1, -1), (1, 1, 1))
    desc = with_world(scene([{"name": "box", "mesh": {"vertices": v, "triangles": t}, "material": GREY}]))
    for est in ESTIMATORS:
        r = core.native.estimate(desc, (-3.0, 0.1, 0.2), (1, 0, 0), 0.0, 5.0, est, -1, N, 63)
        for ch in range(3):
            check_mean(r[:, ch], np.exp(-sig_w[ch] * 5.0 - sig_m[ch] * 2.0), f"world + box {est} ch{ch}")


def test_hides_the_sun_and_the_background(core):
    # As in Cycles: the sun's light and the background cross an infinite medium.
    desc = with_world(scene([], suns=[{"to_light": (0.2, -0.4, 0.9), "irradiance": (5, 5, 5)}], spp=8))
    img, s = core.render(desc)
    assert np.all(img[..., :3] == 0.0), img[..., :3].max()
    assert not s.warnings and s.stats()["scatter_events"] > 0
    # A local light does light it.
    desc["lights"] = [{"type": "POINT", "position": (0.0, 0.0, 0.0), "power": (50, 50, 50), "radius": 0.1}]
    img, _ = core.render(desc)
    assert np.isfinite(img).all() and img[..., :3].mean() > 1e-3


def test_seen_past_the_clip_end(core):
    # Camera rays are tracked through the world volume to infinity (Cycles' background rays),
    # while volume objects end at the clip end: clip_end 0.5 renders the haze as 1000 does.
    light = [{"type": "POINT", "position": (0.0, 0.0, 0.0), "power": (80, 80, 80), "radius": 0.2}]
    grey = [dict(HAZE, color=(0.8, 0.8, 0.8), absorption_color=(0, 0, 0), density=0.2)]
    means, variances = {}, {}
    for clip in (0.5, 1000.0):
        cam = camera_looking_along_y(distance=3.0, ortho=False)
        cam["frame"] = [(0.4, 0.4, -1), (0.4, -0.4, -1), (-0.4, -0.4, -1), (-0.4, 0.4, -1)]
        cam["clip_end"] = clip
        imgs = []
        for seed in (1, 2):
            desc = with_world(scene([], camera=cam, res=(16, 16), spp=64, seed=seed), grey)
            desc["lights"] = light
            imgs.append(core.render(desc)[0][..., 0])
        a, b = imgs
        means[clip] = float(((a + b) / 2).mean())
        variances[clip] = float(((a - b) ** 2 / 4).sum()) / a.size ** 2  # of the image mean
    se = np.sqrt(variances[0.5] + variances[1000.0])
    assert means[1000.0] > 0.01
    assert abs(means[0.5] - means[1000.0]) <= 4 * se, (means, se)


def test_schema(core):
    desc = with_world(scene([]), [dict(HAZE, grid="density")])
    with pytest.raises(RuntimeError, match="world volume has no grids"):
        core.Session(desc)
    desc = with_world(scene([]), [HAZE, {"type": "emission", "strength": 2.0}])
    assert any("emission is not rendered" in w for w in core.Session(desc).warnings)
