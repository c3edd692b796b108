"""Reservoir scatter sampling (settings.scatter = "reservoir"): each segment's scatter vertex
chosen from its ratio-tracked tentative collisions. Unbiased against closed forms and
against free-path sampling; lower per-sample variance in thin media, where most free
paths pass through without scattering."""
import numpy as np
import pytest
from scenes import assert_same_means, blob, camera_looking_along_y, grid_volume, scene, seed_means


def test_furnace_albedo_one(core):
    # Albedo 1 in a unit white world: every pixel's expectation is exactly 1.
    vol = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (1, 1, 1), "anisotropy": 0.4})
    img, s = core.render(scene([vol], res=(32, 32), world=(1, 1, 1), spp=8, max_bounces=100000, scatter="reservoir",
                               camera=camera_looking_along_y(half=1.0)))
    assert s.plan["scatter"] == "reservoir"
    px = img[..., 0].ravel()
    assert s.stats()["scatter_events"] > 10 * px.size
    se = px.std(ddof=1) / np.sqrt(px.size)
    assert abs(px.mean() - 1.0) <= 4 * se, (px.mean(), se)
    # The same furnace with albedo < 1 comes out darker: the test can fail.
    dark = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (0.7, 0.7, 0.7)})
    img, _ = core.render(scene([dark], res=(32, 32), world=(1, 1, 1), spp=4, max_bounces=1000, scatter="reservoir",
                               camera=camera_looking_along_y(half=1.0)))
    assert img[..., 0].mean() < 0.97


@pytest.mark.parametrize("method", ["delta", "spectral"])
def test_emitting_absorbing_box_closed_form(core, method):
    # Radiance through a homogeneous absorbing, emitting slab: E (1 - exp(-sigma L)) / sigma.
    from test_emission import box, centre_mean
    sigma = np.array([4.0, 1.0, 0.25])
    E = np.array([2.0, 1.0, 0.5])
    shader = [{"type": "absorption", "color": tuple(1.0 - sigma / 4.0), "density": 4.0},
              {"type": "emission", "color": tuple(E / 2.0), "strength": 2.0}]
    sc = scene([box(10, 0.1, shader)], res=(12, 12), spp=64, method=method, max_bounces=0, scatter="reservoir",
               camera=camera_looking_along_y(half=0.4))
    img, s = core.render(sc)
    mean, se = centre_mean(img)
    expect = E * (1 - np.exp(-sigma * 1.0)) / sigma
    assert np.all(np.abs(mean - expect) <= 4 * se + 1e-6), (mean, expect, se)


def lit(material, **settings):
    vol = grid_volume(blob(), voxel=0.08, material=material)
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.1}
    light = {"type": "POINT", "position": (0.2, -0.9, 0.3), "power": (40.0, 30.0, 20.0), "radius": 0.05}
    desc = scene([vol], res=(20, 20), world=(0.2, 0.25, 0.3), suns=[sun], max_bounces=3,
                 camera=camera_looking_along_y(half=1.0), **settings)
    desc["lights"] = [light]
    return desc


@pytest.mark.parametrize("material, method", [
    ({"density": 6.0, "color": (0.9, 0.9, 0.9), "anisotropy": 0.5}, "delta"),
    ({"density": 8.0, "color": (0.9, 0.5, 0.3), "absorption_color": (0.2, 0.4, 0.8)}, "delta"),  # a channel per path
    ({"density": 8.0, "color": (0.9, 0.5, 0.3), "absorption_color": (0.2, 0.4, 0.8)}, "spectral"),  # all at once
])
def test_agrees_with_free_path_sampling(core, material, method):
    # Sun, point light and world, chromatic or not: per pixel, the two estimators' means over
    # 6 seeds agree; the mean difference over pixels is within 4 standard errors per channel.
    means = {scatter: seed_means(core, lambda k: lit(material, spp=32, seed=k, method=method, scatter=scatter))
             for scatter in ("free-path", "reservoir")}
    assert_same_means(means["reservoir"], means["free-path"])
    assert means["reservoir"].mean() > 0.01


