"""Holdout surfaces (mesh objects without a volume material) and Film Transparent: alpha is 1
minus the mean of what a camera ray sees straight through the media of a holdout or of a
transparent background (within 4 standard errors of 1 - T), holdouts end rays and block light,
and without either alpha stays 1."""
import numpy as np
import pytest
from scenes import GREY, camera_looking_along_y, scene
from test_mesh_domains import box_mesh
from test_transmittance import sigma_t

SUN = {"to_light": (0.0, 0.0, 1.0), "irradiance": (3.0, 3.0, 3.0)}


def fog(lo=(-0.5, -0.5, -0.5), hi=(0.5, 0.5, 0.5), material=GREY):
    v, t = box_mesh(lo, hi)
    return {"name": "fog", "mesh": {"vertices": v, "triangles": t}, "material": material}


def plane(y, half=5.0, name="wall"):
    """A square facing -y at depth y (the camera looks along +y)."""
    v = np.array([[-half, y, -half], [half, y, -half], [half, y, half], [-half, y, half]], float)
    return {"name": name, "vertices": v, "triangles": [[0, 1, 2], [0, 2, 3]]}


def render(desc):
    from nimbus import core
    img, s = core.render(desc)
    return img, s


def footprint(res, half_view, half_box):
    """Pixels of an orthographic view whose rays cross the box's full depth."""
    c = (np.arange(res) + 0.5) / res * 2 * half_view - half_view
    inside = np.abs(c) < half_box - 1e-3
    return np.outer(inside, inside)


@pytest.mark.parametrize("scatter", ["reservoir", "free-path"])  # closed-form and binary escapes
@pytest.mark.parametrize("how", ["film_transparent", "holdout behind"])
def test_alpha_is_one_minus_transmittance(core, how, scatter):
    thin = dict(GREY, density=0.8)
    T = float(np.exp(-sigma_t(core, thin)[0] * 1.0))  # the box is 1 deep along the view
    desc = scene([fog(material=thin)], camera=camera_looking_along_y(half=1.0), res=(32, 32), spp=64,
                 world=(0.4, 0.5, 0.6), film_transparent=how == "film_transparent", scatter=scatter)
    if how == "holdout behind":
        desc["holdouts"] = [plane(2.0)]
    img, s = core.render(desc)
    alpha = img[..., 3]
    inside = footprint(32, 1.0, 0.5)
    # Outside the box the ray sees the background or the wall: alpha 0 and no colour.
    assert np.all(alpha[~inside & ~np.roll(inside, 1, 0) & ~np.roll(inside, -1, 0)
                        & ~np.roll(inside, 1, 1) & ~np.roll(inside, -1, 1)] == 0.0)
    a = alpha[inside]
    se = a.std(ddof=1) / np.sqrt(a.size)
    # (The reservoir's transmittance of a homogeneous box is exact: float rounding only; the free
    # path's escapes are 0 or 1.)
    assert abs(a.mean() - (1 - T)) <= 4 * se + 1e-6, (a.mean(), 1 - T, se)
    assert np.all(img[~inside, :3][alpha[~inside] == 0] == 0.0)


def test_no_holdout_no_transparency(core):
    img, _ = core.render(scene([fog()], res=(16, 16), spp=4, world=(0.4, 0.5, 0.6)))
    assert np.all(img[..., 3] == 1.0)
    assert img[0, 0, :3] == pytest.approx((0.4, 0.5, 0.6))


def test_holdout_in_front_hides_the_volume(core):
    desc = scene([fog()], camera=camera_looking_along_y(half=1.0), res=(16, 16), spp=8, world=(0.4, 0.5, 0.6),
                 suns=[SUN])
    desc["holdouts"] = [plane(-2.0)]
    img, s = core.render(desc)
    assert np.all(img == 0.0), img.max()  # colour 0, alpha 0 everywhere
    assert s.stats()["paths"] > 0 and s.stats()["real_collisions"] == 0


