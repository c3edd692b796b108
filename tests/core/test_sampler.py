"""The Sobol sampler (settings.sampler = "sobol"): its numbers are stratified per pixel,
independent between dimensions and pixels, unbiased in renders, and still a function of
(seed, pixel, sample)."""
import numpy as np
import pytest
from scenes import blob, camera_looking_along_y, grid_volume, scene


def elementary_counts(pts, m):
    """For each split m = a + b, the points per elementary interval [i/2^a, (i+1)/2^a) x [j/2^b, ...)."""
    out = []
    for a in range(m + 1):
        b = m - a
        i = np.floor(pts[:, 0] * 2 ** a).astype(int)
        j = np.floor(pts[:, 1] * 2 ** b).astype(int)
        out.append(np.bincount(i * 2 ** b + j, minlength=2 ** m))
    return out


@pytest.mark.parametrize("pixel", [0, 1, 12345])
def test_every_power_of_two_prefix_is_a_net_in_every_pair(core, pixel):
    # The first 2^m samples of a pixel put exactly one point in every elementary interval
    # of area 2^-m, in each dimension pair: stratified in each dimension and jointly.
    d = core.native.sobol_dims(7, pixel, 256, 6)
    assert np.all((d >= 0) & (d < 1))
    for m in (2, 4, 6, 8):
        for k in range(d.shape[1]):
            for counts in elementary_counts(d[: 2 ** m, k], m):
                assert np.all(counts == 1), (m, k)
    # Random numbers (the PCG stream) are not nets: the test can fail.
    rng = np.random.default_rng(1)
    assert any(np.any(c != 1) for c in elementary_counts(rng.random((64, 2)), 6))


def test_pairs_and_pixels_are_not_the_same_sequence(core):
    # Each pair and each pixel has its own scramble and shuffle: no two repeat each other,
    # and across many pixels a pair's first sample is uniform and uncorrelated with the next pair.
    d = core.native.sobol_dims(3, 99, 64, 4)
    for a in range(4):
        for b in range(a + 1, 4):
            assert not np.allclose(d[:, a], d[:, b])
    firsts = np.array([core.native.sobol_dims(3, p, 1, 2)[0] for p in range(4000)])  # 4000 x 2 pairs x 2
    x = firsts.reshape(4000, 4)
    se = np.sqrt(1 / 12 / 4000)
    assert np.all(np.abs(x.mean(0) - 0.5) < 4 * se)
    corr = np.corrcoef(x.T)[np.triu_indices(4, 1)]
    assert np.all(np.abs(corr) < 4 / np.sqrt(4000))
    assert not np.allclose(core.native.sobol_dims(3, 5, 16, 1), core.native.sobol_dims(4, 5, 16, 1))


def test_sobol_furnace_is_unbiased(core):
    # Albedo 1 in a unit white world: every pixel's expectation is exactly 1, with the
    # structured numbers at every vertex (pixel, free-path distance, phase, roulette).
    vol = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (1, 1, 1), "anisotropy": 0.4})
    img, s = core.render(scene([vol], res=(32, 32), world=(1, 1, 1), spp=8, max_bounces=100000, sampler="sobol",
                               camera=camera_looking_along_y(half=1.0)))
    assert s.plan["sampler"] == "sobol"
    px = img[..., 0].ravel()
    se = px.std(ddof=1) / np.sqrt(px.size)
    assert np.count_nonzero(px != 1.0) > 0.3 * px.size
    assert abs(px.mean() - 1.0) <= 4 * se, (px.mean(), se)


def lit_blob(**settings):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 6.0, "color": (0.9, 0.9, 0.9)})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (3.0, 3.0, 3.0), "angle": 0.2}
    return scene([vol], res=(24, 24), world=(0.1, 0.1, 0.1), suns=[sun], max_bounces=4,
                 camera=camera_looking_along_y(half=1.0), **settings)


def test_sobol_agrees_with_random_and_has_less_error_at_equal_samples(core):
    # Both samplers estimate the same image: their pixel means over 8 seeds agree within
    # the standard error of the difference. At equal samples, Sobol's error against a
    # 1024-sample reference is smaller (the pixels' jitter, distance and light directions
    # are stratified); both errors are measured over the same 576 pixels and 8 seeds.
    ref, _ = core.render(lit_blob(spp=1024, seed=100))
    err, means = {}, {}
    for sampler in ("random", "sobol"):
        imgs = np.stack([core.render(lit_blob(spp=16, seed=k, sampler=sampler))[0][..., 0] for k in range(8)])
        means[sampler] = imgs.mean(0)
        err[sampler] = float(((imgs - ref[..., 0]) ** 2).mean())
    diff = means["sobol"] - means["random"]
    se = np.sqrt((diff ** 2).mean() / diff.size)  # of the mean difference over pixels
    assert abs(diff.mean()) <= 4 * se + 1e-6, (diff.mean(), se)
    assert err["sobol"] < err["random"], err


def test_sobol_image_independent_of_threads_and_sample_split(core):
    imgs = []
    for threads, tile in ((1, 8), (2, 16)):
        img, s = core.render(lit_blob(spp=8, threads=threads, tile_size=tile, sampler="sobol"))
        imgs.append(img)
    np.testing.assert_array_equal(imgs[0], imgs[1])
    random, _ = core.render(lit_blob(spp=8, sampler="random"))
    assert not np.array_equal(imgs[0], random)


@pytest.mark.parametrize("sampler", ["random", "sobol"])
def test_sample_ranges_merge_into_the_render_of_their_union(core, sampler):
    """Issue 13, item 1: a render of samples [s0, s0 + n) (settings.sample_offset) takes the
    numbers of those sample indices, so ranges [0, 3) and [3, 8) weighted by their per-pixel
    sample counts give the render of [0, 8) up to float rounding, with either sampler, on every
    pass; a range from another offset is another image."""
    full, s_full = core.render(lit_blob(spp=8, sampler=sampler))
    a, s_a = core.render(lit_blob(spp=3, sampler=sampler))
    b, s_b = core.render(lit_blob(spp=5, sampler=sampler, sample_offset=3))
    na, nb = s_a.samples_image().astype(np.float64), s_b.samples_image().astype(np.float64)
    assert (na == 3).all() and (nb == 5).all() and (s_full.samples_image() == 8).all()
    for key in ("combined", "volume_direct", "volume_indirect"):
        fa, fb = s_a.image(key).astype(np.float64), s_b.image(key).astype(np.float64)
        merged = (fa * na[..., None] + fb * nb[..., None]) / (na + nb)[..., None]
        ref = s_full.image(key).astype(np.float64)
        np.testing.assert_allclose(merged[..., :3], ref[..., :3], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(s_a.lookups_image() + s_b.lookups_image(), s_full.lookups_image(), rtol=0)
    shifted, _ = core.render(lit_blob(spp=3, sampler=sampler, sample_offset=5))
    assert not np.array_equal(shifted, a)
    assert a.std() > 0
