"""The benchmark's Farm section (issue 13), called by nimbus.bench: throughput of two workers
over one, the per-task overhead, and the bytes a multi-frame job ships to a node.

Each run is the real command (`python -m nimbus.farm --address ...`) against a warm cluster
started here (`ray start --head`), timed from the driver's start to its exit: the driver's
start, reading the scene, shipping, every task's Blender start, scene load and build, the
render, the transfer back and the merge are all inside."""
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
RAY = Path(sys.executable).with_name("ray")
PROFILES = {
    # scene, resolution, ranges per job, samples per range; the shipping job's frames and scene
    # (another VDB than the throughput job's: it runs on the same cluster, whose node cache
    # must not hold its files yet)
    "full": {"scene": "cloud", "res": (160, 90), "ranges": 16, "range_spp": 64, "frames": 10, "frames_scene": "fog"},
    "quick": {"scene": "cloud", "res": (48, 27), "ranges": 2, "range_spp": 8, "frames": 2, "frames_scene": "fog"},
}
THROUGHPUT_TARGET = 1.8  # two workers over one


def _env(cache):
    addon = str(REPO / "addon")
    return dict(os.environ, NIMBUS_FARM_CACHE=str(cache),
                PYTHONPATH=os.pathsep.join(filter(None, [addon, os.environ.get("PYTHONPATH")])))


@contextlib.contextmanager
def cluster(cpus, cache):
    """A local Ray head of `cpus` CPUs on 127.0.0.1 (its address), stopped on exit. The port is
    a free one picked by binding it, which another process can take before Ray does: a start
    that fails is tried again on a fresh port, and the last failure's output is raised.

    Ray's token authentication is on by default, and `ray start` refuses to start without a
    token: one is made in Ray's own place (~/.ray/auth_token) if there is none, as
    `ray get-auth-token --generate` does, so that the drivers and workers here find it."""
    proc = subprocess.run([RAY, "get-auth-token", "--generate"], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"`ray get-auth-token --generate` failed ({proc.returncode}): {proc.stderr[-3000:]}")
    for _ in range(3):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        proc = subprocess.run([RAY, "start", "--head", f"--port={port}", f"--num-cpus={cpus}",
                               "--include-dashboard=false", "--node-ip-address=127.0.0.1", "--disable-usage-stats"],
                              capture_output=True, text=True, env=_env(cache), timeout=300)
        if proc.returncode == 0:
            break
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=300)
    else:
        raise RuntimeError(f"`ray start --head` failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n"
                           f"{proc.stderr[-3000:]}")
    try:
        time.sleep(1.0)  # (let the raylet settle before the clock starts)
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=300)


def farm_run(address, cache, out_dir, args):
    """(wall seconds, the driver's --stats) of one farm command."""
    stats = Path(out_dir) / "stats.json"
    argv = [sys.executable, "-m", "nimbus.farm", *map(str, args), "--address", address,
            "--out", str(Path(out_dir) / "farm_####.exr"), "--stats", str(stats)]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, env=_env(cache), cwd=REPO, timeout=3600)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"farm run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall, json.loads(stats.read_text())


