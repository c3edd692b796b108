"""A converged Nimbus render must match a converged Cycles render of the same
.blend: per-channel image means within 2 %, 8x8-pixel block means within 5 %
wherever the block mean exceeds 0.02 (Cycles at 2048 spp, same bounces)."""
import numpy as np
import pytest
from conftest import read_exr, render_cli, summary
from helpers import compare

SPP = 2048
BOUNCES = 4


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
METHODS = ["delta", "decomposition", "spectral", "spectral:max", "spectral:average", "spectral:mis",
           "spectral-decomposition", "weighted-delta", "auto"]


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
