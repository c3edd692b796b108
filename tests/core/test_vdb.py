"""Reading VDB files with OpenVDB: round trips, active tiles, bad files."""
import re
from pathlib import Path

import numpy as np
import pytest
from scenes import grid_volume, scene


def vdb_volume(path, matrix=None, grid="density", material=None):
    return {"name": "v", "filepath": str(path), "grid": grid, "matrix": matrix if matrix is not None else np.eye(4),
            "material": material or {"density": 2.0, "color": (1, 1, 1)}}


def test_write_and_list(core, tmp_path):
    a = np.zeros((10, 8, 6), np.float32)
    a[2:5, 3:6, 1:4] = 0.5
    p = tmp_path / "a.vdb"
    core.native.write_vdb(str(p), {"density": a, "temperature": a * 2}, np.eye(4))
    grids = {g["name"]: g for g in core.native.list_grids(str(p))}
    assert set(grids) == {"density", "temperature"}
    assert grids["density"]["type"] == "float"
    assert grids["density"]["active_voxels"] == 27
    assert grids["density"]["bbox_min"] == (2, 3, 1) and grids["density"]["bbox_max"] == (4, 5, 3)


def test_file_matches_array_exactly(core, tmp_path):
    # The same grid from a VDB file and from an array gives the same estimates,
    # including the file's index->world transform composed with the object matrix.
    rng = np.random.default_rng(2)
    a = rng.random((12, 9, 7)).astype(np.float32)
    vol = grid_volume(a, voxel=0.1, material={"density": 2.0, "color": (1, 1, 1)})
    p = tmp_path / "r.vdb"
    idx = np.asarray(vol["index_to_world"])
    obj = np.eye(4)
    obj[:3, 3] = (0.3, -0.2, 0.1)
    obj[:3, :3] = np.diag([1.0, 2.0, 0.5])
    core.native.write_vdb(str(p), {"density": a}, idx)
    vol_world = dict(vol, index_to_world=obj @ idx)
    o, d = (-2, -0.3, 0.05), (1, 0.1, 0.02)
    from_array = core.native.estimate(scene([vol_world]), o, d, 0, 10, "ratio", 0, 2000, 1)[:, 0]
    from_file = core.native.estimate(scene([vdb_volume(p, matrix=obj)]), o, d, 0, 10, "ratio", 0, 2000, 1)[:, 0]
    # Same random streams; only float rounding of the composed transforms differs.
    np.testing.assert_allclose(from_array, from_file, rtol=1e-4, atol=1e-6)
    assert from_file.mean() < 0.99


def test_read_grid_returns_the_written_values_over_their_box(core, tmp_path):
    """read_grid (the smoke cache reader's): a scalar and a vector grid come back over their
    active box, exactly, with the box's first index and the file's own transform."""
    rng = np.random.default_rng(3)
    a = np.zeros((9, 7, 6), np.float32)
    a[2:8, 1:6, 3:5] = rng.uniform(0.1, 2.0, (6, 5, 2))
    v = np.zeros((9, 7, 6, 3), np.float32)
    v[1:4, 2:3, 0:6] = rng.uniform(0.1, 1.0, (3, 1, 6, 3))
    xf = [[0.5, 0, 0, 1.0], [0, 0.25, 0, -2.0], [0, 0, 2.0, 0.5], [0, 0, 0, 1]]
    path = str(tmp_path / "g.vdb")
    core.native.write_vdb(path, {"density": a, "color": v}, xf)
    got = core.native.read_grid(path, "density")
    assert tuple(got["index_min"]) == (2, 1, 3)
    np.testing.assert_array_equal(got["array"], a[2:8, 1:6, 3:5])
    np.testing.assert_allclose(np.array(got["index_to_file"]), xf, rtol=1e-6)
    got = core.native.read_grid(path, "color")
    assert tuple(got["index_min"]) == (1, 2, 0) and got["array"].shape == (3, 1, 6, 3)
    np.testing.assert_array_equal(got["array"], v[1:4, 2:3, 0:6])
    with pytest.raises(RuntimeError, match="flame"):
        core.native.read_grid(path, "flame")


def test_active_tiles_are_read(core, tmp_path):
    # A large constant block becomes active tiles in the VDB tree (not leaf voxels).
    a = np.zeros((40, 40, 40), np.float32)
    a[:32, :32, :32] = 1.0
    p = tmp_path / "tiles.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.eye(4) * [0.1, 0.1, 0.1, 1])
    g = core.native.list_grids(str(p))[0]
    assert g["active_voxels"] == 32 ** 3
    vol = vdb_volume(p, material={"density": 1.0, "color": (1, 1, 1)})
    # Along x through the block interior: tau = 1.0 * 32 voxels * 0.1 (ramps included).
    t = core.native.estimate(scene([vol]), (-1, 1.55, 1.55), (1, 0, 0), 0, 10, "ratio", 0, 20000, 1)[:, 0]
    se = t.std(ddof=1) / np.sqrt(t.size)
    assert abs(t.mean() - np.exp(-3.2)) < 4 * se + 1e-6


