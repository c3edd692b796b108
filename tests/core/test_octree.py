"""The majorant/control hierarchy: conservative bounds everywhere, depth cap,
adaptive refinement."""
import numpy as np
import pytest
from scenes import grid_volume, scene, smooth_random


def grids(core, tmp_path):
    rng = np.random.default_rng(3)
    tiles = np.zeros((48, 40, 40), np.float32)
    tiles[8:40, 8:40, 8:40] = 0.7  # aligned constant block: stored as active tiles in the VDB
    tiles[20:24, 10:14, 30:33] = rng.random((4, 4, 3))
    p = tmp_path / "tiles.vdb"
    core.native.write_vdb(str(p), {"density": tiles}, np.diag([0.05, 0.05, 0.05, 1.0]))
    info = core.native.list_grids(str(p))[0]
    assert info["active_voxels"] == np.count_nonzero(tiles)
    vdb = {"name": "tiles", "filepath": str(p), "grid": "density", "material": {"density": 40.0, "color": (1, 1, 1)}}
    cloud = grid_volume(smooth_random(), voxel=0.05, material={"density": 60.0, "color": (1, 1, 1)})
    noise = grid_volume(rng.random((17, 9, 13)).astype(np.float32) - 0.2, voxel=0.3,  # negative voxels too
                        material={"density": 5.0, "color": (1, 1, 1)})
    return {"vdb-tiles": vdb, "smooth": cloud, "noise": noise}


@pytest.mark.parametrize("depth", [1, 4, 8, 16])
def test_lookups_lie_within_node_bounds(core, tmp_path, depth):
    rng = np.random.default_rng(depth)
    for name, vol in grids(core, tmp_path).items():
        sc = scene([vol], octree_depth=depth)
        leaves = core.native.octree_leaves(sc)
        lo, hi, dmin, dmax = leaves[:, 0:3], leaves[:, 3:6], leaves[:, 6], leaves[:, 7]
        assert np.all(dmin <= dmax) and np.all(dmin >= 0)
        if depth == 1:
            assert len(leaves) == 1
        pts, owner = [], []
        for i in range(len(leaves)):
            size = hi[i] - lo[i]
            inside = lo[i] + rng.random((24, 3)) * size
            corners = lo[i] + np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]) * size
            faces = lo[i] + np.array([[0.5, 0.5, 0], [0.5, 0.5, 1], [0, 0.5, 0.5], [1, 0.5, 0.5]]) * size
            for q in (inside, corners, faces):
                pts.append(q)
                owner.append(np.full(len(q), i))
        pts, owner = np.concatenate(pts).astype(np.float32), np.concatenate(owner)
        v = core.native.lookup(sc, 0, pts)
        tol = 1e-5 * max(1.0, float(dmax.max()))
        bad = (v < dmin[owner] - tol) | (v > dmax[owner] + tol)
        assert not bad.any(), f"{name} depth {depth}: {bad.sum()} lookups outside their node's bounds"


def test_depth_cap_and_refinement(core, tmp_path):
    vol = grids(core, tmp_path)["smooth"]
    depths = {}
    for cap in (1, 2, 4, 8, 16):
        s = core.Session(scene([vol], octree_depth=cap))
        info = s.plan["volumes"][0]
        d = int(info.split("depth ")[1].rstrip(")"))
        assert d <= cap
        depths[cap] = (d, len(core.native.octree_leaves(scene([vol], octree_depth=cap))))
    assert depths[1] == (1, 1)
    assert depths[8][1] > depths[2][1]
    # Adaptive: the tree stops where splitting no longer pays, far below a full octree.
    assert depths[16][1] < 8 ** 7
    # Empty space is not refined: an all-zero grid stays one leaf at any cap.
    empty = grid_volume(np.zeros((30, 30, 30), np.float32))
    assert len(core.native.octree_leaves(scene([empty], octree_depth=16))) == 1


def test_thin_medium_is_not_refined(core):
    # Where lookups are cheap (optically thin), extra node visits do not pay.
    rng = np.random.default_rng(0)
    thin = grid_volume(rng.random((32, 32, 32)).astype(np.float32), voxel=0.01,
                       material={"density": 0.1, "color": (1, 1, 1)})
    thick = dict(thin, material={"density": 500.0, "color": (1, 1, 1)})
    n_thin = len(core.native.octree_leaves(scene([thin], octree_depth=16)))
    n_thick = len(core.native.octree_leaves(scene([thick], octree_depth=16)))
    assert n_thin < n_thick
