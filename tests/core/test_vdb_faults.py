"""Bad VDB files: one clear error per fault, naming the file (and grid), through the
Python API (`list_grids` and a single-volume Session), and the reader process that
contains faults inside OpenVDB."""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scenes import scene

ROOT = Path(__file__).resolve().parents[2]
NATIVE = ROOT / "native"


def vdb_volume(path, grid="density", material=None):
    return {"name": "v", "filepath": str(path), "grid": grid, "matrix": np.eye(4),
            "material": material or {"density": 2.0, "color": (1, 1, 1)}}


def session_error(core, volume):
    """The one message a single-volume scene gives for the volume: raised, where one bad
    volume fails the scene, or its one entry in Session.errors (prefixed with the volume's
    name, which is dropped here), where the core leaves a bad volume out."""
    try:
        s = core.Session(scene([volume]))
    except RuntimeError as e:
        return str(e)
    errors = list(getattr(s, "errors", []))
    assert len(errors) == 1, errors
    prefix = f"volume '{volume['name']}': "
    return errors[0][len(prefix):] if errors[0].startswith(prefix) else errors[0]


def list_error(core, path):
    with pytest.raises(RuntimeError) as e:
        core.native.list_grids(str(path))
    return str(e.value)


def write(core, path, grids, matrix=None):
    core.native.write_vdb(str(path), grids, np.eye(4) if matrix is None else matrix)
    return path


def blob(core, tmp_path, n=20):
    a = np.random.default_rng(0).random((n, n, n)).astype(np.float32)
    return write(core, tmp_path / "full.vdb", {"density": a, "temperature": a})


def descriptor_start(data):
    """Byte offset of the first grid descriptor: the name 'density' after its uint32 length."""
    return data.index(b"\x07\x00\x00\x00density")


@pytest.mark.parametrize("where", ["header", "descriptor", "grid data", "second grid"])
def test_truncated_file_names_the_fault(core, tmp_path, where):
    full = blob(core, tmp_path)
    data = full.read_bytes()
    first = descriptor_start(data)
    cut = {"header": 20, "descriptor": first + 10, "grid data": first + 200,
           "second grid": len(data) - 100}[where]
    p = tmp_path / "t.vdb"
    p.write_bytes(data[:cut])
    msg = list_error(core, p)
    assert msg.startswith(f"cannot read VDB file '{p}': the file is truncated"), msg
    if where in ("grid data",):
        assert f"grid 'density' ends at byte" in msg and f"the file has {cut} bytes" in msg, msg
    if where == "second grid":
        assert "grid 'temperature'" in msg, msg
    # The same single message from a scene, and OpenVDB never sees the file.
    assert session_error(core, vdb_volume(p)) == msg


def test_random_bytes(core, tmp_path):
    p = tmp_path / "noise.vdb"
    p.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    msg = list_error(core, p)
    assert msg == f"cannot read VDB file '{p}': not a VDB file (it does not start with OpenVDB's magic number)"
    assert session_error(core, vdb_volume(p)) == msg


def test_empty_file(core, tmp_path):
    p = tmp_path / "empty.vdb"
    p.write_bytes(b"")
    assert list_error(core, p) == f"cannot read VDB file '{p}': the file is empty (0 bytes)"
    assert "empty" in session_error(core, vdb_volume(p))


def test_directory_is_not_reported_as_missing(core, tmp_path):
    p = tmp_path / "x.vdb"
    p.mkdir()
    msg = list_error(core, p)
    assert msg == f"cannot read VDB file '{p}': it is a directory, not a file"
    assert "not found" not in session_error(core, vdb_volume(p))


def test_fifo_does_not_hang(tmp_path):
    # Opening a FIFO for reading blocks until a writer appears: a subprocess, so that a
    # regression fails (the timeout only catches that hang) instead of stalling the run.
    p = tmp_path / "pipe.vdb"
    os.mkfifo(p)
    code = ("import sys; from nimbus import core\n"
            "try: core.native.list_grids(sys.argv[1])\n"
            "except RuntimeError as e: print(e)")
    proc = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == f"cannot read VDB file '{p}': it is not a regular file", proc.stderr


def test_missing_file_and_missing_directory(core, tmp_path):
    for p in (tmp_path / "nope.vdb", tmp_path / "no_dir" / "nope.vdb"):
        assert list_error(core, p) == f"VDB file not found: '{p}'"


def test_unknown_format_version(core, tmp_path):
    data = bytearray(blob(core, tmp_path).read_bytes())
    data[8:12] = (300).to_bytes(4, "little")
    p = tmp_path / "future.vdb"
    p.write_bytes(bytes(data))
    assert "file format 300 is newer" in list_error(core, p)


def test_corrupt_offsets(core, tmp_path):
    data = bytearray(blob(core, tmp_path).read_bytes())
    first = descriptor_start(data)
    # name (4+7), type (4+16), instance parent (4+0), then grid_pos: make it point backwards.
    at = first + 11 + 20 + 4
    data[at:at + 8] = (3).to_bytes(8, "little")
    p = tmp_path / "offsets.vdb"
    p.write_bytes(bytes(data))
    msg = list_error(core, p)
    assert msg == f"cannot read VDB file '{p}': the file is corrupt (grid 'density' has invalid offsets)"


def test_missing_grid_lists_the_grids(core, tmp_path):
    p = write(core, tmp_path / "g.vdb", {"smoke": np.ones((4, 4, 4), np.float32),
                                          "heat": np.ones((4, 4, 4), np.float32)})
    msg = session_error(core, vdb_volume(p))
    assert msg == f"grid 'density' not found in '{p}' (grids: smoke, heat)"


