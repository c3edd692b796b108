"""The majorant/control structure built from the sparse grid: conservative bounds
everywhere (filter borders, active tiles, domain masks), the depth cap, the choice of
cell size, and memory that follows the voxels, not the bounding box."""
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
    # A domain (no grid named): nearest reads of a box, no filter border.
    dens = np.zeros((12, 10, 9), np.float32)
    dens[3:9, 2:8, 2:7] = 1.0
    mask = grid_volume(dens, voxel=0.1)
    mask.pop("material")
    mask.update(shader=[{"type": "scatter", "color": (1, 1, 1), "density": 50.0}], padding=0)
    # Half precision: Fp16 leaves (16-bit codes over each leaf's range); bounds from the decoded values.
    half = {f"{k}-half": dict(v, precision="half") for k, v in (("vdb-tiles", vdb), ("smooth", cloud), ("noise", noise))}
    return {"vdb-tiles": vdb, "smooth": cloud, "noise": noise, "mask": mask, **half}


def cells(core, sc):
    c = core.native.majorant_cells(sc)
    return c[:, 0:3], c[:, 3:6], c[:, 6], c[:, 7]


@pytest.mark.parametrize("depth", [1, 4, 8, 16])
def test_lookups_lie_within_cell_bounds(core, tmp_path, depth):
    rng = np.random.default_rng(depth)
    for name, vol in grids(core, tmp_path).items():
        sc = scene([vol], octree_depth=depth)
        lo, hi, dmin, dmax = cells(core, sc)
        assert len(lo) > 0, name
        assert np.all(dmin <= dmax) and np.all(dmin >= 0)
        pts, owner = [], []
        for i in range(len(lo)):
            size = hi[i] - lo[i]
            inside = lo[i] + rng.random((24, 3)) * size
            # Corners and faces, just inside the cell (a cell is half-open: [lo, hi)).
            corners = lo[i] + np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)]) * size * 0.9999
            faces = lo[i] + np.array([[0.5, 0.5, 0], [0.5, 0.5, 0.9999], [0, 0.5, 0.5], [0.9999, 0.5, 0.5]]) * size
            for q in (inside, corners, faces):
                pts.append(q)
                owner.append(np.full(len(q), i))
        pts, owner = np.concatenate(pts).astype(np.float32), np.concatenate(owner)
        v = core.native.lookup(sc, 0, pts)
        tol = 1e-5 * max(1.0, float(dmax.max()))
        bad = (v < dmin[owner] - tol) | (v > dmax[owner] + tol)
        assert not bad.any(), f"{name} depth {depth}: {bad.sum()} lookups outside their cell's bounds"
        # Outside every non-empty cell, lookups read 0.
        box_lo, box_hi = lo.min(0) - 3, hi.max(0) + 3
        q = (box_lo + rng.random((4000, 3)) * (box_hi - box_lo)).astype(np.float32)
        inside = np.zeros(len(q), bool)
        for i in range(len(lo)):
            inside |= np.all((q >= lo[i]) & (q < hi[i]), axis=1)
        assert np.all(core.native.lookup(sc, 0, q[~inside]) == 0), name


def test_tiles_and_constant_interiors_need_no_lookups(core, tmp_path):
    # The tiled block's interior is exact: cells there have dmin == dmax, so a tracker
    # crossing them makes no lookups.
    sc = scene([grids(core, tmp_path)["vdb-tiles"]], octree_depth=16)
    lo, hi, dmin, dmax = cells(core, sc)
    # A cell [lo, hi) reads voxels lo .. hi: inside the block [8, 39] and clear of the
    # random voxels [20, 23] x [10, 13] x [30, 32].
    rand_lo, rand_hi = np.array([20, 10, 30]), np.array([23, 13, 32])
    inner = np.all((lo >= 8) & (hi <= 39), axis=1) & ~np.all((lo <= rand_hi) & (hi >= rand_lo), axis=1)
    assert inner.any()
    assert np.all(dmin[inner] == np.float32(0.7)) and np.all(dmax[inner] == np.float32(0.7))


def test_depth_cap_and_cell_choice(core, tmp_path):
    vol = grids(core, tmp_path)["smooth"]
    sizes = {}
    for cap in (1, 2, 4, 16):
        lo, hi, _, _ = cells(core, scene([vol], octree_depth=cap))
        sizes[cap] = float((hi - lo).max())
    assert sizes[1] >= 24  # one cell spans the grid's power-of-two extent
    assert sizes[2] >= sizes[1] / 2 and sizes[4] >= sizes[1] / 8
    assert sizes[16] < sizes[1]
    # Empty space has no cells at any cap.
    empty = grid_volume(np.zeros((30, 30, 30), np.float32))
    assert len(core.native.majorant_cells(scene([empty], octree_depth=16))) == 0


