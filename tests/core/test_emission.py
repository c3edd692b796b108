"""Volume emission (Cycles' semantics: emission does not scale with density) and the light passes."""
import numpy as np
import pytest
from scenes import camera_looking_along_y, grid_volume, scene

METHODS = ["delta", "decomposition", "spectral", "spectral-mis", "spectral-decomposition", "weighted-delta"]


def box(n=10, voxel=0.1, shader=(), **extra):
    """An n^3 box whose shader fills the voxels exactly (no grid named: the domain mask, unpadded)."""
    vol = grid_volume(np.ones((n, n, n), np.float32), voxel=voxel)
    vol.pop("material")
    vol.update(shader=list(shader), padding=0, **extra)
    return vol


def centre_mean(img, frac=0.5):
    h, w = img.shape[:2]
    a, b = int(h * (1 - frac) / 2), int(w * (1 - frac) / 2)
    px = img[a:h - a, b:w - b, :3].reshape(-1, 3)
    return px.mean(0), px.std(0, ddof=1) / np.sqrt(len(px))


@pytest.mark.parametrize("method", METHODS + ["ray-marching"])
def test_emitting_absorbing_box_closed_form(core, method):
    # Radiance through a homogeneous absorbing, emitting slab of length L:
    # E (1 - exp(-sigma L)) / sigma per channel (chromatic absorption).
    sigma = np.array([4.0, 1.0, 0.25])
    E = np.array([2.0, 1.0, 0.5])
    color = 1.0 - sigma / 4.0  # Volume Absorption: sigma_a = (1 - color) x density
    shader = [{"type": "absorption", "color": tuple(color), "density": 4.0},
              {"type": "emission", "color": tuple(E / 2.0), "strength": 2.0}]
    n, voxel = 10, 0.1
    L = n * voxel
    sc = scene([box(n, voxel, shader)], res=(12, 12), spp=64, method=method, max_bounces=0,
               camera=camera_looking_along_y(half=0.4))
    img, s = core.render(sc)
    mean, se = centre_mean(img)
    expect = E * (1 - np.exp(-sigma * L)) / sigma
    tol = 4 * se + (0.01 * expect if method == "ray-marching" else 1e-6)
    assert np.all(np.abs(mean - expect) <= tol), (mean, expect, se)
    assert s.emissive


def test_emission_without_density(core):
    # A pure emitter adds no extinction; it is still sampled where there is no medium.
    E = np.array([1.0, 0.5, 0.25])
    sc = scene([box(8, 0.1, [{"type": "emission", "color": tuple(E), "strength": 1.0}])], res=(8, 8), spp=32,
               camera=camera_looking_along_y(half=0.3))
    img, s = core.render(sc)
    mean, se = centre_mean(img)
    assert np.allclose(mean, E * 0.8, rtol=0, atol=4 * se.max() + 1e-6), (mean, se)
    # Tentative collisions sample it (a constant domain needs no lookups: its cells are exact).
    assert s.stats()["null_collisions"] > 0


def test_emission_scales_with_object_density_factor(core):
    a = box(8, 0.1, [{"type": "emission", "color": (1, 1, 1), "strength": 1.0}])
    b = dict(a, density_scale=0.5)
    cam = camera_looking_along_y(half=0.3)
    ia, _ = core.render(scene([a], res=(8, 8), spp=16, camera=cam))
    ib, _ = core.render(scene([b], res=(8, 8), spp=16, camera=cam))
    assert np.allclose(centre_mean(ib)[0], 0.5 * centre_mean(ia)[0], rtol=0.05)


