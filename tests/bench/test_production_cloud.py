"""The Scale section's generated cloud: built slab by slab, it is the same cloud as built
whole; a small one is written, cached, and its zero voxels stay inactive."""
import json
import sys

import numpy as np

from conftest import ROOT, run_python

sys.path.insert(0, str(ROOT / "blender_scenes"))
import make_scenes  # noqa: E402


def test_slabs_equal_the_whole_cloud():
    shape = (40, 24, 36)
    whole = make_scenes.cumulus(shape, 7, make_scenes.CLOUD_BLOBS)
    slabs = np.concatenate([make_scenes.cumulus(shape, 7, make_scenes.CLOUD_BLOBS, (a, min(shape[0], a + 7)))
                            for a in range(0, shape[0], 7)])
    assert np.array_equal(slabs, whole)
    assert whole[:2].max() == 0 and whole[-2:].max() == 0  # the zero border survives slabbing


def test_fog_box_is_constant_inside():
    d = make_scenes.fog_box((40, 32, 28), half=(14, 10, 8), radius=3)
    assert d[20, 16, 14] == 1.0 and d[0, 0, 0] == 0.0
    inner = d[10:30, 10:22, 10:18]
    assert (inner == 1.0).all()
    ramp = d[:, 16, 14]  # across the surface along x: 1 inside, 0 outside, one or two voxels between
    assert 1 <= np.count_nonzero((ramp > 0) & (ramp < 1)) <= 4


def test_small_production_cloud(tmp_path):
    args = [str(ROOT / "blender_scenes" / "make_production_cloud.py"), "--dims", "32x16x32", "--out", str(tmp_path),
            "--workers", "1"]
    info = json.loads(run_python(args).stdout.strip().splitlines()[-1])
    assert info["dims"] == [32, 16, 32]
    assert 0 < info["active_voxels"] == info["nonzero_voxels"] < info["box_voxels"]
    vdb = tmp_path / "production_cloud_32x16x32" / "production_cloud.vdb"
    assert (tmp_path / "production_cloud_32x16x32" / "production_cloud.blend").is_file()
    mtime = vdb.stat().st_mtime_ns
    again = json.loads(run_python(args).stdout.strip().splitlines()[-1])
    assert again == info and vdb.stat().st_mtime_ns == mtime  # cached: nothing rewritten