def test_holdouts_block_light(core):
    # A roof between the sun and the fog: no direct sun light inside (the world is black).
    desc = scene([fog()], res=(16, 16), spp=16, suns=[SUN])
    lit, _ = core.render(desc)
    roof = {"name": "roof", "vertices": np.array([[-3, -3, 1.5], [3, -3, 1.5], [3, 3, 1.5], [-3, 3, 1.5]], float),
            "triangles": [[0, 1, 2], [0, 2, 3]]}
    desc["holdouts"] = [roof]
    dark, s = core.render(desc)
    assert lit[..., :3].mean() > 0.01
    assert np.all(dark[..., :3] == 0.0), dark[..., :3].max()
    assert np.all(dark[..., 3] == 1.0)  # the background behind the fog is not a holdout
    assert s.stats()["mesh_casts"] > 0


def test_bad_holdouts_are_refused(core):
    desc = scene([fog()])
    desc["holdouts"] = [dict(plane(2.0), triangles=[[0, 1, 7]])]
    with pytest.raises(RuntimeError, match="not a vertex index"):
        core.Session(desc)


@pytest.mark.parametrize("falloff, power", [("LINEAR", 1.0), ("QUADRATIC", 2.0), ("INVERSE_QUADRATIC", 0.5)])
@pytest.mark.parametrize("scatter", ["reservoir", "free-path"])  # the reservoir takes a free path of its own
def test_mist_pass(core, scatter, falloff, power):
    # Cycles' Mist at the camera ray's first real collision: 1 - E[(1 - mist(d))], with
    # mist(d) = clamp((d - start) / depth)^falloff; through a box 1 deep at distance 4.5 .. 5.5.
    thin = dict(GREY, density=0.8)
    sig = float(sigma_t(core, thin)[0])
    start, depth = 4.0, 2.0
    t = np.linspace(4.5, 5.5, 200001)
    mist = np.clip((t - start) / depth, 0, 1) ** power
    f = sig * np.exp(-sig * (t - 4.5)) * (1 - mist)
    exact = 1.0 - float(np.sum((f[1:] + f[:-1]) * 0.5 * np.diff(t)))
    desc = scene([fog(material=thin)], camera=camera_looking_along_y(half=1.0), res=(32, 32), spp=64,
                 scatter=scatter, mist_pass=True, mist_start=start, mist_depth=depth, mist_falloff=falloff)
    s = core.Session(desc)
    s.start()
    s.wait()
    m = s.read(0, 0, 32, 32, "mist")[..., 0]
    inside = footprint(32, 1.0, 0.5)
    a = m[inside]
    se = a.std(ddof=1) / np.sqrt(a.size)
    assert abs(a.mean() - exact) <= 4 * se, (a.mean(), exact, se)
    far = ~inside & ~np.roll(inside, 1, 0) & ~np.roll(inside, -1, 0) & ~np.roll(inside, 1, 1) & ~np.roll(inside, -1, 1)
    assert np.all(m[far] == 1.0)  # the background: no mist seen (Cycles' 1)
    # Without the pass the session keeps none.
    s2 = core.Session(scene([fog()], res=(8, 8), spp=1))
    with pytest.raises(RuntimeError, match="no Mist pass"):
        s2.read(0, 0, 8, 8, "mist")


ROOF = {"name": "roof", "vertices": np.array([[-3, -3, 1.5], [3, -3, 1.5], [3, 3, 1.5], [-3, 3, 1.5]], float),
        "triangles": [[0, 1, 2], [0, 2, 3]]}
# A wall in the plane x = 0 between two fog boxes (the sun shines straight down, past it).
WALL = {"name": "wall", "vertices": np.array([[0, -3, -3], [0, 3, -3], [0, 3, 3], [0, -3, 3]], float),
        "triangles": [[0, 1, 2], [0, 2, 3]]}