def test_blackbody_temperature_grid_quadrature(core):
    # A temperature ramp along the ray, no extinction: the pixel is the integral
    # of the blackbody emission along it (emission is not scaled by density).
    # A steep ramp, so that interpolating temperatures instead would fail.
    n, voxel = 16, 0.1
    temp = np.repeat(np.linspace(0.2, 2.5, n)[None, :, None], n, axis=0).repeat(n, axis=2).astype(np.float32)
    vol = grid_volume(np.zeros((n, n, n), np.float32), voxel=voxel)
    vol["grids"] = {"temperature": temp}
    vol["material"] = {"density": 0.0, "blackbody_intensity": 1.0, "temperature": 1500.0,
                       "blackbody_tint": (1.0, 0.9, 0.8), "temperature_grid": "temperature"}
    sc = scene([vol], res=(8, 8), spp=64, camera=camera_looking_along_y(half=0.3))
    img, _ = core.render(sc)
    mean, se = centre_mean(img)
    # Reference: as Cycles' one-tap lookups in expectation, the emission of the voxels
    # (not of the interpolated temperature) interpolated linearly along y, zero outside.
    centres = (np.arange(n) - 0.5 * (n - 1)) * voxel
    knots = np.r_[centres[0] - voxel, centres, centres[-1] + voxel]
    em_vox = np.array([core.native.blackbody_emission(1500.0 * t, 1.0, (1.0, 0.9, 0.8)) if t > 0 else (0, 0, 0)
                       for t in np.r_[0, temp[0, :, 0], 0]])
    ys = np.linspace(knots[0], knots[-1], 20001)
    em = np.stack([np.interp(ys, knots, em_vox[:, k]) for k in range(3)], axis=1)
    expect = np.trapz(em, ys, axis=0)
    assert np.all(np.abs(mean - expect) <= 4 * se + 1e-4 * np.abs(expect)), (mean, expect, se)


def test_emitter_collisions_follow_the_emission(core):
    # An emitter's collision rate in a cell is its rate scaled by the emission there against
    # the grid's peak (a tighter emission majorant per cell): a cool half, emitting about 1 %
    # of the hot half, takes about 1 % of the hot half's tentative collisions. (The image stays
    # the integral: the quadrature test above has cells of every share.)
    n, voxel = 16, 0.1
    def render(cool):
        temp = np.full((n, n, n), 2.0, np.float32)
        temp[:, : n // 2] = cool
        vol = grid_volume(np.zeros((n, n, n), np.float32), voxel=voxel)
        vol["grids"] = {"temperature": temp}
        vol["material"] = {"density": 0.0, "blackbody_intensity": 1.0, "temperature": 1500.0,
                           "temperature_grid": "temperature"}
        _, s = core.render(scene([vol], res=(8, 8), spp=32, camera=camera_looking_along_y(half=0.5)))
        return s.stats()["null_collisions"]
    hot, mixed = render(2.0), render(0.6)
    e = lambda t: max(abs(c) for c in core.native.blackbody_emission(1500.0 * t, 1.0, (1.0, 1.0, 1.0)))
    share = e(0.6) / e(2.0)
    assert share < 0.05
    # Half the ray at the full rate, half at `share` of it; cells on the boundary hold both.
    assert hot > 10000 and mixed < (0.5 + share + 2.0 / n) * hot, (hot, mixed, share)


def test_blackbody_matches_stefan_boltzmann_scaling(core):
    bb = core.native.blackbody_emission
    a, b = np.array(bb(2000.0)), np.array(bb(4000.0))
    lum = lambda c: 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
    # The colour fit is normalised to roughly unit luminance, so brightness follows T^4.
    assert 10 < lum(b) / lum(a) < 22
    assert np.all(np.array(bb(1000.0, 0.0)) < 1e-12)  # intensity 0: no T^4 term


def test_passes_add_up_to_combined(core):
    # Black world: Combined = Volume Direct + Volume Indirect + Emission, sample by sample.
    shader = [{"type": "scatter", "color": (0.8, 0.8, 0.8), "density": 6.0, "anisotropy": 0.3},
              {"type": "emission", "color": (1.0, 0.3, 0.1), "strength": 0.5}]
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.1}
    sc = scene([box(12, 0.1, shader)], res=(12, 12), spp=16, suns=[sun], camera=camera_looking_along_y(half=0.8))
    s = core.Session(sc)
    s.start()
    s.wait()
    parts = [s.image(p)[..., :3] for p in ("volume_direct", "volume_indirect", "emission")]
    combined = s.image()[..., :3]
    assert all(p.max() > 0 for p in parts)
    np.testing.assert_allclose(sum(parts), combined, rtol=1e-4, atol=1e-6)
