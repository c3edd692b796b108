"""The farm's task: render one (frame, sample range) on whichever node Ray picked.

It runs the render in a child process (bpy keeps global state, and a crash there must fail
the task, not the Ray worker). The child dies with the worker (PR_SET_PDEATHSIG), so a
killed worker leaves no render behind and Ray's retry starts from nothing: a range is
merged once, from the one task that returned it."""
import ctypes
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import assets

PR_SET_PDEATHSIG = 1


class SceneError(RuntimeError):
    """The render failed for a reason in the scene (a missing VDB, a bad setting): retrying
    cannot help, so the job fails with this message."""


def _die_with_parent():
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _errors(text):
    """The render's error lines ('Nimbus error: ...', 'nimbus: error: ...'), or its last lines."""
    lines = [ln.strip() for ln in text.splitlines()]
    found = [ln for ln in lines if ln.lower().startswith(("nimbus error:", "nimbus: error:"))]
    return "; ".join(dict.fromkeys(found)) or " / ".join(ln for ln in lines[-5:] if ln)


def _fetch_all(spec, job_dir):
    """The .blend and its files in this node's cache, linked into the job folder. Returns the
    local .blend and the bytes this task had to fetch."""
    import ray

    fetched = 0
    for f in spec["files"]:
        blob, n = assets.materialize(f["hash"], lambda f=f: ray.get(f["ref"][0]))
        assets.link(job_dir, f["path"], blob)
        fetched += n
    b = spec["blend"]
    blob, n = assets.materialize(b["hash"], lambda: ray.get(b["ref"][0]))
    blend = Path(job_dir) / "scene.blend"
    if not blend.exists():
        tmp = blend.with_name(f".scene.{os.getpid()}")
        os.symlink(blob, tmp)
        tmp.replace(blend)
    return blend, fetched + n


def running_key(job, frame, offset):
    return f"nimbus-farm/{job}/running/{frame}/{offset}".encode()


def announce(spec, where):
    """Say in the cluster's key-value store which worker process renders this range (None:
    finished), so tools and tests can find it through Ray (`running`)."""
    from ray.experimental import internal_kv

    key = running_key(spec["job"], spec["frame"], spec["offset"])
    if where is None:
        internal_kv._internal_kv_del(key)
    else:
        internal_kv._internal_kv_put(key, json.dumps(where).encode(), overwrite=True)


def running(job=None):
    """{(job, frame, offset): {"pid", "render_pid", "node"}} of the ranges being rendered now,
    of one job or all (from a process connected to the cluster)."""
    from ray.experimental import internal_kv

    out = {}
    for key in internal_kv._internal_kv_list(f"nimbus-farm/{job or ''}".encode()):
        value = internal_kv._internal_kv_get(key)
        parts = key.decode().split("/")
        if value and len(parts) == 5 and parts[2] == "running":
            out[(parts[1], int(parts[3]), int(parts[4]))] = json.loads(value)
    return out


def forget_running(job):
    """Drop the job's running entries (a driver that died left those of its tasks behind)."""
    from ray.experimental import internal_kv

    for key in internal_kv._internal_kv_list(f"nimbus-farm/{job}/running/".encode()):
        internal_kv._internal_kv_del(key)


def render_range(spec):
    """spec: {"job", "frame", "offset", "spp", "flags" (render flags), "shared_fs", and either
    "blend_path" (shared filesystem) or "blend"/"files"/"remap" (shipped: content hashes and
    object refs, each ref inside a list so Ray fetches it only when asked)}.
    Returns the range's multilayer EXR bytes and what it did."""
    import ray

    t0 = time.perf_counter()
    fetched = 0
    with tempfile.TemporaryDirectory(prefix="nimbus-range-") as tmp:
        tmp = Path(tmp)
        argv = [sys.executable, "-m", "nimbus.farm.worker"]
        if spec["shared_fs"]:
            blend = spec["blend_path"]
        else:
            job_dir = assets.cache_root() / "jobs" / spec["job"]
            blend, fetched = _fetch_all(spec, job_dir)
            remap = tmp / "remap.json"
            remap.write_text(json.dumps({"job_dir": str(job_dir), "entries": spec["remap"]}))
            argv += ["--remap", str(remap)]
        # (--frames puts the frame number in place of the '#'s, zero-padded to four digits at least)
        out, stats = tmp / f"range_{spec['frame']:04d}.exr", tmp / "range.json"
        argv += ["--", str(blend), *spec["flags"], "--spp", str(spec["spp"]), "--sample-offset", str(spec["offset"]),
                 "--frames", f"{spec['frame']}-{spec['frame']}", "--multilayer", "--out", str(tmp / "range_####.exr"),
                 "--stats", str(stats)]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=_die_with_parent)
        announce(spec, {"pid": os.getpid(), "render_pid": proc.pid, "node": ray.get_runtime_context().get_node_id()})
        stdout, stderr = proc.communicate()
        announce(spec, None)
        where = f"frame {spec['frame']}, samples [{spec['offset']}, {spec['offset'] + spec['spp']})"
        if proc.returncode != 0 or not out.is_file():
            raise SceneError(f"{where}: {_errors(stderr + stdout) or f'render exit {proc.returncode}'}")
        rec = json.loads(stats.read_text())
        return {"exr": out.read_bytes(), "frame": spec["frame"], "offset": spec["offset"], "spp": spec["spp"],
                "lookups": rec["lookups"], "method": rec["method"], "render_seconds": rec["seconds"],
                "warnings": rec.get("warnings", []), "node": ray.get_runtime_context().get_node_id(),
                "pid": os.getpid(), "fetched_bytes": fetched, "task_seconds": time.perf_counter() - t0}
