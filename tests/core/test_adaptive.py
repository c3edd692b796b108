"""Adaptive sampling (issue 14, item 1): Cycles' noise test per pixel from two interleaved
half buffers (all samples against the odd ones), checked every 16 samples from the minimum
on; converged pixels stop, the render stops when all have."""
import numpy as np
from scenes import blob, camera_looking_along_y, grid_volume, scene


def lit_blob(**settings):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 6.0, "color": (0.9, 0.9, 0.9)})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.2}
    return scene([vol], res=(32, 24), world=(0.1, 0.1, 0.1), suns=[sun], max_bounces=4,
                 camera=camera_looking_along_y(half=1.4), **settings)


ADAPTIVE = {"adaptive_threshold": 0.02, "adaptive_min_samples": 16}


def test_adaptive_sampling_keeps_the_mean_and_spends_samples_where_the_noise_is(core):
    spp = 256
    fixed = [core.render(lit_blob(spp=spp, seed=s)) for s in (1, 3)]
    adaptive = [core.render(lit_blob(spp=spp, seed=s, **ADAPTIVE)) for s in (2, 4)]
    f1, f3 = (img[..., :3].astype(np.float64) for img, _ in fixed)
    a2, a4 = (img[..., :3].astype(np.float64) for img, _ in adaptive)
    # Independent renders: the image means differ by less than 4 standard errors, each
    # pixel's variance estimated from its two renders of each kind.
    P = f1[..., 0].size * 3
    se = np.sqrt((((a2 - a4) ** 2).sum() / 2 + ((f1 - f3) ** 2).sum() / 2)) / P
    assert abs(a2.mean() - f1.mean()) <= 4 * se, (a2.mean(), f1.mean(), se)
    n = adaptive[0][1].samples_image()
    assert (fixed[0][1].samples_image() == spp).all()
    assert n.min() >= 16 and n.max() <= spp and n.sum() < 0.6 * spp * n.size
    # The world around the blob (every sample the same colour) stops at the minimum; the
    # noisiest pixels (the blob's lit body) take most samples: the background takes at most a
    # quarter of what the core takes.
    world = np.all(f1 == f1[0, 0], axis=-1) & np.all(f3 == f1[0, 0], axis=-1)
    noise = ((f1 - f3) ** 2).sum(-1)
    core_px = noise >= np.quantile(noise, 0.9)
    assert world.sum() > 50 and core_px.sum() > 20
    assert n[world].mean() <= 0.25 * n[core_px].mean(), (n[world].mean(), n[core_px].mean())


def test_adaptive_images_do_not_depend_on_threads_tiles_or_progressive_passes(core):
    runs = [core.render(lit_blob(spp=128, seed=5, threads=t, tile_size=ts, **ADAPTIVE)) for t, ts in ((1, 8), (3, 16))]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1].samples_image(), runs[1][1].samples_image())
    # Progressive (the viewport's one-sample passes, capped): the same pixels stop, at the same
    # checks, whatever the timing; the sums differ only by float order.
    capped = lit_blob(spp=128, seed=5, time_limit=3600.0, sample_cap=128, **ADAPTIVE)
    img, s = core.render(capped)
    assert s.done
    n, n_fixed = s.samples_image(), runs[0][1].samples_image()
    assert (n <= 128).all() and n.sum() < 128 * n.size
    assert (n != n_fixed).mean() < 0.01  # (a pixel exactly at the threshold may round either way)
    np.testing.assert_allclose(img[n == n_fixed], runs[0][0][n == n_fixed], rtol=1e-4, atol=1e-6)


def test_adaptive_sampling_off_is_the_fixed_render(core):
    a, _ = core.render(lit_blob(spp=32, seed=9))
    b, s = core.render(lit_blob(spp=32, seed=9, adaptive_threshold=0.0, adaptive_min_samples=8))
    np.testing.assert_array_equal(a, b)
    assert (s.samples_image() == 32).all()