@pytest.mark.parametrize("flag", ["visible_camera", "visible_shadow", "visible_scatter"])
def test_ray_visibility_lets_that_kind_of_ray_pass(core, flag):
    # Object > Visibility, as Cycles' ray visibility: a wall in front hidden from the camera;
    # a roof over the fog hidden from shadow rays; a wall between two fogs, hidden from the
    # camera, and from scattered rays (light scattered from one fog into the other). Hidden
    # from that kind of ray, the surface lets it pass: the image is exactly the one without the
    # surface (same random numbers); with the flag on it differs.
    if flag == "visible_scatter":
        vols = [fog((-0.9, -0.5, -0.5), (-0.1, 0.5, 0.5)), fog((0.1, -0.5, -0.5), (0.9, 0.5, 0.5))]
        vols[1]["name"] = "right"
        base = scene(vols, camera=camera_looking_along_y(half=1.0), res=(16, 16), spp=16, suns=[SUN],
                     max_bounces=8)
        surface = dict(WALL, visible_camera=False)
    else:
        # (A black world for the wall: no world light to be blocked by it on the camera's side.)
        base = scene([fog()], camera=camera_looking_along_y(half=1.0), res=(16, 16), spp=8,
                     world=(0.0, 0.0, 0.0) if flag == "visible_camera" else (0.4, 0.5, 0.6), suns=[SUN],
                     max_bounces=0)
        surface = plane(-2.0) if flag == "visible_camera" else ROOF
    ref, _ = core.render(base)
    img, s = core.render(dict(base, holdouts=[dict(surface, **{flag: False})]))
    np.testing.assert_array_equal(img, ref)
    seen, _ = core.render(dict(base, holdouts=[surface]))
    assert not np.array_equal(seen, ref)  # the same surface with the flag on changes the image
    if flag == "visible_scatter":
        assert seen[..., :3].mean() < ref[..., :3].mean()  # it stops light scattered between the fogs
    assert s.stats()["mesh_casts"] > 0


@pytest.mark.parametrize("scatter", ["reservoir", "free-path"])
def test_cryptomatte_coverage_is_one_minus_transmittance(core, scatter):
    # settings.cryptomatte: per pixel, the share of camera samples whose first real collision
    # lies in each volume description. Through two boxes side by side (descriptions 0 and 1)
    # it is 1 - T of the box the pixel sees, and 0 for the other box and outside.
    thin = dict(GREY, density=0.8)
    T = float(np.exp(-sigma_t(core, thin)[0] * 1.0))
    boxes = [fog((-0.9, -0.5, -0.5), (-0.1, 0.5, 0.5), thin), fog((0.1, -0.5, -0.5), (0.9, 0.5, 0.5), thin)]
    boxes[1]["name"] = "right"
    desc = scene(boxes, camera=camera_looking_along_y(half=1.0), res=(32, 32), spp=64, cryptomatte=True,
                 scatter=scatter)
    _, s = core.render(desc)
    assert s.has_cryptomatte
    pairs = s.cryptomatte(0, 0, 32, 32)
    assert pairs.shape == (32, 32, 8, 2)
    cov = np.zeros((2, 32, 32))
    for k in range(2):
        cov[k] = np.where(pairs[..., 0] == k, pairs[..., 1], 0.0).sum(axis=-1)
    c = (np.arange(32) + 0.5) / 32 * 2 - 1  # pixel centres, world x (columns) and z (rows, top down)
    rows = np.abs(c) < 0.5 - 1e-3
    for k, (x0, x1) in enumerate(((-0.9, -0.1), (0.1, 0.9))):
        cols = (c > x0 + 1e-3) & (c < x1 - 1e-3)
        a = cov[k][np.outer(rows, cols)]
        se = a.std(ddof=1) / np.sqrt(a.size)
        assert abs(a.mean() - (1 - T)) <= 4 * se + 1e-6, (k, a.mean(), 1 - T, se)
        assert np.all(cov[1 - k][np.outer(rows, cols)] == 0.0)
    outside = ~np.outer(rows | np.roll(rows, 1) | np.roll(rows, -1), np.ones(32, bool))
    assert np.all(cov[:, outside] == 0.0)
    # Unused slots read (-1, 0); the first slot holds the largest coverage.
    assert np.all(pairs[..., 1][pairs[..., 0] < 0] == 0.0)
    assert np.all(pairs[..., 0, 1] >= pairs[..., 1, 1])
    with pytest.raises(RuntimeError, match="keeps no Cryptomatte"):
        core.render(scene(boxes, res=(8, 8), spp=1))[1].cryptomatte(0, 0, 8, 8)
