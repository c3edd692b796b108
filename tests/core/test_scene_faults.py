"""One bad volume never blanks the frame (issue 9, item 5): it is left out with one
message naming it and the reason; the other volumes, the lights and the world render
exactly as they would without it. Written at the level of scene description ->
image and messages."""
import re

import numpy as np
import pytest
from scenes import camera_looking_along_y, grid_volume, scene

WORLD = (0.2, 0.3, 0.4)


def good_volume():
    # A small cube in the middle of the frame: the border pixels see only the world.
    return grid_volume(np.ones((6, 6, 6), np.float32), voxel=0.1, name="good",
                       material={"density": 3.0, "color": (0.8, 0.8, 0.8)})


def vdb_volume(path, name="bad", matrix=None, grid="density"):
    return {"name": name, "filepath": str(path), "grid": grid, "matrix": np.eye(4) if matrix is None else matrix,
            "material": {"density": 2.0, "color": (1, 1, 1)}}


def render(core, volumes):
    desc = scene(volumes, camera=camera_looking_along_y(half=1.0), res=(12, 12), world=WORLD, spp=2,
                 suns=[{"to_light": (0.3, -1.0, 0.5), "irradiance": (2.0, 2.0, 2.0)}])
    s = core.Session(desc)
    s.start()
    s.wait()
    return s.image(), s


def write_density(core, path, a=None):
    a = np.ones((8, 8, 8), np.float32) if a is None else a
    core.native.write_vdb(str(path), {"density": a}, np.eye(4) * 0.05 + np.diag([0, 0, 0, 0.95]))
    return path


def truncated(core, tmp_path):
    p = write_density(core, tmp_path / "t.vdb", np.random.default_rng(0).random((20, 20, 20)).astype(np.float32))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return vdb_volume(p), "cannot read"


def missing(core, tmp_path):
    return vdb_volume(tmp_path / "nope.vdb"), "not found"


def vector_as_density(core, tmp_path):
    p = tmp_path / "vec.vdb"
    core.native.write_vdb(str(p), {"density": np.ones((6, 6, 6, 3), np.float32)}, np.eye(4))
    return vdb_volume(p), "vec3s"


def grid_absent(core, tmp_path):
    p = tmp_path / "smoke.vdb"
    core.native.write_vdb(str(p), {"smoke": np.ones((4, 4, 4), np.float32)}, np.eye(4))
    return vdb_volume(p), r"grid 'density' not found.*smoke"


def zero_scale(core, tmp_path):
    return vdb_volume(write_density(core, tmp_path / "z.vdb"), matrix=np.diag([0.0, 1.0, 1.0, 1.0])), "zero-scale"


def nonfinite_matrix(core, tmp_path):
    m = np.eye(4)
    m[0, 3] = np.nan
    return vdb_volume(write_density(core, tmp_path / "n.vdb"), matrix=m), "not finite"


def zero_scale_array(core, tmp_path):
    v = grid_volume(np.ones((4, 4, 4), np.float32), name="bad")
    v["index_to_world"] = np.diag([0.1, 0.0, 0.1, 1.0])
    return v, "zero-scale"


FAULTS = [truncated, missing, vector_as_density, grid_absent, zero_scale, nonfinite_matrix, zero_scale_array]


@pytest.mark.parametrize("fault", FAULTS, ids=[f.__name__ for f in FAULTS])
def test_bad_volume_is_left_out_and_the_rest_renders(core, tmp_path, fault):
    bad, reason = fault(core, tmp_path)
    img, s = render(core, [good_volume(), bad])
    ref, ref_s = render(core, [good_volume()])
    # Exactly one message, naming the volume and the reason.
    assert len(s.errors) == 1, s.errors
    assert s.errors[0].startswith("volume 'bad'"), s.errors

    assert re.search(reason, s.errors[0]), s.errors
    assert not ref_s.errors
    # The good volume, the sun and the world render exactly as without the bad one (same seed).
    np.testing.assert_array_equal(img, ref)
    assert np.isfinite(img).all()
    # Pixels that see only the world show the world colour.
    np.testing.assert_allclose(img[0, 0, :3], WORLD, rtol=1e-6)
    np.testing.assert_allclose(img[-1, -1, :3], WORLD, rtol=1e-6)
    # ... and the good volume is there (the centre differs from the world).
    assert not np.allclose(img[4:8, 4:8, :3], WORLD)


@pytest.mark.parametrize("fault", [truncated, missing, vector_as_density], ids=["truncated", "missing", "vector"])
def test_only_bad_volume_keeps_the_world(core, tmp_path, fault):
    bad, _ = fault(core, tmp_path)
    img, s = render(core, [bad])
    assert len(s.errors) == 1
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(WORLD, img[..., :3].shape), rtol=1e-6)
    np.testing.assert_array_equal(img[..., 3], 1.0)


def test_vector_density_is_one_message_without_reads_as_one(core, tmp_path):
    bad, _ = vector_as_density(core, tmp_path)
    _, s = render(core, [bad])
    assert len(s.errors) == 1 and "vec3s" in s.errors[0]
    assert not any("reads as 1" in w for w in s.warnings + s.errors)


def test_empty_grid_warns_naming_volume_and_grid(core, tmp_path):
    p = tmp_path / "empty.vdb"
    core.native.write_vdb(str(p), {"density": np.zeros((4, 4, 4), np.float32)}, np.eye(4))
    _, s = render(core, [good_volume(), vdb_volume(p, name="hollow")])
    assert not s.errors
    hits = [w for w in s.warnings if "volume 'hollow'" in w and "grid 'density'" in w and "empty" in w]
    assert len(hits) == 1, s.warnings


def test_negative_densities_warn_naming_volume_and_grid(core):
    a = np.ones((6, 6, 6), np.float32)
    a[1, 1, 1] = -2.0
    a[2, 3, 4] = -0.5
    v = grid_volume(a, name="neg")
    _, s = render(core, [v])
    hits = [w for w in s.warnings if "volume 'neg'" in w and "grid 'density'" in w and "2 negative" in w]
    assert len(hits) == 1, s.warnings
