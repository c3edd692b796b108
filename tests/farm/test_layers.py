"""Merge rules of the farm's ranges (nimbus.farm.layers), on made-up passes."""
import numpy as np
import pytest

from nimbus.farm import layers


def rng_passes(rng, counts, extra=None):
    h, w = counts.shape
    p = {"Combined": (rng.random((h, w, 4)).astype(np.float32), "RGBA"),
         "Lookups": (rng.integers(0, 100, (h, w, 1)).astype(np.float32), "X"),
         "Sample Count": (counts[..., None].astype(np.float32), "X")}
    p["Combined"][0][..., 3] = 1
    p.update(extra or {})
    return p


def test_means_are_weighted_by_each_pixels_samples_and_counts_add(tmp_path):
    rng = np.random.default_rng(1)
    ca = np.array([[3, 0], [2, 5]])
    cb = np.array([[1, 4], [0, 5]])
    a, b = rng_passes(rng, ca), rng_passes(rng, cb)
    m = layers.merge_layers([a, b])
    want = (a["Combined"][0][..., :3] * ca[..., None] + b["Combined"][0][..., :3] * cb[..., None]) / \
        (ca + cb)[..., None]
    np.testing.assert_allclose(m["Combined"][0][..., :3], want, rtol=1e-6)
    np.testing.assert_array_equal(m["Combined"][0][..., 3], 1)
    np.testing.assert_array_equal(m["Sample Count"][0][..., 0], ca + cb)
    np.testing.assert_array_equal(m["Lookups"][0], a["Lookups"][0] + b["Lookups"][0])
    layers.write_layers(tmp_path / "m.exr", m)  # Blender's layout: read back the same
    back, _ = layers.read_layers(tmp_path / "m.exr")
    for k in m:
        np.testing.assert_array_equal(back[k][0], m[k][0])


def test_a_pass_without_a_rule_is_refused():
    rng = np.random.default_rng(2)
    c = np.ones((2, 2))
    odd = {"Denoised": (np.zeros((2, 2, 3), np.float32), "RGB")}
    with pytest.raises(layers.LayerError, match="Denoised"):
        layers.merge_layers([rng_passes(rng, c, odd), rng_passes(rng, c, odd)])
    with pytest.raises(layers.LayerError, match="different passes"):
        layers.merge_layers([rng_passes(rng, c, odd), rng_passes(rng, c)])


def test_cryptomatte_ranks_merge_by_id_weighted_by_samples():
    # Two ranges of a 1x2 image ranking objects 1.5 and 2.5 (float ids): pixel 0 sees 1.5 in
    # both (coverage 0.6 with 3 samples, 0.2 with 1: 0.5 in all); pixel 1 sees 1.5 in one
    # range and 2.5 in the other, ranked again by the weighted sums (2.5 first).
    ca, cb = np.array([[3, 1]]), np.array([[1, 3]])
    def crypto(ids0, cov0, ids1, cov1):
        img = np.zeros((1, 2, 4), np.float32)
        img[..., 0], img[..., 1], img[..., 2], img[..., 3] = ids0, cov0, ids1, cov1
        return {"CryptoObject00": (img, "RGBA"), "CryptoObject01": (np.zeros((1, 2, 4), np.float32), "RGBA")}
    rng = np.random.default_rng(3)
    a = rng_passes(rng, ca, crypto([1.5, 1.5], [0.6, 0.8], [0.0, 0.0], [0.0, 0.0]))
    b = rng_passes(rng, cb, crypto([1.5, 2.5], [0.2, 0.4], [0.0, 0.0], [0.0, 0.0]))
    m = layers.merge_layers([a, b])
    c0, c1 = m["CryptoObject00"][0], m["CryptoObject01"][0]
    np.testing.assert_allclose(c0[0, 0], [1.5, 0.5, 0.0, 0.0], atol=1e-6)  # (0.6*3 + 0.2*1) / 4
    np.testing.assert_allclose(c0[0, 1], [2.5, 0.3, 1.5, 0.2], atol=1e-6)  # 0.4*3/4, 0.8*1/4
    assert np.all(c1 == 0)
