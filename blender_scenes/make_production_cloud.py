"""Writes a generated production-size cumulus cloud (VDB + .blend) for the benchmark's
Scale section: make_scenes.py's cumulus (blobs eroded by fbm noise) on a large grid,
under the shipped cloud's sun and sky. Not committed; cached under bench/cache/.

    .venv/bin/python blender_scenes/make_production_cloud.py [--dims 1024x512x1024] [--out DIR]
                                                             [--workers N] [--force]

The default grid is 1024x512x1024 voxels (x, y, z) with about 1.2e8 active voxels. The
density is generated in slabs along x (one slab of float64 temporaries per worker) into
one dense float32 array of the whole box (2.1 GB at the default size: Nimbus' VDB writer
takes a dense array), which the writer turns into a sparse grid: zero voxels stay inactive,
so the grid's active voxels are the cloud's. A second run with the same generator version
and size does nothing. Prints one JSON line with the paths and the active-voxel count.
"""
import argparse
import hashlib
import inspect
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "addon"))
import make_scenes  # noqa: E402
from nimbus.bench import parse_dims  # noqa: E402  (one parser for --dims and the bench's --scale-dims)

VERSION = "1"  # bump when the cloud or its scene changes
DEFAULT_DIMS = (1024, 512, 1024)
DEFAULT_OUT = REPO / "bench" / "cache"
SEED = 7
EXTENT_X = 3.0  # world size along x: every size of the cloud looks the same
SLAB = 16  # x planes per slab
# Larger blobs than the shipped cloud's: a cloud bank that fills about a fifth of its box.
BLOBS = [(0.0, 0.0, -0.05, 0.85), (0.5, 0.1, 0.0, 0.65), (-0.5, -0.1, 0.0, 0.65), (0.2, -0.2, 0.35, 0.6),
         (-0.25, 0.25, 0.3, 0.55), (0.7, 0.0, -0.15, 0.5), (-0.7, 0.1, -0.15, 0.5)]
MATERIAL = {"density": 18.0, "color": (0.98, 0.98, 0.98), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.5}
CAMERA = {"location": (0.0, -6.5, 0.3), "rotation": (np.radians(88), 0, 0), "data": {"lens": 50}}
RES = (320, 180)


def _key(dims, funcs, extra):
    h = hashlib.sha256(VERSION.encode())
    for f in funcs:
        h.update(inspect.getsource(f).encode())
    h.update(repr((tuple(dims),) + extra).encode())
    return h.hexdigest()[:16]


def vdb_key(dims):
    """The grid's version: this file's settings and make_scenes' density code."""
    return _key(dims, (make_scenes._upsample, make_scenes._slab_shape, make_scenes.fbm, make_scenes.cumulus),
                (SEED, EXTENT_X, BLOBS))


def blend_key(dims):
    """The .blend's version (a new camera does not regenerate the grid)."""
    return _key(dims, (make_scenes.build_blend,), (MATERIAL, CAMERA, RES, make_scenes.SUN, make_scenes.SKY))


def paths(dims, out=DEFAULT_OUT):
    d = Path(out) / f"production_cloud_{dims[0]}x{dims[1]}x{dims[2]}"
    return {"dir": d, "vdb": d / "production_cloud.vdb", "blend": d / "production_cloud.blend",
            "info": d / "production_cloud.json"}


def _info(dims, out):
    p = paths(dims, out)
    try:
        info = json.loads(p["info"].read_text())
    except (OSError, ValueError):
        return None
    return info if info.get("vdb_key") == vdb_key(dims) and p["vdb"].is_file() else None


def cached(dims, out=DEFAULT_OUT):
    """The info of a cloud (grid and .blend) already written by this generator version, else None."""
    info = _info(dims, out)
    ok = info is not None and info.get("blend_key") == blend_key(dims) and paths(dims, out)["blend"].is_file()
    return info if ok else None


def write_blend(dims, out, info):
    p = paths(dims, out)
    make_scenes.build_blend(p["blend"], p["vdb"].name, MATERIAL, CAMERA, RES, make_scenes.SUN, make_scenes.SKY,
                            samples=64, bounces=8)
    info["blend_key"] = blend_key(dims)
    p["info"].write_text(json.dumps(info, indent=1))
    return info


def _slab(job):
    dims, a, b = job
    return a, make_scenes.cumulus(dims, SEED, BLOBS, (a, b))


def generate(dims=DEFAULT_DIMS, out=DEFAULT_OUT, workers=None, force=False, log=print):
    """Writes the cloud unless cached; returns its info (paths, active voxels, sizes, seconds)."""
    dims = tuple(int(n) for n in dims)
    info = None if force else _info(dims, out)
    if info is not None:
        return info if cached(dims, out) else write_blend(dims, out, info)
    key = vdb_key(dims)  # before the minutes of work: the sources it hashes could change meanwhile
    p = paths(dims, out)
    p["dir"].mkdir(parents=True, exist_ok=True)
    p["info"].unlink(missing_ok=True)
    workers = workers or max(1, min(4, multiprocessing.cpu_count()))
    jobs = [(dims, a, min(dims[0], a + SLAB)) for a in range(0, dims[0], SLAB)]
    t0 = time.perf_counter()
    # The pool forks before the big array exists, and before bpy is imported.
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers) as pool:
        dens = np.zeros(dims, np.float32)
        for k, (a, slab) in enumerate(pool.imap_unordered(_slab, jobs)):
            dens[a:a + slab.shape[0]] = slab
            if log and (k + 1) % max(1, len(jobs) // 8) == 0:
                log(f"production cloud {dims[0]}x{dims[1]}x{dims[2]}: {k + 1}/{len(jobs)} slabs")
    t1 = time.perf_counter()
    nonzero = int(np.count_nonzero(dens))
    from nimbus import core
    voxel = EXTENT_X / dims[0]
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = -0.5 * (np.array(dims, float) - 1) * voxel  # centred on the object origin
    core.native.write_vdb(str(p["vdb"]), {"density": dens}, m.tolist())
    dense_bytes = dens.nbytes
    del dens
    t2 = time.perf_counter()
    grids = core.native.list_grids(str(p["vdb"]))
    info = {"vdb_key": key, "version": VERSION, "dims": list(dims), "voxel_size": voxel,
            "active_voxels": int(grids[0]["active_voxels"]), "nonzero_voxels": nonzero,
            "box_voxels": int(np.prod(dims)), "vdb_file_bytes": p["vdb"].stat().st_size,
            "dense_array_bytes": dense_bytes, "generate_seconds": t1 - t0, "write_seconds": t2 - t1,
            "vdb": str(p["vdb"]), "blend": str(p["blend"])}
    return write_blend(dims, out, info)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="make_production_cloud.py")
    ap.add_argument("--dims", type=parse_dims, default=DEFAULT_DIMS, help="grid size XxYxZ (default 1024x512x1024)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder for production_cloud_<dims>/ (default bench/cache)")
    ap.add_argument("--workers", type=int, default=0, help="processes generating slabs (default: cores, at most 4)")
    ap.add_argument("--force", action="store_true", help="regenerate even if cached")
    args = ap.parse_args(argv)
    info = generate(args.dims, args.out, args.workers or None, args.force,
                    log=lambda m: print(f"[scenes] {m}", file=sys.stderr, flush=True))
    print(json.dumps(info), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
