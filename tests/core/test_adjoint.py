"""Adjoint-driven Russian roulette and splitting (issue 11, item 3; settings.adjoint_splitting):
a pre-pass of fixed seed sets a weight window at every path vertex. It must stay unbiased with
both of its moves (roulette with q < 1, splits into n > 1 copies), and images must stay a
function of (seed, pixel, sample)."""
import numpy as np
from scenes import assert_same_means, blob, camera_looking_along_y, grid_volume, scene, seed_means

# A narrow window: most vertices' ratios fall outside it, so both moves run often.
NARROW = {"adjoint_splitting": True, "adjoint_window": 1.05}


def furnace(**settings):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (1, 1, 1), "anisotropy": 0.4})
    return scene([vol], res=(32, 32), world=(1, 1, 1), max_bounces=100000, camera=camera_looking_along_y(half=1.0),
                 **settings)


def lit_blob(**settings):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 6.0, "color": (0.9, 0.9, 0.9), "anisotropy": 0.6})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.2}
    return scene([vol], res=(24, 24), world=(0.1, 0.1, 0.1), suns=[sun], max_bounces=6,
                 camera=camera_looking_along_y(half=1.0), **settings)


def test_furnace_stays_one_with_roulette_and_splitting(core):
    # Albedo 1 in a unit white world: every pixel's expected value is exactly 1, whatever the
    # window does, as long as it is unbiased.
    img, s = core.render(furnace(spp=8, **NARROW))
    st = s.stats()
    assert st["adjoint_splits"] > 1000 and st["adjoint_ended"] > 1000, st  # q < 1 and n > 1, both often
    assert st["scatter_events"] > 10 * img[..., 0].size
    px = img[..., 0].ravel()
    assert (px != 1.0).mean() > 0.3  # most pixels' paths met the medium
    se = px.std(ddof=1) / np.sqrt(px.size)
    assert abs(px.mean() - 1.0) <= 4 * se, (px.mean(), se)
    # Off, nothing is split or ended by it.
    _, off = core.render(furnace(spp=2))
    assert off.stats()["adjoint_splits"] == 0 and off.stats()["adjoint_ended"] == 0
    assert off.plan["adjoint_splitting"] is False and s.plan["adjoint_splitting"] is True


def test_mean_agrees_with_plain_tracing(core):
    # A sun-lit blob with a forward phase function (the window's guesses are far from exact
    # there): per-pixel means over 6 seeds agree with plain tracing's within 4 standard errors,
    # at the default window and at the narrow one.
    plain = seed_means(core, lambda k: lit_blob(spp=16, seed=k))
    for window in ({"adjoint_splitting": True}, NARROW):
        adj = seed_means(core, lambda k: lit_blob(spp=16, seed=k, **window))
        assert_same_means(adj, plain)
    assert plain.std() > 0


def test_images_are_a_function_of_seed_pixel_and_sample(core):
    # The pre-pass depends on the seed alone: thread counts and tile sizes give the same image
    # bit for bit, and sample ranges merge into the render of their union.
    imgs = []
    for threads, tile in ((1, 8), (2, 8), (3, 16)):
        img, s = core.render(lit_blob(spp=4, threads=threads, tile_size=tile, **NARROW))
        assert s.threads == threads and s.stats()["adjoint_splits"] > 0
        imgs.append(img)
    for other in imgs[1:]:
        np.testing.assert_array_equal(imgs[0], other)
    full, s_full = core.render(lit_blob(spp=8, **NARROW))
    a, s_a = core.render(lit_blob(spp=3, **NARROW))
    b, s_b = core.render(lit_blob(spp=5, sample_offset=3, **NARROW))
    merged = (a[..., :3].astype(np.float64) * 3 + b[..., :3].astype(np.float64) * 5) / 8
    np.testing.assert_allclose(merged, full[..., :3], rtol=1e-5, atol=1e-7)
    # Another seed is another pre-pass and other numbers: another image.
    other, _ = core.render(lit_blob(spp=4, seed=9, **NARROW))
    assert not np.array_equal(other, imgs[0])


def test_nothing_to_go_by_leaves_plain_roulette(core):
    # No light at all: the pre-pass brings nothing back, the window has no guess to use, and
    # the render is the plain one (black), not an error or NaN.
    vol = grid_volume(blob(), voxel=0.08, material={"density": 6.0})
    img, s = core.render(scene([vol], res=(8, 8), spp=2, adjoint_splitting=True))
    assert np.isfinite(img).all() and not img[..., :3].any()
    assert s.stats()["adjoint_splits"] == 0 and s.stats()["adjoint_ended"] == 0


def test_window_width_is_validated(core):
    import pytest
    with pytest.raises(Exception, match="adjoint_window"):
        core.render(lit_blob(spp=1, adjoint_splitting=True, adjoint_window=1.0))


def test_time_limited_and_adaptive_renders_take_the_window(core):
    # Progressive (time-limited, ended by its sample cap) and adaptive renders run the
    # pre-pass once, then their passes, with the window at work in them.
    timed, st = core.render(lit_blob(spp=1, time_limit=60.0, sample_cap=8, **NARROW))
    assert st.stats()["adjoint_splits"] > 0 and np.isfinite(timed).all()
    assert (st.samples_image() == 8).all()
    adaptive, sa = core.render(lit_blob(spp=256, adaptive_threshold=0.2, **NARROW))
    assert np.isfinite(adaptive).all() and sa.stats()["adjoint_splits"] > 0
    n = sa.samples_image()
    assert n.min() < 256  # pixels stopped early
