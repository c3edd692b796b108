"""Each method on stress media: extinction ratio 1:100 between channels, a
majorant at half the true maximum, zero control, optical depth 1e4, near
vacuum. Records mean, variance, largest |weight| and NaN/Inf counts; asserts
no NaN/Inf anywhere, unbiasedness where the theory promises it, and the
failures it predicts."""
import json

import numpy as np
import pytest
from scenes import scene
from stress import record, stress_media


@pytest.fixture(scope="module")
def rows(core):
    return record(core)


def find(rows, medium, method, kind=None):
    out = [r for r in rows if r["medium"] == medium and r["method"] == method and (kind is None or r["kind"] == kind)]
    assert len(out) == 1, (medium, method)
    return out[0]


def unbiased(r, n=20000):
    # The sample standard error is 0 when no event was seen (near vacuum); the
    # binomial error of the exact value bounds what n samples can resolve.
    return all(abs(m - e) <= 4 * max(s, np.sqrt(max(e * (1 - e), 0) / n)) + 1e-7
               for m, e, s in zip(r["mean"], r["exact"], r["se"]))


def test_records_are_complete_and_finite(rows, tmp_path):
    assert len(rows) == len(stress_media()) * 10
    for r in rows:
        assert r["nonfinite"] == 0, r
        assert all(np.isfinite(r["mean"])) and all(np.isfinite(r["variance"])), r
        assert np.isfinite(r["max_weight"])
    (tmp_path / "stability.json").write_text(json.dumps(rows))  # serialisable as the benchmark stores it


def test_bounding_majorants_are_unbiased(rows):
    for r in rows:
        if r["medium"] == "majorant 0.5x":
            continue
        assert unbiased(r), r


def test_non_bounding_majorant_failures_the_theory_predicts(rows):
    m = "majorant 0.5x"
    # Analog trackers clamp the negative null probability: biased. (Decomposition scales
    # only its residual majorant; on this homogeneous medium the control is exact in
    # every cell but the border's, so its bias is confined there.)
    assert not unbiased(find(rows, m, "delta"))
    assert not unbiased(find(rows, m, "track-length"))
    # Weighted trackers stay unbiased; their weights leave [0, 1].
    for method in ("weighted-delta", "spectral-history"):
        r = find(rows, m, method)
        assert unbiased(r), r
        assert r["max_weight"] > 1.0
    for est in ("ratio", "residual-ratio"):
        assert unbiased(find(rows, m, est))


def test_extreme_chromaticity_weights(rows):
    # One path for channels 1:100 apart: weights stay finite and unbiased, but
    # the spread of weights (and variance) is far larger than for grey media.
    m = "extinction ratio 1:100"
    spectral = find(rows, m, "spectral-max")
    assert spectral["max_weight"] > 2.0
    assert unbiased(spectral)


def test_zero_control_degenerates_to_delta(rows):
    d, c = find(rows, "zero control", "delta"), find(rows, "zero control", "decomposition")
    assert unbiased(d) and unbiased(c)
    assert c["lookups"] == pytest.approx(d["lookups"], rel=0.1)


def test_optical_depth_1e4_is_opaque(rows):
    for r in rows:
        if r["medium"] == "optical depth 1e4":
            assert max(abs(v) for v in r["mean"]) < 1e-6, r


def test_renderer_warns_about_biased_combinations(core):
    from stress import stress_media as media
    med, _ = media()["majorant 0.5x"]
    for method, expect in (("delta", "biased"), ("decomposition", "biased"), ("weighted-delta", None)):
        s = core.Session(scene([med.volume], method=method, majorant_scale=0.5, shadow="ratio"))
        hits = [w for w in s.warnings if "biased" in w and "majorant" in w]
        assert bool(hits) == (expect is not None), (method, s.warnings)
    s = core.Session(scene([med.volume], method="weighted-delta", majorant_scale=0.5, shadow="track-length"))
    assert any("track-length" in w for w in s.warnings)
    s = core.Session(scene([med.volume], method="ray-marching"))
    assert any("ray marching is biased" in w for w in s.warnings)