def farm_section(profile, log=print):
    p = PROFILES[profile]
    res = f"{p['res'][0]}x{p['res'][1]}"
    job = [p["scene"], "--res", res, "--threads", 1, "--chunks", p["ranges"], "--spp", p["ranges"] * p["range_spp"]]
    out = {"scene": p["scene"], "res": list(p["res"]), "ranges": p["ranges"], "range_spp": p["range_spp"],
           "threads_per_worker": 1, "runs": {}}
    with tempfile.TemporaryDirectory(prefix="nimbus-farm-bench-") as tmp:
        tmp = Path(tmp)
        for workers in (1, 2):
            log(f"farm: {p['ranges']} ranges of {p['range_spp']} spp on {workers} worker(s)")
            # Each run a cluster with a node cache of its own (the cache is the workers', set when the
            # cluster starts): both ship the same files. The frames job shares the second cluster:
            # its scene's files are not in that cache yet.
            cache = tmp / f"cache{workers}"
            with cluster(workers, cache) as address:
                wall, st = farm_run(address, cache, tmp / f"out{workers}", job)
                if workers == 2:
                    log(f"farm: a {p['frames']}-frame job over one VDB")
                    _, fst = farm_run(address, cache, tmp / "frames",
                                      [p["frames_scene"], "--res", "32x18", "--threads", 1, "--chunks", 1, "--spp", 1,
                                       "--frames", f"1-{p['frames']}"])
            recs = st["records"]
            out["runs"][str(workers)] = {
                "wall_seconds": wall, "tasks": st["tasks"],
                "samples_per_second": p["ranges"] * p["range_spp"] * p["res"][0] * p["res"][1] / wall,
                "task_seconds": [r["task_seconds"] for r in recs],
                "render_seconds": [r["render_seconds"] for r in recs],
                "merge_seconds": sum(st["merge_seconds"].values()),
                "pids": len({r["pid"] for r in recs})}
        one, two = out["runs"]["1"], out["runs"]["2"]
        out["throughput_ratio"] = one["wall_seconds"] / two["wall_seconds"]
        task = sum(one["task_seconds"]) / len(one["task_seconds"])
        render = sum(one["render_seconds"]) / len(one["render_seconds"])
        out["task_overhead_seconds"] = task - render
        out["task_overhead_share"] = (task - render) / task
        out["driver_overhead_seconds"] = one["wall_seconds"] - sum(one["task_seconds"])
        out["frames_job"] = {"scene": p["frames_scene"], "frames": p["frames"], "tasks": fst["tasks"],
                             "files_bytes": fst["shipped_bytes"],
                             "fetched_bytes_per_node": fst["fetched_bytes_per_node"]}
    return out


def farm_targets(r):
    f = r["frames_job"]
    per_node = list(f["fetched_bytes_per_node"].values())
    return [
        (f"Farm: throughput with 2 workers over 1 >= {THROUGHPUT_TARGET}x (each worker --threads 1, {r['ranges']} "
         f"ranges of {r['range_spp']} spp, all overhead included; measured {r['throughput_ratio']:.2f}x)",
         r["throughput_ratio"] >= THROUGHPUT_TARGET),
        (f"Farm: a {f['frames']}-frame job over one VDB sends each file once per node (measured "
         f"{', '.join(f'{b / 1e6:.2f} MB' for b in per_node)} per node for {f['files_bytes'] / 1e6:.2f} MB of files)",
         all(b == f["files_bytes"] for b in per_node)),
    ]


def farm_report(r, base):
    one, two = r["runs"]["1"], r["runs"]["2"]
    f = r["frames_job"]
    row = lambda n, x: (f"| {n} | {x['wall_seconds']:.1f} s | {x['samples_per_second'] / 1e3:,.0f} k | "  # noqa: E731
                        f"{x['tasks']} | {x['pids']} | {x['merge_seconds']:.3f} s |")
    return [
        "## Farm", "", f"Command: `{base} --sections farm`", "",
        f"`python3 build.py farm {r['scene']} --res {r['res'][0]}x{r['res'][1]} --threads 1 --chunks {r['ranges']} "
        f"--spp {r['ranges'] * r['range_spp']}` against a warm local Ray cluster of one and of two CPUs (`ray start "
        "--head --num-cpus N`), timed from the driver's start to its exit: every overhead is inside (the driver, "
        "reading the scene, shipping the files, each task's Blender start, scene load and build, the transfer "
        "back and the merge).", "",
        "| workers | wall | pixel samples / s | tasks | worker processes | merge |", "|---|---|---|---|---|---|",
        row(1, one), row(2, two), "",
        f"Throughput, two workers over one: **{r['throughput_ratio']:.2f}x**. Per task (one worker): "
        f"{r['task_overhead_seconds']:.2f} s of overhead (Blender's start, export, scene load and build, EXR "
        f"out and back) in a {r['range_spp']}-spp range of {sum(one['task_seconds']) / len(one['task_seconds']):.2f} s, "
        f"{100 * r['task_overhead_share']:.0f} %; the driver's own time outside the tasks: "
        f"{r['driver_overhead_seconds']:.2f} s per job.", "",
        f"A {f['frames']}-frame job of `{f['scene']}` over its one VDB ({f['tasks']} tasks, on the "
        "two-CPU cluster after the job above): "
        + ", ".join(f"{b / 1e6:.2f} MB" for b in f["fetched_bytes_per_node"].values())
        + f" fetched per node, for {f['files_bytes'] / 1e6:.2f} MB of files (.blend and VDB): each file once, "
        f"not {f['frames']} times.", ""]
