"""A converged Nimbus render must match a converged Cycles render of the same
.blend: per-channel image means within 2 %, 8x8-pixel block means within 5 %
wherever the block mean exceeds 0.02 (Cycles at 2048 spp, same bounces)."""
import numpy as np
import pytest
from conftest import read_exr, render_cli, summary

SPP = 2048
BOUNCES = 4


def block_means(img, b=8):
    h, w = (img.shape[0] // b) * b, (img.shape[1] // b) * b
    return img[:h, :w].reshape(h // b, b, w // b, b, 3).mean(axis=(1, 3))


def compare(nimbus, cycles):
    assert nimbus.shape == cycles.shape
    assert np.isfinite(nimbus).all()
    mn, mc = nimbus.mean(axis=(0, 1)), cycles.mean(axis=(0, 1))
    np.testing.assert_allclose(mn, mc, rtol=0.02, err_msg="per-channel image means")
    bn, bc = block_means(nimbus), block_means(cycles)
    mask = bc > 0.02
    assert mask.sum() >= 10
    rel = np.abs(bn[mask] / bc[mask] - 1)
    assert rel.max() <= 0.05, f"worst 8x8 block differs by {rel.max():.3%}"


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    cache = {}

    def get(scene, engine, method=None):
        key = (scene, engine, method)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"{scene}_{engine}") / "img.exr"
            args = [scene, "--engine", engine, "--spp", SPP, "--max-bounces", BOUNCES, "--out", out]
            if method:
                name, _, scheme = method.partition(":")
                args += ["--method", name] + (["--spectral-scheme", scheme] if scheme else [])
            s = summary(render_cli(*args))
            assert int(s["spp"]) == SPP
            cache[key] = read_exr(out)
        return cache[key]
    return get


# Every unbiased method must converge to Cycles' image.
METHODS = ["delta", "decomposition", "spectral", "spectral:max", "spectral:average", "spectral-decomposition",
           "weighted-delta", "auto"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scene", ["grey_small", "chromatic_small"])
def test_nimbus_matches_cycles(renders, scene, method):
    img_c = renders(scene, "cycles")
    img_n = renders(scene, "nimbus", method)
    # The scenes are meant to test something: a volume fills much of the frame.
    assert (np.abs(img_c - img_c[0, 0]).max(axis=2) > 0.02).mean() > 0.3
    compare(img_n, img_c)


def test_chromatic_scene_differs_from_grey_model(renders):
    # Guard against a chromatic material silently rendered as grey: the
    # per-channel ratio inside the cloud must differ from the sky's.
    img = renders("chromatic_small", "cycles")
    sky = img[0, 0]
    centre = img[img.shape[0] // 2 - 4:img.shape[0] // 2 + 4, img.shape[1] // 2 - 4:img.shape[1] // 2 + 4].mean(axis=(0, 1))
    assert abs(centre[0] / centre[2] - sky[0] / sky[2]) > 0.1