def test_thin_medium_gets_coarser_cells(core):
    # Where lookups are cheap (optically thin), extra cell steps do not pay; in a thick
    # smooth medium, finer cells save lookups.
    x = np.linspace(-1, 1, 64)
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    smooth = np.clip(1 - r, 0, None).astype(np.float32)
    thin = grid_volume(smooth, voxel=0.01, material={"density": 0.1, "color": (1, 1, 1)})
    thick = dict(thin, material={"density": 500.0, "color": (1, 1, 1)})
    n_thin = len(core.native.majorant_cells(scene([thin], octree_depth=16)))
    n_thick = len(core.native.majorant_cells(scene([thick], octree_depth=16)))
    assert n_thin < n_thick


def blob(rng, n=24):
    x = np.linspace(-1, 1, n)
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    return (np.clip(1 - r, 0, None) * (0.5 + rng.random((n, n, n)))).astype(np.float32)


def test_memory_follows_the_voxels_not_the_box(core, tmp_path):
    # Two small blobs 2000 voxels apart in one grid cost about two blobs, not their box.
    rng = np.random.default_rng(1)
    a, b = blob(rng), blob(rng)
    one = np.zeros((24, 24, 24), np.float32)
    one[:] = a
    two = np.zeros((2024, 24, 24), np.float32)
    two[:24], two[2000:] = a, b
    plans = {}
    for name, arr in (("one", one), ("two", two)):
        p = tmp_path / f"{name}.vdb"
        core.native.write_vdb(str(p), {"density": arr}, np.diag([0.01, 0.01, 0.01, 1.0]))
        vol = {"name": name, "filepath": str(p), "grid": "density", "material": {"density": 10.0, "color": (1, 1, 1)}}
        plans[name] = core.Session(scene([vol])).plan
    one, two = plans["one"], plans["two"]
    assert two["grid_bytes"] <= 1.5 * 2 * one["grid_bytes"], (one, two)
    # The box of the two is ~85x larger than two blobs: the structure must not follow it.
    assert two["majorant_bytes"] <= 2 * one["majorant_bytes"] + 16384, (one, two)
    assert two["majorant_bytes"] <= 0.25 * two["grid_bytes"] + 16384, (one, two)


def test_instances_share_one_grid(core, tmp_path):
    # Ten volumes reading one grid of one file hold it once (one load, one structure).
    rng = np.random.default_rng(2)
    p = tmp_path / "shared.vdb"
    core.native.write_vdb(str(p), {"density": blob(rng, 32)}, np.diag([0.02, 0.02, 0.02, 1.0]))
    vols = []
    for i in range(10):
        m = np.diag([1.0, 1.0, 1.0, 1.0])
        m[0, 3] = 0.1 * i
        vols.append({"name": f"inst{i}", "filepath": str(p), "grid": "density", "matrix": m,
                     "material": {"density": 10.0, "color": (1, 1, 1)}})
    single = core.Session(scene(vols[:1])).plan
    before = core.native.grid_cache()
    s = core.Session(scene(vols))
    after = core.native.grid_cache()
    assert s.plan["grids"] == 1
    assert s.plan["grid_bytes"] == single["grid_bytes"]
    assert s.plan["majorant_bytes"] == single["majorant_bytes"]
    assert after["loads"] - before["loads"] <= 1


def test_constant_interior_delta_reads_every_collision_decomposition_none(core, tmp_path):
    # Delta tracking reads the grid at every tentative collision, exact cells or not (as
    # the method is defined); decomposition tracking's control covers an exact cell whole,
    # so crossing the tiled block's constant interior it reads nothing.
    vol = grids(core, tmp_path)["vdb-tiles"]  # dense enough that the cells resolve the block
    o, d = (0.8, 1.2, 1.0), (1.0, 0.0, 0.0)  # index x 16 .. 32 at y 24, z 20: inside [8, 39], clear of the noise
    out = {}
    for method in ("delta", "decomposition"):
        sc = scene([vol], octree_depth=16, method=method)
        r = core.native.sample_free_paths(sc, o, d, 0.0, 0.8, n=4000, seed=5)
        out[method] = r["stats"]
    dl = out["delta"]
    assert dl["real_collisions"] > 500
    assert dl["lookups"] == dl["real_collisions"] + dl["null_collisions"]
    assert out["decomposition"]["real_collisions"] > 500 and out["decomposition"]["lookups"] == 0
