"""What a .blend reads from disk, and how a farm node gets it without a shared filesystem.

The driver finds the files (`discover`, run under bpy in its own process: the driver never
imports bpy next to Ray) and ships each through Ray's object store once. A node keeps what
it received in a cache keyed by content hash (`materialize`), so a 200-frame job sends each
file to a node once. A task lays out a job folder of links into that cache and points the
.blend's datablocks at them (`remap`, under bpy again): the task never opens a driver path.

    python -m nimbus.farm.assets SCENE.blend [--frames A-B]   # prints the discovery as JSON
"""
import contextlib
import fcntl
import hashlib
import json
import os
import sys
from pathlib import Path

CACHE_ENV = "NIMBUS_FARM_CACHE"


def cache_root():
    """The node-local cache: $NIMBUS_FARM_CACHE, else ~/.cache/nimbus/farm."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "nimbus" / "farm")
    root.mkdir(parents=True, exist_ok=True)
    return root


def file_digest(path, chunk=1 << 22):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def _locked(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def materialize(digest, fetch, root=None):
    """The cached file of content `digest`, fetched (fetch() -> bytes) only when this node does
    not have it; tasks on one node wait for each other rather than fetch twice.
    Returns (path, bytes fetched now)."""
    root = Path(root or cache_root())
    blob = root / "blobs" / digest
    if blob.is_file():
        return blob, 0
    with _locked(root / "locks" / digest):
        if blob.is_file():
            return blob, 0
        data = fetch()
        if hashlib.sha256(data).hexdigest() != digest:
            raise RuntimeError(f"farm: a shipped file arrived damaged (content hash {digest[:12]}...)")
        blob.parent.mkdir(parents=True, exist_ok=True)
        tmp = blob.with_name(f".{digest}.{os.getpid()}")
        tmp.write_bytes(data)
        tmp.replace(blob)
        return blob, len(data)


def local_path(job_dir, original):
    """Where a driver file lies in a task's job folder: files of one driver folder share one
    local folder under their own names (so a VDB sequence's frame files still follow its
    pattern)."""
    folder = hashlib.sha1(str(Path(original).parent).encode()).hexdigest()[:12]
    return Path(job_dir) / folder / Path(original).name


def link(job_dir, original, blob):
    """Link cached `blob` into the job folder as `original`'s local path; the path."""
    dst = local_path(job_dir, original)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        tmp = dst.with_name(f".{dst.name}.{os.getpid()}")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(blob, tmp)
        tmp.replace(dst)
    return dst


# ---------------------------------------------------------------- under bpy
def discover(blend, frames=None):
    """Open `blend` and list what it reads: {"files": [absolute paths], "remap": [{"kind",
    "name", "file"}] (the datablocks to point at local copies), "problems": [messages for what a
    farm cannot ship], "scene": {frame_current, samples, time_limit, adaptive_threshold}}. `frames` (first, last)
    decides which files of a VDB sequence are needed (default: the current frame)."""
    import bpy

    import nimbus
    nimbus.register()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    first, last = frames or (scene.frame_current, scene.frame_current)
    files, remap, problems = {}, [], []
    for lib in bpy.data.libraries:
        problems.append(f"library '{lib.name}' ({lib.filepath}) is linked: the farm ships no linked .blend; "
                        "render with --shared-fs")
    for vol in bpy.data.volumes:
        if vol.library is not None or not vol.filepath:
            continue
        path = bpy.path.abspath(vol.filepath)
        remap.append({"kind": "volume", "name": vol.name, "file": path})
        if not vol.is_sequence:
            files[path] = True
    for img in bpy.data.images:
        if img.library is not None or img.packed_file is not None or img.source not in ("FILE", "SEQUENCE", "TILED", "MOVIE"):
            continue
        if img.source != "FILE":
            if img.users:
                problems.append(f"image '{img.name}' is a {img.source.lower()}: the farm ships single image files "
                                "only; render with --shared-fs")
            continue
        if img.filepath and img.users:
            path = bpy.path.abspath(img.filepath)
            remap.append({"kind": "image", "name": img.name, "file": path})
            files[path] = True
    sequences = [v for v in bpy.data.volumes if v.is_sequence and v.library is None and v.users]
    if sequences:
        for frame in range(first, last + 1):
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            for vol in sequences:
                grids = vol.evaluated_get(depsgraph).grids
                grids.load()
                if grids.frame_filepath:
                    files[bpy.path.abspath(grids.frame_filepath)] = True
    missing = [p for p in files if not os.path.isfile(p)]
    files = [p for p in files if os.path.isfile(p)]
    # A missing file keeps its driver path on the worker, so the render's own error names it.
    remap = [e for e in remap if e["file"] not in missing]
    ns = scene.nimbus
    return {"files": files, "missing": missing, "remap": remap, "problems": problems,
            "scene": {"frame_current": scene.frame_current, "samples": ns.samples, "time_limit": ns.time_limit,
                      "adaptive_threshold": ns.adaptive_threshold if ns.use_adaptive_sampling else 0.0,
                      "denoise": ns.use_denoising, "denoising_input_passes": ns.denoising_input_passes,
                      "denoising_prefilter": ns.denoising_prefilter}}


def remap(entries, job_dir):
    """Point the open .blend's volumes and images at their copies in `job_dir` (under bpy)."""
    import bpy

    for e in entries:
        block = (bpy.data.volumes if e["kind"] == "volume" else bpy.data.images).get(e["name"])
        if block is not None:
            block.filepath = str(local_path(job_dir, e["file"]))


def main(argv=None):
    import argparse

    p = argparse.ArgumentParser(prog="nimbus.farm.assets")
    p.add_argument("blend")
    p.add_argument("--frames", help="A-B")
    a = p.parse_args(argv)
    frames = tuple(int(x) for x in a.frames.split("-")) if a.frames else None
    out = discover(a.blend, frames)
    print("ASSETS " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)