def test_nan_voxels_become_zero_with_warning(core, tmp_path):
    a = np.ones((6, 6, 6), np.float32)
    a[2, 2, 2] = np.nan
    a[3, 3, 3] = np.inf
    p = tmp_path / "nan.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.eye(4))
    s = core.Session(scene([vdb_volume(p)], res=(8, 8), world=(1, 1, 1)))
    assert any("NaN/Inf" in w and "2 " in w for w in s.warnings)
    s.start()
    s.wait()
    assert np.isfinite(s.image()).all()


def one_error(core, desc, pattern):
    """A bad volume is left out with one message naming it (the frame still renders)."""
    s = core.Session(desc)
    assert len(s.errors) == 1 and re.search(pattern, s.errors[0]), s.errors
    assert s.errors[0].startswith("volume ")


def test_missing_file(core, tmp_path):
    one_error(core, scene([vdb_volume(tmp_path / "nope.vdb")]), "not found")


def test_corrupt_file(core, tmp_path):
    p = tmp_path / "bad.vdb"
    p.write_bytes(b"this is not a vdb file" * 50)
    one_error(core, scene([vdb_volume(p)]), "cannot read VDB")


def test_truncated_file(core, tmp_path):
    a = np.random.default_rng(0).random((20, 20, 20)).astype(np.float32)
    p = tmp_path / "t.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.eye(4))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    one_error(core, scene([vdb_volume(p)]), "cannot read")


def test_missing_grid_lists_available(core, tmp_path):
    p = tmp_path / "g.vdb"
    core.native.write_vdb(str(p), {"smoke": np.ones((4, 4, 4), np.float32)}, np.eye(4))
    one_error(core, scene([vdb_volume(p)]), r"grid 'density' not found.*smoke")


def test_nan_in_array_becomes_zero_with_warning(core):
    a = np.ones((6, 6, 6), np.float32)
    a[1, 2, 3] = np.nan
    s = core.Session(scene([grid_volume(a)], res=(8, 8), world=(1, 1, 1)))
    assert any("1 NaN/Inf" in w for w in s.warnings)