def test_vector_grid_as_density(core, tmp_path):
    p = write(core, tmp_path / "vel.vdb", {"vel": np.ones((4, 4, 4, 3), np.float32)})
    assert core.native.list_grids(str(p))[0]["type"] == "vec3s"
    msg = session_error(core, vdb_volume(p, grid="vel"))
    assert re.search(r"grid 'vel' in '.*vel\.vdb' holds vec3s values; a density needs a scalar grid", msg), msg
    assert "not found" not in msg and "reads as 1" not in msg


def test_int32_grid_reads_as_float(core, tmp_path):
    # write_vdb writes float grids only. An int32 tree stores 4-byte values exactly as a
    # float tree does, so a float grid holding the int32 bit patterns, with its type name
    # patched (same length, offsets unchanged), is an int32 grid to OpenVDB.
    ints = np.zeros((8, 8, 8), np.int32)
    ints[2:6, 2:6, 2:6] = 3
    ints[3, 3, 3] = 7
    p = write(core, tmp_path / "i.vdb", {"density": ints.view(np.float32)})
    data = p.read_bytes()
    assert data.count(b"Tree_float_5_4_3") == 1
    p.write_bytes(data.replace(b"Tree_float_5_4_3", b"Tree_int32_5_4_3"))
    assert core.native.list_grids(str(p))[0]["type"] == "int32"
    ref = tmp_path / "f.vdb"
    write(core, ref, {"density": ints.astype(np.float32)})
    o, d = (-1, 3.2, 3.4), (1, 0, 0)
    est = [core.native.estimate(scene([vdb_volume(x)]), o, d, 0, 20, "ratio", 0, 500, 1)[:, 0] for x in (p, ref)]
    # The same random streams over the same values: identical estimates, and the medium is there.
    np.testing.assert_array_equal(est[0], est[1])
    assert est[0].mean() < 0.5


def test_empty_grid_loads_as_nothing(core, tmp_path):
    p = write(core, tmp_path / "e.vdb", {"density": np.zeros((6, 6, 6), np.float32)})
    g = core.native.list_grids(str(p))[0]
    assert g["active_voxels"] == 0
    t = core.native.estimate(scene([vdb_volume(p)]), (-5, 0.5, 0.5), (1, 0, 0), 0, 20, "ratio", 0, 100, 1)[:, 0]
    np.testing.assert_array_equal(t, 1.0)


# ---------------------------------------------------------------- the forked reader

CHECK_SRC = NATIVE / "fuzz" / "contain_check.cpp"


@pytest.fixture(scope="module")
def contain_check(tmp_path_factory):
    """The forked reader's own check (native/fuzz/contain_check.cpp): no OpenVDB, builds in seconds."""
    exe = tmp_path_factory.mktemp("contain") / "contain_check"
    cmd = ["g++", "-std=c++17", "-O1", "-pthread", "-I", str(NATIVE / "src"), str(CHECK_SRC),
           str(NATIVE / "src" / "vdb_loader.cpp"), str(NATIVE / "src" / "grid.cpp"), "-o", str(exe)]  # (PageBytes)
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    return exe


@pytest.mark.parametrize("case", ["segv", "abort", "throw", "bad_alloc", "ok"])
def test_contained_faults_become_errors(contain_check, case):
    proc = subprocess.run([str(contain_check), case], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    expected = {
        "segv": "reading 'x.vdb': OpenVDB crashed reading it (signal 11, Segmentation fault); the file is corrupt "
                "or truncated",
        "abort": "reading 'x.vdb': OpenVDB crashed reading it (signal 6, Aborted); the file is corrupt or truncated",
        "throw": "bad data in 'x.vdb'",
        "bad_alloc": "reading 'x.vdb': out of memory (the file is corrupt or the grid too large)",
        "ok": "ok 12345",
    }[case]
    assert proc.stdout.strip() == expected


def test_contained_read_cancels(contain_check):
    # The child never finishes; a cancel from another thread kills it and throws Cancelled.
    proc = subprocess.run([str(contain_check), "cancel"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("cancelled; child gone"), proc.stdout


# Two inputs libFuzzer found (build.py fuzz) that pass the layout scan and make OpenVDB 10
# itself overflow a heap buffer (io::bloscFromStream copies a block size read from the file
# into a smaller buffer): read in process, one dies of SIGSEGV, the other of glibc's heap
# check (SIGABRT). The reader process turns both into an error naming the file and grid.
@pytest.mark.parametrize("name", ["openvdb_overflow_segv.vdb", "openvdb_overflow_abort.vdb"])
def test_crash_inside_openvdb_becomes_an_error(tmp_path, name):
    p = tmp_path / name
    shutil.copy(Path(__file__).parent / "data" / name, p)
    code = ("import sys; sys.path.insert(0, sys.argv[2])\n"
            "from test_vdb_faults import session_error, vdb_volume; from nimbus import core\n"
            "print('ERROR', session_error(core, vdb_volume(sys.argv[1])))\n")
    # A subprocess: on a build that reads in process, this input kills the interpreter.
    proc = subprocess.run([sys.executable, "-c", code, str(p), str(Path(__file__).parent)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-3000:]}"
    # The overflow's outcome depends on the heap's layout: the child dies of a signal, runs out of
    # memory, or OpenVDB notices the bad size and throws. Each is one error naming grid and file.
    assert proc.stdout.startswith("ERROR cannot read grid 'density' from "), proc.stdout
    assert f"'{p}'" in proc.stdout, proc.stdout
    assert any(k in proc.stdout for k in ("crashed", "out of memory", "Expected to read")), proc.stdout