def test_overlapping_volumes_keep_their_phase_functions(core):
    # Two overlapping volumes with opposite anisotropy: each tentative collision offers one
    # candidate per volume, so each scatters with its own phase function, as free paths do.
    a = grid_volume(blob(), voxel=0.08, material={"density": 5.0, "color": (1, 1, 1), "anisotropy": 0.8}, name="a")
    b = grid_volume(blob(), voxel=0.08, center=(0.3, 0, 0), material={"density": 5.0, "color": (1, 1, 1),
                                                                          "anisotropy": -0.8}, name="b")
    sun = {"to_light": (0.0, 1.0, 0.2), "irradiance": (3.0, 3.0, 3.0), "angle": 0.05}  # behind the volumes
    means = {scatter: seed_means(core, lambda k: scene([a, b], res=(16, 16), suns=[sun], spp=32, seed=k, max_bounces=2,
                                                        scatter=scatter, camera=camera_looking_along_y(half=1.0)))
             for scatter in ("free-path", "reservoir")}
    assert_same_means(means["reservoir"], means["free-path"])  # grey: every channel alike
    assert means["reservoir"].mean() > 0.01


def test_thin_fog_has_lower_per_sample_variance(core):
    # A thin sun-lit fog (optical depth ~0.3 across): most free paths pass without a scatter
    # and see no direct light, while every reservoir segment samples it. At equal samples,
    # the reservoir's pixels vary less between seeds.
    fog = grid_volume(np.ones((20, 20, 20), np.float32), voxel=0.1, material={"density": 0.15, "color": (1, 1, 1)})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.05}
    var = {}
    for scatter in ("free-path", "reservoir"):
        imgs = np.stack([core.render(scene([fog], res=(12, 12), suns=[sun], spp=8, seed=k, max_bounces=2,
                                           scatter=scatter, camera=camera_looking_along_y(half=0.8)))[0][..., 0]
                         for k in range(8)])
        var[scatter] = float(imgs.var(0, ddof=1).mean())
    assert var["reservoir"] < 0.5 * var["free-path"], var


def test_auto_picks_the_reservoir_where_it_pays(core):
    # scatter "auto" (the default) uses the reservoir under method auto for emitters, chromatic
    # media, homogeneous media and optically thin media (lit by the sun or a local light); the
    # free path in dense grey media, and always under an explicitly chosen method.
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.1}
    point = {"type": "POINT", "position": (0.2, -0.3, 0.3), "power": (40.0, 30.0, 20.0), "radius": 0.05}

    def scatter(material, lights=(), **settings):
        desc = scene([grid_volume(blob(), voxel=0.08, material=material)], suns=[sun], **settings)
        desc["lights"] = list(lights)
        return core.Session(desc).plan["scatter"]

    grey = {"color": (0.9, 0.9, 0.9), "absorption_color": (0, 0, 0)}
    assert scatter(dict(grey, density=40.0)) == "free-path"        # dense, grey
    assert scatter(dict(grey, density=1.0)) == "reservoir"         # thin, grey, sun-lit
    assert scatter(dict(grey, density=1.0), [point]) == "reservoir"  # thin, a point light inside
    assert scatter(dict(grey, density=40.0), [point]) == "free-path"  # dense, a point light inside
    assert scatter(dict(grey, density=1.0), method="delta") == "free-path"
    assert scatter(dict(grey, density=1.0), scatter="free-path") == "free-path"
    assert scatter(dict(grey, density=40.0), scatter="reservoir") == "reservoir"
    assert scatter({"density": 40.0, "color": (0.9, 0.6, 0.3)}) == "reservoir"  # chromatic
    assert scatter(dict(grey, density=40.0, emission_strength=1.0)) == "reservoir"  # an emitter