def test_half_precision_reads_within_its_quantisation_in_half_the_bytes(core, tmp_path):
    # Volume > Render > Precision = Half (Blender's default) holds a scalar grid as NanoVDB
    # Fp16, as Cycles does: a leaf stores 16-bit codes over its own [min, max], so a voxel
    # reads within one code step (range / 65535) of its float value, and so does a
    # trilinear lookup (a convex mix of 8 voxels). Each leaf saves 512 * 2 bytes.
    rng = np.random.default_rng(7)
    a = (rng.random((40, 32, 24)) * 3.0).astype(np.float32)
    p = tmp_path / "h.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.diag([0.1, 0.1, 0.1, 1.0]))
    full, half = scene([vdb_volume(p)]), scene([dict(vdb_volume(p), precision="half")])
    pts = (rng.random((20000, 3)) * [40, 32, 24] - 0.5).astype(np.float32)
    vf, vh = core.native.lookup(full, 0, pts), core.native.lookup(half, 0, pts)
    step = float(a.max() - a.min()) / 65535
    assert np.abs(vh - vf).max() <= step + 4 * np.finfo(np.float32).eps * float(a.max())
    assert np.abs(vh - vf).max() > 0  # the half grid is quantised: not the float grid again
    # At voxel centres, the float grid reads the file's values exactly.
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in a.shape], indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_array_equal(core.native.lookup(full, 0, ijk.astype(np.float32)), a.reshape(-1))
    leaves = np.prod([-(-n // 8) for n in a.shape])
    bf, bh = core.Session(full).plan["grid_bytes"], core.Session(half).plan["grid_bytes"]
    assert bf - bh >= 1024 * leaves, (bf, bh, leaves)


def test_precision_keeps_two_grids_and_names_bad_values(core, tmp_path):
    # One file's grid at both precisions is two grids in the cache (not the first one served
    # for both); "variable" (NanoVDB FpN) is held at half with a warning; a typo is an error.
    a = np.random.default_rng(8).random((16, 16, 16)).astype(np.float32)
    p = tmp_path / "two.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.eye(4))
    s = core.Session(scene([vdb_volume(p), dict(vdb_volume(p), precision="half")]))
    assert s.plan["grids"] == 2 and not s.warnings
    s = core.Session(scene([dict(vdb_volume(p), precision="variable")]))
    assert any("Variable precision" in w and "Half" in w for w in s.warnings), s.warnings
    with pytest.raises(RuntimeError, match=r"volumes\[0\]\.precision: .*'hlaf'.*did you mean 'half'"):
        core.Session(scene([dict(vdb_volume(p), precision="hlaf")]))


def _thp_mode():
    try:
        text = open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return "never"
    return text.split("[", 1)[1].split("]", 1)[0] if "[" in text else "never"


@pytest.mark.parametrize("source", ["file", "array"])
def test_large_grids_sit_on_huge_pages_where_the_kernel_grants_them(core, tmp_path, source):
    """A grid of several MB (from a VDB file, through the reader's memfd; from an array) is
    copied into memory advised for transparent huge pages: the tracker's lookups out of cache
    then miss the TLB far less. The plan reports how much of the grid the kernel put on 2 MB
    pages; with huge pages off it must say none, and the grid reads the same either way."""
    a = np.random.default_rng(11).uniform(0.5, 1.0, (128, 96, 96)).astype(np.float32)  # about 4.9 MB as NanoVDB
    if source == "file":
        p = tmp_path / "big.vdb"
        core.native.write_vdb(str(p), {"density": a}, np.eye(4))
        desc = scene([vdb_volume(p)])
    else:
        desc = scene([grid_volume(a, voxel=1.0, material={"density": 2.0, "color": (1, 1, 1)})])
    plan = core.Session(desc).plan
    assert plan["grid_bytes"] >= 4 << 20, plan["grid_bytes"]
    huge = plan["grid_huge_page_bytes"]
    assert 0 <= huge <= plan["grid_bytes"] + (2 << 20)
    if _thp_mode() == "never":
        assert huge == 0
    else:
        # Whole 2 MB pages inside the grid's bytes: at least one (compaction may refuse some).
        assert huge >= 2 << 20, (huge, plan["grid_bytes"], _thp_mode())
    ijk = np.array([[5, 7, 9], [100, 50, 60], [127, 95, 95]], np.float32)
    if source == "file":
        np.testing.assert_array_equal(core.native.lookup(desc, 0, ijk), a[tuple(ijk.astype(int).T)])


def _converter_cases(core, tmp_path):
    """(file, grid) pairs covering what the OpenVDB -> NanoVDB conversion meets: leaves of
    varied values, active tiles in lower and upper internal nodes (a 160^3 constant block holds
    a whole 128^3 upper-node entry), a leaf of one value with mixed activity (NaN voxels set
    to 0 beside inactive zeros), a vector grid with tiles, an int32 grid, an empty grid, and
    the shipped scenes' grids."""
    rng = np.random.default_rng(5)
    a = np.zeros((200, 170, 180), np.float32)
    a[:160, :160, :160] = 0.75
    a[170:190, 3:40, 100:171] = rng.random((20, 37, 71)).astype(np.float32) + 0.01
    a[192:196, 160:168, 0:8] = np.nan
    v = np.zeros((40, 40, 40, 3), np.float32)
    v[:16, :16, :16] = (0.25, 0.5, 1.0)
    v[20:30, 5:9, 30:39] = rng.random((10, 4, 9, 3))
    p = tmp_path / "conv.vdb"
    core.native.write_vdb(str(p), {"density": a, "empty": np.zeros_like(a)}, np.diag([0.01, 0.02, 0.01, 1.0]))
    pv = tmp_path / "vec.vdb"
    core.native.write_vdb(str(pv), {"color": v}, np.eye(4))
    ints = np.zeros((24, 8, 8), np.int32)
    ints[2:20, 2:6, 2:6] = 3
    pi = tmp_path / "int.vdb"
    core.native.write_vdb(str(pi), {"density": ints.view(np.float32)}, np.eye(4))
    pi.write_bytes(pi.read_bytes().replace(b"Tree_float_5_4_3", b"Tree_int32_5_4_3"))
    cases = [(p, "density"), (p, "empty"), (pv, "color"), (pi, "density")]
    shipped = Path(__file__).resolve().parents[2] / "blender_scenes" / "generated"
    cases += [(f, g["name"]) for f in sorted(shipped.glob("*.vdb")) for g in core.native.list_grids(str(f))]
    return cases


@pytest.mark.parametrize("precision", ["full", "half"])
def test_nanovdb_conversion_is_nanovdbs_own_byte_for_byte(core, tmp_path, precision):
    # Nimbus writes NanoVDB leaf by leaf, freeing the OpenVDB leaves as it goes (the reader's
    # peak memory); the result must be the grid NanoVDB's own converter makes, every byte.
    cases = _converter_cases(core, tmp_path)
    assert len(cases) >= 8
    for path, grid in cases:
        r = core.native.vdb_to_nano_check(str(path), grid, precision)
        assert r["bytes"] == r["reference_bytes"] > 0, (path.name, grid, r)
        assert r["differing_bytes"] == 0 and r["first_difference"] == -1, (path.name, grid, r)
