"""Speed against accuracy, side by side in one process (python3 build.py bench).

    python -m nimbus.bench [--quick] [--scenes a,b] [--sections a,b] [--scale-dims XxYxZ]
                           [--threads T] [--out DIR]

Writes DIR/report.md (default bench/results/<date>[-quick]/), PNG charts and
results.json. Timings are ratios measured in this one run on this machine.
"""
import argparse
import datetime
import hashlib
import json
import math
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
GENERATED = REPO / "blender_scenes" / "generated"
CACHE = REPO / "bench" / "cache"
SCENES = {
    "cloud": "grey cloud under sun and sky",
    "chromatic_cloud": "chromatic cloud (non-grey Color and Absorption Color)",
    "fog": "sparse fog with a dense core",
    "fire": "emissive plume (blackbody emission from a temperature grid)",
    "fog_lamp": "point light inside a thin fog (equiangular sampling's case)",
    "cloud_hdri": "dense cloud (albedo 0.99, g 0.85) lit by an HDRI, 64 bounces",
    "fog_cube": "fog in a cube mesh (a mesh domain: homogeneous, no VDB)",
    "noise_cloud": "procedural cloud: Noise Texture into Density in a cube (sampled with Blender's nodes)",
}
ADAPTIVE_THRESHOLD = 0.01  # Cycles' default noise threshold, for both renderers' adaptive rows
METHODS = [
    ("delta", {"method": "delta"}),
    ("decomposition", {"method": "decomposition"}),
    ("spectral-max", {"method": "spectral", "spectral_scheme": "max"}),
    ("spectral-average", {"method": "spectral", "spectral_scheme": "average"}),
    ("spectral-history", {"method": "spectral", "spectral_scheme": "history"}),
    ("spectral-mis", {"method": "spectral", "spectral_scheme": "mis"}),  # issue 11 item 4, against history
    ("spectral-decomposition", {"method": "spectral-decomposition"}),
    ("weighted-delta", {"method": "weighted-delta"}),
    ("ray-marching", {"method": "ray-marching", "step": 1.0}),
    ("auto", {"method": "auto"}),
    # The ablation of issue 11's switches: auto with each one on.
    ("auto-random", {"method": "auto", "sampler": "random"}),  # the Sobol sampler off
    ("auto-reservoir", {"method": "auto", "scatter": "reservoir"}),  # auto picks it per scene; forced here
    ("auto-free-path", {"method": "auto", "scatter": "free-path"}),  # and forced off
    ("auto-distance", {"method": "auto", "volume_sampling": "distance"}),  # equiangular MIS off
    ("auto-adjoint", {"method": "auto", "adjoint_splitting": True}),  # adjoint-driven roulette and splitting on
    # Shadow rays by the two ray-marching estimators (auto picks ratio or residual ratio tracking).
    ("auto-urm", {"method": "auto", "shadow": "unbiased-ray-marching"}),
    ("auto-telescoping", {"method": "auto", "shadow": "telescoping"}),
    ("auto-adaptive", {"method": "auto", "adaptive_threshold": ADAPTIVE_THRESHOLD}),  # issue 14: noise threshold
]
# Cycles at the fair settings of docs/cycles.md, and the same with its path guiding on (users
# turn it on; the comparison issue 11 asks for beside the fair one).
CYCLES_ROWS = ["cycles", "cycles-guided", "cycles-adaptive"]
# The rows of the headline targets: at the equal-time budget these also run with seeds 2, 3, ...
# (the profile's "seeds"), and the targets take the median over the seeds of each seed's ratio.
SEEDED_ROWS = ["auto", "cycles", "cycles-guided"]
ABLATION = ["auto", "auto-random", "auto-reservoir", "auto-free-path", "auto-distance", "auto-adjoint", "auto-urm",
            "auto-telescoping"]
PROFILES = {
    "quick": {"res": (96, 54), "budgets": [0.3, 0.6], "seeds": 2, "ref_spp": 256, "cycles_ref_spp": 128,
              "depth_spp": 2, "throughput_spp": 4, "stress_n": 4000,
              "cancel_after": 0.2, "renders": 6, "engine_renders": 4, "load_grid": 96,
              "lookup_spp": 2, "scale_dims": (64, 32, 64), "scale_res": (96, 54), "unit_cost_n": 500_000},
    "full": {"res": (160, 90), "budgets": [0.5, 1.0, 2.0, 4.0, 8.0], "seeds": 3, "ref_spp": 2048, "cycles_ref_spp": 512,
             "depth_spp": 16, "throughput_spp": 32, "stress_n": 20000,
             "cancel_after": 0.5, "renders": 50, "engine_renders": 50, "load_grid": 320,
             "lookup_spp": 16, "scale_dims": (1024, 512, 1024), "scale_res": (320, 180), "unit_cost_n": 2_000_000},
}
# What `--sections` selects (all by default): the per-scene convergence and equal-time
# runs, the cloud's throughput and unit costs, the seed's depth table, lookups per
# collision (cloud, fog_box), the production-size Scale section, the viewport, the farm
# (two Ray workers against one), the first render a user makes, cancel latency, cancel while loading, consecutive renders,
# the stress media, and where the variance of a sample comes from (bench_variance.py).
SECTIONS = ["scenes", "throughput", "depth", "lookups", "scale", "viewport", "farm", "first", "cancel",
            "load_cancel", "renders", "stability", "variance"]
LOOKUP_SCENES = ["cloud", "fog_box"]  # lookups per collision; decomposition against delta
SCALE_SPP = 1
# Acceptance of issue #10 (benchmark figures, not timed tests)
FREE_PATH_LOOKUPS_TARGET = 1.5  # free-path lookups per real collision, delta
SHADOW_LOOKUPS_TARGET = 2.0  # lookups per shadow ray, delta (ratio tracking)
NATIVE_MEMORY_TARGET = 1.25  # grids + hierarchy against the NanoVDB grids' bytes
STEP_NS_TARGET = 10.0  # one node/cell step
RAY_LOOKUP_NS_TARGET = 40.0  # a lookup along rays on the production cloud
# Acceptance of issue #12: the viewport, driven headless (seconds to the first refreshed pixels)
VIEW_CHANGE_TARGET_S = {"cloud": 0.05, "production": 0.1}
EDIT_TARGET_S = 0.1
VIEWPORT_VIEWS = 8  # camera steps of an orbit
SEQUENCE_FRAMES = 20
CANCEL_SPP = 1_000_000
CANCEL_TARGET_S = 0.2
LOAD_CANCEL_TARGET_S = 1.0  # loading and building check for cancel at least once a second
RSS_TARGET_BYTES = 1 << 20
BOUNCES = 8
SCENE_BOUNCES = {"cloud_hdri": 64}  # scenes that need longer paths (both renderers)


def bounces(scene):
    return SCENE_BOUNCES.get(scene, BOUNCES)
EPS = 0.01  # relative MSE: mean((x - ref)^2 / (ref^2 + EPS))


def log(msg):
    print(f"[bench] {msg}", flush=True)


def rel_mse(img, ref):
    return float(np.mean((img[..., :3] - ref[..., :3]) ** 2 / (ref[..., :3] ** 2 + EPS)))


def code_version():
    h = hashlib.sha256()
    for p in sorted((REPO / "native" / "src").glob("*")) + sorted((REPO / "addon" / "nimbus" / "export").glob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------- renderers

class Bench:
    def __init__(self, profile, threads):
        import bpy  # noqa: F401  (Blender owns the scene files)
        import nimbus
        nimbus.register()
        from nimbus import core
        self.core = core
        self.p = profile
        self.threads = threads

    def open(self, scene):
        import bpy
        bpy.ops.wm.open_mainfile(filepath=str(GENERATED / f"{scene}.blend"))
        s = bpy.context.scene
        # The profile's pixel count at the scene's own aspect ratio (a portrait plume stays portrait).
        w, h = self.p["res"]
        aspect = s.render.resolution_x / s.render.resolution_y
        s.render.resolution_x = max(8, round((w * h * aspect) ** 0.5))
        s.render.resolution_y = max(8, round((w * h / aspect) ** 0.5))
        s.render.resolution_percentage = 100
        return s

    def export(self, scene, edit=None):
        """The scene's description; `edit` (optional) changes the opened scene first."""
        import bpy
        from nimbus.export import export_scene
        s = self.open(scene)
        if edit:
            edit(s)
        desc, _ = export_scene(bpy.context.evaluated_depsgraph_get(), {})
        return desc

    def nimbus(self, desc, settings):
        """Returns (image, stats, plan, wall seconds incl. scene build, spp)."""
        d = dict(desc)
        s = {"max_bounces": BOUNCES, "threads": self.threads, "seed": 1, "tile_size": 16}
        s.update(settings)
        d["settings"] = s
        # Wall time includes loading the VDB and building the hierarchy, as
        # Cycles' includes its scene sync; the curves use these real times.
        t0 = time.perf_counter()
        sess = self.core.Session(d)
        sess.start()
        sess.wait()
        wall = time.perf_counter() - t0
        st = sess.stats()
        st["render_seconds"] = sess.seconds
        return sess.image(), st, sess.plan, wall, sess.samples

    def cycles(self, scene, spp=None, time_limit=None, guiding=False, adaptive=False, seed=0, max_bounces=None,
               edit=None):
        """Cycles' render (fair settings) and its wall time; `max_bounces` replaces the scene's
        bounces, and `edit` (optional) changes the opened scene first."""
        import bpy
        from nimbus.cli import configure_cycles
        s = self.open(scene)
        if edit:
            edit(s)
        configure_cycles(s, spp or 1, time_limit, bounces(scene) if max_bounces is None else max_bounces, self.threads,
                         seed)
        if guiding:  # OpenPGL path guiding, volumes included (CPU)
            s.cycles.use_guiding = True
            s.cycles.use_volume_guiding = True
            s.cycles.use_surface_guiding = True
        if adaptive:  # its noise threshold, at Cycles' automatic minimum of samples
            s.cycles.use_adaptive_sampling = True
            s.cycles.adaptive_threshold = ADAPTIVE_THRESHOLD
            s.cycles.adaptive_min_samples = 0
        s.render.threads_mode = "FIXED" if self.threads else "AUTO"
        if self.threads:
            s.render.threads = self.threads
        im = s.render.image_settings
        im.file_format = "OPEN_EXR"
        im.color_depth = "32"
        # The samples Cycles took (under a time limit its metadata names only the target): the
        # largest "Sample N/" of its progress text.
        taken = [0]

        def progress(*a):
            m = re.search(r"Sample (\d+)/", str(a[0]) if a else "")
            if m:
                taken[0] = max(taken[0], int(m.group(1)))
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c.exr"
            s.render.filepath = str(out)
            s.render.use_file_extension = False
            bpy.app.handlers.render_stats.append(progress)
            t0 = time.perf_counter()
            try:
                bpy.ops.render.render(write_still=True)
            finally:
                bpy.app.handlers.render_stats.remove(progress)
            wall = time.perf_counter() - t0
            import OpenEXR
            with OpenEXR.File(str(out)) as f:
                img = np.array(f.parts[0].channels["RGBA"].pixels, np.float64)
        self.cycles_samples = taken[0] or None  # (None: its progress text named no sample)
        return img, wall


# ---------------------------------------------------------------- experiments

# The reference's own seed: the measured renders use seed 1, and a reference drawn from the
# same random numbers would share its first samples with auto's renders (a correlated
# reference makes their error look smaller than it is).
REFERENCE_SEED = 104729


def reference(b, scene, desc):
    """The reference: Nimbus auto at ref_spp, rendered as two independent halves (seeds of
    their own). Returns (reference, Cycles cross-check, seconds, cached, noise): `noise` is
    the reference's own expected relative MSE, mean((A - B)^2 / (ref^2 + EPS)) / 4 for halves
    A and B (each has twice the variance of their mean). A render's error against the
    reference is its own plus that, so the error tables subtract it: a reference about as
    noisy as an 8 s render would otherwise pull every ratio towards 1."""
    key = hashlib.sha256(((GENERATED / f"{scene}.blend").read_bytes() + code_version().encode()
                          + repr((b.p["res"], b.p["ref_spp"], bounces(scene), REFERENCE_SEED, "halves")).encode())
                         ).hexdigest()[:20]
    path = CACHE / f"{scene}-{key}.npz"
    if path.is_file():
        z = np.load(path)
        return z["nimbus"], z["cycles"], float(z["seconds"]), True, float(z["noise"])
    log(f"{scene}: reference ({b.p['ref_spp']} spp, auto, two halves) and Cycles cross-check "
        f"({b.p['cycles_ref_spp']} spp)")
    halves, secs = [], 0.0
    for k in range(2):
        img, _, _, t, _ = b.nimbus(desc, {"method": "auto", "spp": b.p["ref_spp"] // 2, "seed": REFERENCE_SEED + k,
                                          "max_bounces": bounces(scene)})
        halves.append(img)
        secs += t
    ref = 0.5 * (halves[0] + halves[1])
    noise = float(np.mean((halves[0][..., :3] - halves[1][..., :3]) ** 2 / (ref[..., :3] ** 2 + EPS))) / 4.0
    cyc, _ = b.cycles(scene, spp=b.p["cycles_ref_spp"])
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, nimbus=ref, cycles=cyc, seconds=secs, noise=noise)
    return ref, cyc, secs, False, noise


def _auto_scatter(scene_result):
    """The scatter sampling auto used on a scene (from its convergence rows)."""
    rows = [r for r in scene_result.get("convergence", []) if r["method"] == "auto"]
    return rows[0].get("scatter", "?") if rows else "?"


def convergence(b, scene, desc, ref, noise=0.0):
    """Relative MSE of every method and Cycles row at each time limit, less the reference's own noise."""
    rows = []
    for name, settings in METHODS:
        for budget in b.p["budgets"]:
            img, st, plan, wall, spp = b.nimbus(desc, dict(settings, time_limit=budget, spp=1 << 20,
                                                           max_bounces=bounces(scene)))
            rows.append({"method": name, "budget": budget, "seconds": wall, "spp": spp,
                         "rel_mse": rel_mse(img, ref) - noise, "lookups": st["lookups"], "chosen": plan["method"],
                         "scatter": plan["scatter"], "shadow": plan["shadow"]})
        log(f"{scene}: {name} done")
    for name in CYCLES_ROWS:
        for budget in b.p["budgets"]:
            img, wall = b.cycles(scene, time_limit=budget, guiding=name == "cycles-guided",
                                 adaptive=name == "cycles-adaptive")
            rows.append({"method": name, "budget": budget, "seconds": wall, "spp": b.cycles_samples or -1,
                         "rel_mse": rel_mse(img, ref) - noise, "lookups": -1, "chosen": name})
        log(f"{scene}: {name} done")
    # More seeds at the equal-time budget for the headline rows (the rows above are seed 1).
    budget = b.p["budgets"][-1]
    for seed in range(2, b.p.get("seeds", 1) + 1):
        for name in SEEDED_ROWS:
            if name in CYCLES_ROWS:
                img, wall = b.cycles(scene, time_limit=budget, guiding=name == "cycles-guided", seed=seed)
                spp = b.cycles_samples or -1
            else:
                img, _, _, wall, spp = b.nimbus(desc, dict(dict(METHODS)[name], time_limit=budget, spp=1 << 20,
                                                           max_bounces=bounces(scene), seed=seed))
            rows.append({"method": name, "budget": budget, "seconds": wall, "spp": spp, "seed": seed,
                         "rel_mse": rel_mse(img, ref) - noise, "chosen": name})
        log(f"{scene}: seed {seed} of the headline rows done")
    return rows


def at_budget(rows, method, budget):
    """Relative MSE at a sampling-time budget (both renderers honour the same time limit), seed 1."""
    return next(r["rel_mse"] for r in rows if r["method"] == method and r["budget"] == budget and r.get("seed", 1) == 1)


def seeded_at_budget(rows, method, budget):
    """Relative MSE per seed (1, 2, ...) at a budget."""
    return [r["rel_mse"] for r in sorted((r for r in rows if r["method"] == method and r["budget"] == budget),
                                         key=lambda r: r.get("seed", 1))]


def median_ratio(scene_result, num, den):
    """The median over seeds of num's relative MSE over den's (seed k against seed k); seed 1
    alone where a result has no seeded runs."""
    s = scene_result.get("equal_time_seeds", {})
    a, b = s.get(num) or [scene_result["equal_time"][num]], s.get(den) or [scene_result["equal_time"][den]]
    return float(np.median([x / y for x, y in zip(a, b)]))


def wall_at_budget(rows, method, budget):
    return next(r["seconds"] for r in rows if r["method"] == method and r["budget"] == budget and r.get("seed", 1) == 1)


def samples_at_budget(rows, method, budget):
    """Samples per pixel a row took at a budget (-1: not known; adaptive rows: the cap)."""
    return next(r["spp"] for r in rows if r["method"] == method and r["budget"] == budget and r.get("seed", 1) == 1)


def per_sample_variance(scene_result, method, against="cycles"):
    """relMSE x spp of a row over another's at equal time (issue 11, item 0: the noise of one
    sample, whatever it costs), or None where a sample count is not known."""
    e, n = scene_result["equal_time"], scene_result.get("samples_at_equal_time", {})
    a, c = n.get(method, -1), n.get(against, -1)
    if not (a and c and a > 0 and c > 0 and e[against] > 0):
        return None
    return e[method] * a / (e[against] * c)


def settings_keys(b):
    return {d["key"] for d in b.core.native.schema() if d["kind"] == "settings"}


def depth_table(b, desc, costs):
    rows = []
    keys = settings_keys(b)
    for depth in (1, 4, 8, 16):
        for method in ("delta", "decomposition"):
            s = {"method": method, "octree_depth": depth, "spp": b.p["depth_spp"],
                 "shadow": "ratio" if method == "delta" else "residual-ratio"}
            if "octree_visit_cost" in keys:
                # Cheap node visits in the build's cost model, so that the depth cap (not the
                # cost model) limits refinement, as in the seed's table.
                s["octree_visit_cost"] = 0.05
            _, st, plan, wall, _ = b.nimbus(desc, s)
            visits = st.get("node_visits")
            t_lookup = st["lookups"] * costs["lookup_ns"] * 1e-9
            t_visit = (visits or 0) * (costs.get("visit_ns") or 0.0) * 1e-9
            busy = st["render_seconds"] * max(1, b.threads or 2)  # thread-seconds
            rows.append({"depth": depth, "method": method, "node_visits": visits,
                         "lookups": st["lookups"], "seconds": st["render_seconds"],
                         "t_lookups": t_lookup, "t_traversal": t_visit,
                         "t_rest": max(0.0, busy - t_lookup - t_visit)})
    return rows


def throughput(b, desc, costs):
    out = {}
    for threads in (1, 2):
        _, st, plan, _, spp = b.nimbus(desc, {"method": "auto", "spp": b.p["throughput_spp"], "threads": threads})
        out[threads] = (st, plan)
    st, plan = out[2]
    w, h = b.p["res"]
    image_bytes = w * h * (4 * 3 * 4 + 4)  # the session: four RGB light passes and the lookups, float
    return {
        "samples_per_s": st["paths"] / st["render_seconds"],
        "samples_per_s_1_thread": out[1][0]["paths"] / out[1][0]["render_seconds"],
        "scaling_2_over_1": (st["paths"] / st["render_seconds"]) / (out[1][0]["paths"] / out[1][0]["render_seconds"]),
        "lookups_per_s": st["lookups"] / st["render_seconds"],
        "ns_per_lookup": costs["lookup_ns"], "ns_per_lookup_along_rays": costs.get("lookup_ray_ns"),
        "ns_per_node_visit": costs.get("visit_ns"), "ns_per_lookup_tracked": costs.get("lookup_track_ns"),
        "ns_per_ray_setup": costs.get("ray_setup_ns"),
        "lookups_per_real_collision": st["lookups"] / max(1, st["real_collisions"]),
        "grid_bytes": plan.get("grid_bytes", 0), "octree_bytes": plan.get("majorant_bytes", plan.get("octree_bytes", 0)),
        "vdb_bytes": plan.get("vdb_bytes", 0),
        "image_bytes": image_bytes,
        "memory_ratio": per(plan.get("grid_bytes", 0) + plan.get("majorant_bytes", plan.get("octree_bytes", 0)),
                            plan.get("vdb_bytes", 0)),
    }


def per(num, den):
    """num / den, or None where the core does not count num (an older core) or den is 0."""
    return None if num is None or not den else num / den


def collision_counts(st):
    """Lookups per real collision and per shadow ray from a render's counters. Free-path and
    shadow lookups are counted apart by cores that report `free_path_lookups` and
    `shadow_lookups`; with an older core those ratios are None (all lookups together stay)."""
    return {"lookups": st["lookups"], "free_path_lookups": st.get("free_path_lookups"),
            "shadow_lookups": st.get("shadow_lookups"), "real_collisions": st["real_collisions"],
            "shadow_rays": st["shadow_rays"], "paths": st["paths"],
            "lookups_per_real_collision": per(st["lookups"], st["real_collisions"]),
            "free_path_lookups_per_real_collision": per(st.get("free_path_lookups"), st["real_collisions"]),
            "lookups_per_shadow_ray": per(st.get("shadow_lookups"), st["shadow_rays"])}


def lookups_section(b, descs):
    """Per scene (the shipped cloud, the mesh-derived fog box): delta, decomposition and
    auto at the default settings, the same samples and seed; lookups per collision and
    decomposition's lookups against delta's."""
    out = {}
    for scene, desc in descs.items():
        rows = {}
        for method in ("delta", "decomposition", "auto"):
            _, st, plan, wall, spp = b.nimbus(desc, {"method": method, "spp": b.p["lookup_spp"]})
            rows[method] = dict(collision_counts(st), chosen=plan["method"], shadow=plan["shadow"],
                                volumes=plan["volumes"], seconds=wall)
        rows["decomposition_over_delta"] = rows["decomposition"]["lookups"] / max(1, rows["delta"]["lookups"])
        out[scene] = rows
        log(f"lookups: {scene} done")
    return out


# ---------------------------------------------------------------- the Scale section

def _addon_env():
    """The environment of a worker process: this add-on first on the path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO / "addon"), env.get("PYTHONPATH")]))
    return env


def production_cloud(dims, log_to=None):
    """Writes (or finds cached) the generated production cloud: its info dict (paths,
    active voxels, sizes; see blender_scenes/make_production_cloud.py)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(REPO / "blender_scenes" / "make_production_cloud.py"),
                           "--dims", "x".join(map(str, dims)), "--out", str(CACHE)],
                          stdout=subprocess.PIPE, stderr=log_to, text=True, env=_addon_env(), cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"make_production_cloud.py failed with status {proc.returncode}")
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    info["wall_seconds"] = time.perf_counter() - t0
    return info


def _tree_rss(pid):
    """Resident bytes of a process and all its descendants now (/proc), or 0 once gone."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
                        break
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except (OSError, ValueError):
            pass
    return total


def run_worker(cfg, timeout=3600):
    """Runs one scale worker (a fresh process: python -m nimbus.bench --scale-worker CFG) and
    returns what it measured, plus the peak of its process tree's summed resident memory,
    sampled every 20 ms, and the largest peak of any process in the tree (wait4)."""
    with tempfile.TemporaryDirectory() as tmp:
        res_path = Path(tmp) / "worker.json"
        cfg = dict(cfg, result=str(res_path))
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "nimbus.bench", "--scale-worker", json.dumps(cfg)],
                                env=_addon_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        peak = [0]
        stop = threading.Event()

        def sample():
            while not stop.wait(0.02):
                peak[0] = max(peak[0], _tree_rss(proc.pid))
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        out_text = []
        reader = threading.Thread(target=lambda: out_text.append(proc.stdout.read()), daemon=True)
        reader.start()
        deadline = time.monotonic() + timeout
        while True:  # wait4 for the tree's largest resident set (the worker and every child it waited for)
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
            time.sleep(0.01)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        stop.set()
        th.join()
        reader.join()
        if proc.returncode != 0 or not res_path.is_file():
            tail = (out_text[0] if out_text else "")[-3000:]
            raise RuntimeError(f"scale worker {cfg['mode']} failed (status {proc.returncode}):\n{tail}")
        r = json.loads(res_path.read_text())
    r["process_wall_seconds"] = wall
    r["tree_peak_rss_sampled"] = peak[0]
    r["tree_max_rss"] = usage.ru_maxrss * 1024
    # The honest peak: the largest of the renderer's own, the reader's, and the sampled sum
    # of the tree while both lived.
    r["peak_rss"] = max(r["self_max_rss"], r["children_max_rss"], r["tree_peak_rss_sampled"], r["tree_max_rss"])
    return r


def scale_worker(cfg):
    """In a fresh process: open the .blend and render it once.
    mode "nimbus" / "cycles": through bpy.ops.render.render, as a user renders, timing the
    phases (Nimbus: the engine's export, load + build (core.load_scene) and its first finished
    tile; Cycles: from render start to its first sample, which is its sync and build).
    mode "probe": Nimbus' core directly, with settings (delta): the counters, then the
    unit-cost probe on the same scene. Writes its results to cfg["result"] (JSON)."""
    marks = {}
    now = time.perf_counter
    import bpy
    import nimbus
    nimbus.register()
    from nimbus import core
    from nimbus import engine as nimbus_engine
    bpy.ops.wm.open_mainfile(filepath=cfg["blend"])
    s = bpy.context.scene
    w, h = cfg["res"]
    s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = w, h, 100
    threads = cfg.get("threads") or 0
    s.render.threads_mode = "FIXED" if threads else "AUTO"
    if threads:
        s.render.threads = threads
    ns = s.nimbus
    ns.samples, ns.time_limit, ns.max_bounces = cfg["spp"], 0.0, BOUNCES
    for k, v in cfg.get("settings", {}).items():
        setattr(ns, k, v)
    out = {"mode": cfg["mode"], "res": [w, h], "spp": cfg["spp"]}
    if cfg["mode"] == "probe":
        from nimbus.export import export_scene
        desc, _ = export_scene(bpy.context.evaluated_depsgraph_get(), nimbus_engine.render_settings(s))
        t0 = now()
        loader = core.SceneLoader(desc)
        while not loader.wait(0.01):
            pass
        sess = core.Session(loader.scene())
        t1 = now()
        sess.start()
        sess.wait()
        t2 = now()
        st = sess.stats()
        out.update(stats=st, plan=sess.plan, load_seconds=t1 - t0, render_seconds=t2 - t1)
        del sess, loader
        out["unit_costs"] = dict(core.native.unit_costs(dict(desc, settings={}), cfg["unit_cost_n"]))
    elif cfg["mode"] == "nimbus":
        s.render.engine = "NIMBUS"
        load = core.load_scene

        def timed_load(*a, **k):
            marks["load_start"] = now()
            try:
                return load(*a, **k)
            finally:
                marks["load_end"] = now()
        core.load_scene = timed_load
        cls = nimbus_engine.NimbusRenderEngine
        write_rect = cls._write_rect

        def first_tile(self, *a, **k):
            marks.setdefault("first_tile", now())
            return write_rect(self, *a, **k)
        cls._write_rect = first_tile
    else:
        from nimbus.cli import configure_cycles
        configure_cycles(s, cfg["spp"], 0, BOUNCES, threads)

        def stats(*a):
            text = str(a[0]) if a else ""
            if "Sample 0/" in text:
                marks.setdefault("first_sample_start", now())
            if "Sample 1/" in text:
                marks.setdefault("first_sample", now())
        bpy.app.handlers.render_stats.append(stats)
    if cfg["mode"] != "probe":
        t0 = now()
        bpy.ops.render.render()
        t1 = now()
        out["render_call_seconds"] = t1 - t0
        rel = {k: v - t0 for k, v in marks.items()}
        out["marks"] = rel
        if cfg["mode"] == "nimbus":
            info = dict(nimbus_engine.LAST_RENDER)
            out.update(stats=info.get("stats", {}), plan=info.get("plan", {}), errors=info.get("errors", []),
                       method=info.get("method"))
            out["export_seconds"] = rel.get("load_start")
            out["setup_seconds"] = rel["load_end"] - rel["load_start"] if "load_end" in rel else None
            out["first_tile_seconds"] = rel.get("first_tile")  # the engine's first tile written to Blender
            # The core's own count, where it keeps one (seconds from the session's start).
            out["core_first_tile_seconds"] = out["stats"].get("first_tile_seconds")
        else:
            out["setup_seconds"] = rel.get("first_sample_start")  # sync, octree build, kernels
            out["first_tile_seconds"] = rel.get("first_sample", t1 - t0)  # one full-frame sample
    out["self_max_rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out["children_max_rss"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # the VDB reader
    Path(cfg["result"]).write_text(json.dumps(out, default=float))
    return 0


def native_memory(plan):
    """(native volume bytes: grids + hierarchy, the grids' own bytes, what the grids are).
    A sparse core reports grid_bytes (its NanoVDB grids) and majorant_bytes; an older core
    reports a dense grid_bytes and octree_bytes, and its VDB's in-core bytes stand in for
    NanoVDB's."""
    if "majorant_bytes" in plan:
        grids = plan.get("nanovdb_bytes", plan["grid_bytes"])
        return plan["grid_bytes"] + plan["majorant_bytes"], grids, "NanoVDB grids"
    return (plan.get("grid_bytes", 0) + plan.get("octree_bytes", 0), plan.get("vdb_bytes", 0),
            "OpenVDB in-core bytes (this core has no NanoVDB grids)")


def scale_section(b, dims, res):
    """The production cloud rendered by Nimbus and by Cycles, each in its own fresh process
    (1 spp), then a probe process: delta's counters and the unit costs on that grid."""
    log(f"scale: production cloud {dims[0]}x{dims[1]}x{dims[2]}")
    info = production_cloud(dims)
    log(f"scale: {info['active_voxels']:,} active voxels ({info['wall_seconds']:.1f} s to generate or find)")
    base = {"blend": info["blend"], "res": list(res), "spp": SCALE_SPP, "threads": b.threads}
    out = {"cloud": info, "spp": SCALE_SPP, "res": list(res)}
    for mode in ("nimbus", "cycles"):
        out[mode] = run_worker(dict(base, mode=mode))
        log(f"scale: {mode} peak {out[mode]['peak_rss'] / 1e9:.2f} GB, {out[mode]['render_call_seconds']:.1f} s")
    probe = run_worker(dict(base, mode="probe", settings={"method": "delta"}, unit_cost_n=b.p["unit_cost_n"]))
    out["probe"] = probe
    out["delta"] = collision_counts(probe["stats"])
    n = out["nimbus"]
    native, grids, what = native_memory(n["plan"])
    out["memory"] = {"native_bytes": native, "grid_bytes": grids, "grids_are": what,
                     "ratio": native / grids if grids else None}
    log("scale: done")
    return out


def viewport_section(b, dims, res):
    """The add-on's viewport (nimbus.viewport.ViewportRender), driven headless as Blender
    drives it, each scene in a fresh process: the shipped cloud and the production cloud."""
    info = production_cloud(dims)
    out = {}
    for name, blend in (("cloud", str(GENERATED / "cloud.blend")), ("production", info["blend"])):
        log(f"viewport: {name}")
        out[name] = run_worker({"mode": "viewport", "blend": blend, "res": list(res), "threads": b.threads,
                                "animation": name == "cloud"})
    out["production_dims"] = list(dims)
    return out


def viewport_worker(cfg):
    """(In its own process.) Seconds from an action to the viewport's first refreshed pixels:
    the first view (loading the scene), camera steps of an orbit and a resize (views of the
    built scene), a material colour edit in Blender (export and build, grids from the cache),
    and a reload after the viewport closed; grid loads and structure builds counted per step.
    With `animation`: a 10-frame render over the static VDB, and a 20-frame VDB sequence with
    the grids alive and resident memory after each frame."""
    import gc
    import bpy
    import nimbus
    nimbus.register()
    from nimbus import core, viewport
    from nimbus import engine as nimbus_engine
    from nimbus.export import export_scene
    now = time.perf_counter
    bpy.ops.wm.open_mainfile(filepath=cfg["blend"])
    scene = bpy.context.scene
    w, h = cfg["res"]
    settings = nimbus_engine.render_settings(scene)
    settings.update(spp=16, max_bounces=BOUNCES, threads=cfg.get("threads") or 0)
    counts = lambda: (core.native.grid_cache()["loads"], core.native.majorant_builds())  # noqa: E731
    vr = viewport.ViewportRender()
    ps = vr.progressive

    def first_pixels(t0, before):
        while not ps.update(0.0005):
            if ps.error:
                raise RuntimeError(ps.error)
        after = counts()
        return {"seconds": now() - t0, "loads": after[0] - before[0], "builds": after[1] - before[1]}

    dg = bpy.context.evaluated_depsgraph_get()
    camera = export_scene(dg, settings)[0]["camera"]
    out = {}
    c, t0 = counts(), now()
    vr.update_scene(dg, settings)
    vr.update_view(camera, (w, h))
    out["first_view"] = first_pixels(t0, c)
    m = np.array(camera["matrix"], float)
    views = []
    for k in range(1, VIEWPORT_VIEWS + 1):  # an orbit about the world's z axis, 4 degrees a step
        a = np.radians(4.0 * k)
        rz = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        cam = dict(camera, matrix=(rz @ m).tolist())
        c, t0 = counts(), now()
        vr.update_view(cam, (w, h))
        views.append(first_pixels(t0, c))
    out["views"] = views
    c, t0 = counts(), now()
    vr.update_view(cam, (w * 3 // 4, h * 3 // 4))
    out["resize"] = first_pixels(t0, c)
    nodes = [n for mat in bpy.data.materials if mat.node_tree for n in mat.node_tree.nodes
             if n.type == "PRINCIPLED_VOLUME"]
    if nodes:
        nodes[0].inputs["Color"].default_value = (0.9, 0.5, 0.3, 1.0)
        dg = bpy.context.evaluated_depsgraph_get()
        c, t0 = counts(), now()
        vr.update_scene(dg, settings)  # what view_update does: export, then build (grids from the cache)
        out["colour_edit"] = first_pixels(t0, c)
    volumes = [o for o in scene.objects if o.type == "VOLUME"]
    if volumes:
        volumes[0].location.x += 0.05  # a moved object: a new transform, the same grids
        dg = bpy.context.evaluated_depsgraph_get()
        c, t0 = counts(), now()
        vr.update_scene(dg, settings)
        out["object_move"] = first_pixels(t0, c)
    ps.stop()  # the viewport closes: everything is freed
    gc.collect()
    out["grids_after_close"] = core.native.grid_cache()["grids"]
    c, t0 = counts(), now()
    ps.start(dict(vr.scene, camera=cam, resolution=(w, h)))
    out["reload"] = first_pixels(t0, c)
    ps.stop()
    vr.free()
    out["res"] = [w, h]
    out["self_max_rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    out["children_max_rss"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    if cfg.get("animation"):
        out["animation"] = animation_counts(bpy, core, scene, 10)
        bpy.ops.wm.open_mainfile(filepath=str(GENERATED / "plume_sequence.blend"))
        for v in bpy.data.volumes:
            v.sequence_mode = "REPEAT"
        out["sequence"] = animation_counts(bpy, core, bpy.context.scene, SEQUENCE_FRAMES)
    Path(cfg["result"]).write_text(json.dumps(out, default=float))
    return 0


def animation_counts(bpy, core, scene, frames):
    """An animation render of `frames` frames at 16x12, 1 spp: grid loads over it, and after
    each frame the grids alive and this process' resident memory."""
    scene.render.engine = "NIMBUS"
    scene.nimbus.samples = 1
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 16, 12, 100
    scene.frame_start, scene.frame_end = 1, frames
    scene.render.image_settings.file_format = "OPEN_EXR"
    alive, rss = [], []

    def post(*_):
        alive.append(core.native.grid_cache()["grids"])
        rss.append(rss_bytes())
    with tempfile.TemporaryDirectory() as tmp:
        scene.render.filepath = str(Path(tmp) / "f_####.exr")
        bpy.app.handlers.render_post.append(post)
        loads = core.native.grid_cache()["loads"]
        bpy.ops.render.render(animation=True)
        bpy.app.handlers.render_post.remove(post)
    return {"frames": frames, "loads": core.native.grid_cache()["loads"] - loads, "alive": alive, "rss": rss,
            "grids_after": core.native.grid_cache()["grids"]}


def cancel_latency(b, descs):
    """Per scene: a render at 1e6 spp, cancelled after some sampling; seconds from
    cancel() until the session is done (all workers stopped)."""
    out = {}
    for scene, desc in descs.items():
        d = dict(desc)
        d["settings"] = {"max_bounces": BOUNCES, "threads": b.threads, "seed": 1, "tile_size": 16,
                         "spp": CANCEL_SPP}
        sess = b.core.Session(d)  # the scene build is not part of the latency
        sess.start()
        time.sleep(b.p["cancel_after"])
        t0 = time.perf_counter()
        sess.cancel()
        sess.wait()
        out[scene] = {"seconds": time.perf_counter() - t0, "sampled_seconds": b.p["cancel_after"],
                      "done": bool(sess.done)}
    return out


def load_cancel(b, descs):
    """Cancel while loading and building: per benchmark scene and for a generated dense grid
    (load_grid^3 voxels, large enough that reading and the octree build take a while), the
    full load time, then a load cancelled halfway through it: seconds from cancel() until
    the loader is done, and the progress the loader reported before."""
    big = CACHE / f"load_{b.p['load_grid']}.vdb"
    if not big.exists():
        n = b.p["load_grid"]
        x = np.linspace(-1.0, 1.0, n, dtype=np.float32)
        r2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
        dens = np.clip(1.0 - r2, 0.0, None) * (1.0 + 0.5 * np.sin(17.0 * x)[:, None, None])
        CACHE.mkdir(parents=True, exist_ok=True)
        b.core.native.write_vdb(str(big), {"density": dens.astype(np.float32)}, np.diag([2.0 / n] * 3 + [1.0]))
    cases = dict(descs)
    cases[f"dense {b.p['load_grid']}^3 grid"] = dict(
        next(iter(descs.values())), volumes=[{"name": "dense", "filepath": str(big), "grid": "density"}])
    out = {}
    for name, desc in cases.items():
        d = dict(desc, settings={"threads": b.threads, "spp": 1})
        t0 = time.perf_counter()
        loader = b.core.SceneLoader(d)
        while not loader.wait(0.005):
            pass
        full = time.perf_counter() - t0
        loader = b.core.SceneLoader(d)
        time.sleep(0.5 * full)
        seen = (float(loader.progress), str(loader.stage))
        t1 = time.perf_counter()
        loader.cancel()
        while not loader.wait(0.001):
            pass
        latency = time.perf_counter() - t1
        try:
            loader.scene()
            cancelled = False  # it finished before the cancel arrived
        except b.core.Cancelled:
            cancelled = True
        out[name] = {"load_seconds": full, "cancel_seconds": latency, "cancelled": cancelled,
                     "progress_at_cancel": seen[0], "stage_at_cancel": seen[1]}
    return out


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * __import__("os").sysconf("SC_PAGE_SIZE")


def repeated_renders(b, scene, desc):
    """Resident memory after each of many consecutive renders in this one process:
    core sessions, then the engine through bpy.ops.render.render."""
    import gc
    core_rss = []
    for _ in range(b.p["renders"]):
        d = dict(desc)
        d["settings"] = {"max_bounces": BOUNCES, "threads": b.threads, "seed": 1, "tile_size": 16, "spp": 1}
        sess = b.core.Session(d)
        sess.start()
        sess.wait()
        sess.image()
        del sess
        gc.collect()
        core_rss.append(rss_bytes())
    import bpy
    s = b.open(scene)
    s.render.engine = "NIMBUS"
    s.nimbus.samples = 1
    s.render.resolution_percentage = 25
    engine_rss = []
    for _ in range(b.p["engine_renders"]):
        bpy.ops.render.render()
        gc.collect()
        engine_rss.append(rss_bytes())

    def growth(rss):  # after the second render: the first ones set up caches and pools
        return float(max(rss[1:]) - rss[1]) if len(rss) > 1 else 0.0
    return {"scene": scene, "core_renders": len(core_rss), "engine_renders": len(engine_rss),
            "core_rss": core_rss, "engine_rss": engine_rss,
            "core_growth_bytes": growth(core_rss), "engine_growth_bytes": growth(engine_rss)}


def stability(n):
    sys.path.insert(0, str(REPO / "tests" / "core"))
    from nimbus import core
    import stress
    return stress.record(core, n=n)


# ---------------------------------------------------------------- charts and report

def charts(out, results, cmd):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figs = {}
    for scene, res in results["scenes"].items():
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for name in [m for m, _ in METHODS] + CYCLES_ROWS:
            pts = sorted((r["budget"], r["rel_mse"]) for r in res["convergence"]
                         if r["method"] == name and r.get("seed", 1) == 1)
            style = {"color": "black", "linewidth": 2.5} if name == "cycles" else \
                {"color": "grey", "linewidth": 2.5, "linestyle": "--"} if name == "cycles-guided" else {}
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], marker="o", markersize=3, label=name, **style)
        ax.set_xlabel("sampling time limit, seconds (same for both renderers)")
        ax.set_ylabel("relative MSE")
        ax.set_title(f"{scene}: {SCENES[scene]}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        f = f"convergence_{scene}.png"
        fig.savefig(out / f, dpi=110)
        plt.close(fig)
        figs[scene] = f
    if results["scenes"]:
        # Equal-time bars
        fig, ax = plt.subplots(figsize=(7.5, 4))
        names = [m for m, _ in METHODS] + CYCLES_ROWS
        width = 0.8 / max(1, len(results["scenes"]))
        for i, (scene, res) in enumerate(results["scenes"].items()):
            vals = [res["equal_time"][n] for n in names]
            ax.bar(np.arange(len(names)) + i * width, vals, width, label=scene)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(f"relative MSE at {results['equal_time_budget']} s")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "equal_time.png", dpi=110)
        plt.close(fig)
        figs["equal_time"] = "equal_time.png"
    if results.get("stability"):
        # Stability
        rows = results["stability"]
        media = sorted({r["medium"] for r in rows})
        methods = [m for m in dict.fromkeys(r["method"] for r in rows)]
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for k, (key, label) in enumerate((("max_weight", "largest |weight|"), ("variance", "variance (max over channels)"))):
            ax = axes[k]
            w = 0.8 / len(media)
            for i, m in enumerate(media):
                vals = []
                for meth in methods:
                    r = next(r for r in rows if r["medium"] == m and r["method"] == meth)
                    v = r[key] if key == "max_weight" else max(r[key])
                    vals.append(max(v, 1e-12))
                ax.bar(np.arange(len(methods)) + i * w, vals, w, label=m)
            ax.set_yscale("log")
            ax.set_xticks(np.arange(len(methods)) + 0.4 - w / 2, methods, rotation=45, ha="right", fontsize=7)
            ax.set_title(label)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "stability.png", dpi=110)
        plt.close(fig)
        figs["stability"] = "stability.png"
    return figs


def _fmt(v, spec=".2f"):
    return "n/a" if v is None else format(v, spec)


def targets(results):
    """(text, ok) per target; ok is None where this core does not report what it needs."""
    t = []
    scenes = results["scenes"]
    if scenes:
        # Issue 11: efficiency (the MSE ratio at equal time) >= 4x Cycles', >= 2x Cycles guided.
        # Each as the median over the seeded runs of that seed's ratio.
        seeds = min(len(r.get("equal_time_seeds", {}).get("auto", [0])) for r in scenes.values())
        med = f"median of {seeds} seeded runs" if seeds > 1 else "one run"
        eff = {s: median_ratio(r, "cycles", "auto") for s, r in scenes.items()}
        t.append((f"auto's efficiency at least 4x Cycles' on every benchmark scene ({med}; measured "
                  + ", ".join(f"{s} {v:.2f}x" for s, v in eff.items()) + ")", all(v >= 4 for v in eff.values())))
        eff_g = {s: median_ratio(r, "cycles-guided", "auto") for s, r in scenes.items()}
        t.append((f"auto's efficiency at least 2x Cycles' with path guiding ({med}; measured "
                  + ", ".join(f"{s} {v:.2f}x" for s, v in eff_g.items()) + ")", all(v >= 2 for v in eff_g.values())))
        # Issue 11, item 0: each of auto's samples no noisier than each of Cycles' (relMSE x spp).
        psv = {s: per_sample_variance(r, "auto") for s, r in scenes.items()}
        known = all(v is not None for v in psv.values())
        t.append(("auto's variance per sample (relMSE x spp) at most Cycles' on every benchmark scene (measured "
                  + ", ".join(f"{s} {_fmt(v)}x" for s, v in psv.items()) + ")",
                  all(v <= 1 for v in psv.values()) if known else None))
    if "chromatic_cloud" in scenes:
        e = scenes["chromatic_cloud"]["equal_time"]
        t.append(("Chromatic cloud: spectral-decomposition at most 1/3.5 of delta's equal-time MSE",
                  e["spectral-decomposition"] <= e["delta"] / 3.5))
    dt = results.get("depth_table", [])
    deep = [(r["depth"], r["method"], r["lookups"]) for r in dt if r["depth"] >= 8]
    if deep:
        ok = all(next(x[2] for x in deep if x[0] == d and x[1] == "decomposition")
                 <= 0.5 * next(x[2] for x in deep if x[0] == d and x[1] == "delta") for d in {x[0] for x in deep})
        t.append(("Cloud, depth >= 8: decomposition at most half the lookups of delta", ok))
    tp = results.get("throughput")
    if tp:
        t.append(("Average density lookup <= 25 ns", tp["ns_per_lookup"] <= 25.0))
        v = tp.get("ns_per_node_visit")
        t.append((f"A node/cell step <= {STEP_NS_TARGET:g} ns (unit costs, cloud; measured {_fmt(v, '.1f')} ns)",
                  None if v is None else v <= STEP_NS_TARGET))
        t.append(("2 threads at least 1.8x the throughput of 1", tp["scaling_2_over_1"] >= 1.8))
        t.append(("Peak memory at most twice the VDB's in-core size plus image buffers",
                  tp["grid_bytes"] + tp["octree_bytes"] + tp["image_bytes"] <= 2 * tp["vdb_bytes"] + tp["image_bytes"]))
    lk = results.get("lookups") or {}
    sc = results.get("scale")
    delta_rows = [(name, r["delta"]) for name, r in lk.items() if name == "cloud"]
    if sc:
        delta_rows.append(("production cloud", sc["delta"]))
    for name, d in delta_rows:
        v = d["free_path_lookups_per_real_collision"]
        t.append((f"Delta, {name}: free-path lookups per real collision <= {FREE_PATH_LOOKUPS_TARGET:g} "
                  f"(measured {_fmt(v)}; all lookups together {_fmt(d['lookups_per_real_collision'])})",
                  None if v is None else v <= FREE_PATH_LOOKUPS_TARGET))
        v = d["lookups_per_shadow_ray"]
        t.append((f"Delta, {name}: lookups per shadow ray <= {SHADOW_LOOKUPS_TARGET:g} (measured {_fmt(v)})",
                  None if v is None else v <= SHADOW_LOOKUPS_TARGET))
    for name, r in lk.items():
        ratio = r["decomposition_over_delta"]
        t.append((f"{name}, default settings: decomposition at most 1/2 the lookups of delta (measured {ratio:.3f})",
                  ratio <= 0.5))
        t.append((f"{name}: auto uses decomposition (it chose {r['auto']['chosen']})",
                  r["auto"]["chosen"] == "decomposition"))
    if sc:
        n, c = sc["nimbus"], sc["cycles"]
        t.append((f"Production cloud: Nimbus peak RSS <= Cycles' (measured {n['peak_rss'] / 1e9:.2f} GB against "
                  f"{c['peak_rss'] / 1e9:.2f} GB)", n["peak_rss"] <= c["peak_rss"]))
        m = sc["memory"]
        t.append((f"Production cloud: native volume memory (grids + hierarchy) <= {NATIVE_MEMORY_TARGET:g}x the "
                  f"grids' own bytes (measured {_fmt(m['ratio'])}x the {m['grids_are']})",
                  None if m["ratio"] is None else m["ratio"] <= NATIVE_MEMORY_TARGET))
        setup = n["setup_seconds"]
        t.append((f"Production cloud: set-up (load + build) <= Cycles' 1-sample wall time (measured "
                  f"{_fmt(setup)} s against {c['render_call_seconds']:.2f} s)",
                  None if setup is None else setup <= c["render_call_seconds"]))
        uc = sc["probe"]["unit_costs"]
        # Inside a render: the tracker's own lookups from the camera in the render's pixel order
        # (an older core has only the walks from random points).
        v = uc.get("lookup_render_ns") or uc.get("lookup_track_ns")
        t.append((f"Production cloud: a lookup inside a render (at a tracker's tentative collisions along its rays, "
                  f"paths from the camera in render order) <= {RAY_LOOKUP_NS_TARGET:g} ns (measured {_fmt(v, '.1f')} "
                  f"ns; walks from random points {_fmt(uc.get('lookup_track_ns'), '.1f')} ns; at random points "
                  f"{uc['lookup_ns']:.1f} ns; along rays at one-voxel steps {_fmt(uc.get('lookup_ray_ns'), '.1f')} ns)",
                  None if v is None else v <= RAY_LOOKUP_NS_TARGET))
    if results.get("cancel"):
        worst = max(r["seconds"] for r in results["cancel"].values())
        t.append((f"Cancel latency at {CANCEL_SPP:.0e} spp, worst over the benchmark scenes, <= {CANCEL_TARGET_S} s "
                  f"(measured {worst:.4f} s)", worst <= CANCEL_TARGET_S))
    lc = results.get("load_cancel")
    if lc:
        worst = max(r["cancel_seconds"] for r in lc.values())
        t.append((f"Cancel while loading and building, worst over the benchmark scenes and a dense grid, <= "
                  f"{LOAD_CANCEL_TARGET_S} s (measured {worst:.4f} s)", worst <= LOAD_CANCEL_TARGET_S))
    vp = results.get("viewport")
    if vp:
        t += viewport_targets(vp)
    if results.get("farm"):
        from .farm.bench import farm_targets
        t += farm_targets(results["farm"])
    if results.get("first"):
        from .bench_first import first_render_targets
        t += first_render_targets(results["first"])
    rr = results.get("renders")
    if rr:
        g = max(rr["core_growth_bytes"], rr["engine_growth_bytes"])
        t.append((f"{rr['core_renders']} core and {rr['engine_renders']} engine renders in one process: resident "
                  f"memory growth after the second <= 1 MB (measured {g / 1e6:.3f} MB)", g <= RSS_TARGET_BYTES))
    return t


VIEWPORT_NAMES = {"cloud": "Shipped cloud", "production": "Production cloud"}


def viewport_targets(vp):
    """Issue #12's acceptance, from the Viewport section."""
    t = []
    for name in ("cloud", "production"):
        r = vp.get(name)
        if not r:
            continue
        label, target = VIEWPORT_NAMES[name], VIEW_CHANGE_TARGET_S[name]
        worst = max(v["seconds"] for v in r["views"] + [r["resize"]])
        built = sum(v["loads"] + v["builds"] for v in r["views"] + [r["resize"]])
        t.append((f"{label}: a view change to the first refreshed pixels <= {target * 1e3:g} ms, with no grid read "
                  f"and no structure built (worst of {len(r['views'])} orbit steps and a resize: "
                  f"{worst * 1e3:.1f} ms, {built} loads and builds; a reload takes {r['reload']['seconds'] * 1e3:.0f} ms)",
                  worst <= target and built == 0))
        e = r.get("colour_edit")
        if e:
            t.append((f"{label}: a material colour edit to the first refreshed pixels <= {EDIT_TARGET_S * 1e3:g} ms, "
                      f"no grid reloaded (measured {e['seconds'] * 1e3:.1f} ms, {e['loads']} loads, "
                      f"{e['builds']} structures built)", e["seconds"] <= EDIT_TARGET_S and e["loads"] == 0))
        t.append((f"{label}: a closed viewport frees every grid ({r['grids_after_close']} alive after)",
                  r["grids_after_close"] == 0))
    a, q = (vp.get("cloud") or {}).get("animation"), (vp.get("cloud") or {}).get("sequence")
    if a:
        t.append((f"An animation of {a['frames']} frames over one static VDB reads the grid once (measured "
                  f"{a['loads']} loads)", a["loads"] == 1))
    if q:
        growth = max(q["rss"][2:]) - q["rss"][2] if len(q["rss"]) > 2 else 0
        t.append((f"A VDB sequence of {q['frames']} frames reads one grid per frame and frees the previous: "
                  f"{q['loads']} loads, at most {max(q['alive'])} grids alive, resident memory growth after the "
                  f"third frame {growth / 1e6:.2f} MB (<= 1 MB)",
                  q["loads"] == q["frames"] and max(q["alive"]) <= 2 and growth <= RSS_TARGET_BYTES))
    return t


def viewport_report(vp, base):
    ms = lambda r: f"{r['seconds'] * 1e3:.1f} ms ({r['loads']} loads, {r['builds']} builds)"  # noqa: E731
    L = ["## Viewport", "", f"Command: `{base} --sections viewport`", "",
         "The add-on's viewport (`nimbus.viewport.ViewportRender`) driven headless as Blender drives it "
         "(view_update, then the view with each draw), in a fresh process per scene, "
         f"{'x'.join(map(str, vp['cloud']['res']))} pixels, a "
         "16 samples target. Each figure is the time from the action to the viewport's first refreshed pixels "
         "(the first tile of the new render), with the grids read and majorant structures built on the way.", "",
         "| action | " + " | ".join(VIEWPORT_NAMES[n] for n in ("cloud", "production") if n in vp) + " |",
         "|---|" + "---|" * sum(n in vp for n in ("cloud", "production"))]
    rows = [("first view (the scene loads)", lambda r: ms(r["first_view"])),
            (f"orbit: {VIEWPORT_VIEWS} camera steps, median", lambda r: ms(sorted(r["views"], key=lambda v: v["seconds"])[len(r["views"]) // 2])),
            ("orbit: the slowest step", lambda r: ms(max(r["views"], key=lambda v: v["seconds"]))),
            ("resize of the region", lambda r: ms(r["resize"])),
            ("material colour edit (export and build)", lambda r: ms(r["colour_edit"]) if "colour_edit" in r else "n/a"),
            ("volume object moved (export and build)", lambda r: ms(r["object_move"]) if "object_move" in r else "n/a"),
            ("reload, after the viewport closed", lambda r: ms(r["reload"]))]
    for label, f in rows:
        L.append(f"| {label} | " + " | ".join(f(vp[n]) for n in ("cloud", "production") if n in vp) + " |")
    c = vp.get("cloud", {})
    if "animation" in c:
        a, q = c["animation"], c["sequence"]
        L += ["", f"Animation (Blender's animation render, 16x12, 1 spp): {a['frames']} frames over the shipped cloud's "
              f"static VDB read {a['loads']} grid(s); the {q['frames']}-frame plume sequence (its 4 files repeated) read "
              f"{q['loads']}, with at most {max(q['alive'])} grid(s) alive after any frame and resident memory from "
              f"{min(q['rss']) / 1e6:.0f} to {max(q['rss']) / 1e6:.0f} MB; {q['grids_after']} grid(s) alive after the job."]
    return L + [""]


def scale_report(sc, base):
    ci, n, c, pr = sc["cloud"], sc["nimbus"], sc["cycles"], sc["probe"]
    d, uc, m = sc["delta"], pr["unit_costs"], sc["memory"]
    dims = "x".join(map(str, ci["dims"]))
    gb = lambda v: "n/a" if v is None else f"{v / 1e9:.2f} GB" if v >= 1e9 else f"{v / 1e6:.1f} MB"  # noqa: E731
    sec = lambda v: "n/a" if v is None else f"{v:.2f} s"  # noqa: E731
    L = ["## Scale: a production-size cloud", "",
         f"Command: `{base} --sections scale` (the cloud: `.venv/bin/python "
         f"blender_scenes/make_production_cloud.py --dims {dims}`)", "",
         f"A generated cumulus of {dims} voxels ({ci['voxel_size'] * 1e3:.2f} mm voxels), {ci['active_voxels']:,} "
         f"active voxels ({ci['active_voxels'] / ci['box_voxels']:.1%} of its box); the VDB file is "
         f"{gb(ci['vdb_file_bytes'])}. Each renderer renders it once at {sc['spp']} spp, "
         f"{sc['res'][0]}x{sc['res'][1]}, {BOUNCES} bounces, in a fresh process of its own "
         "(bpy.ops.render.render, as a user renders), one after the other in this run.", "",
         "| | Nimbus (auto) | Cycles |", "|---|---|---|",
         f"| peak RSS, the process tree (the largest of the rows below) | {gb(n['peak_rss'])} | {gb(c['peak_rss'])} |",
         f"| peak RSS, the renderer's own process | {gb(n['self_max_rss'])} | {gb(c['self_max_rss'])} |",
         f"| peak RSS, the largest of its child processes (getrusage; Nimbus: the VDB reader among them, which "
         f"posix_spawn starts inside the parent's memory, so this counts the parent's size at the spawn too) | "
         f"{gb(n['children_max_rss'])} | "
         f"{gb(c['children_max_rss'])} |",
         f"| peak of the tree's summed RSS, sampled every 20 ms | {gb(n['tree_peak_rss_sampled'])} | "
         f"{gb(c['tree_peak_rss_sampled'])} |",
         f"| set-up (Nimbus: load + build; Cycles: sync and build, up to its first sample) | "
         f"{sec(n['setup_seconds'])} | {sec(c['setup_seconds'])} |",
         f"| Nimbus: export from Blender before the load | {sec(n.get('export_seconds'))} | |",
         f"| first finished tile (Cycles: its one full-frame sample), from the render's start | "
         f"{sec(n['first_tile_seconds'])} | {sec(c['first_tile_seconds'])} |",
         f"| the core's first finished tile, from the session's start (stats `first_tile_seconds`) | "
         f"{sec(n.get('core_first_tile_seconds'))} | |",
         f"| render wall time (bpy.ops.render.render) | {sec(n['render_call_seconds'])} | "
         f"{sec(c['render_call_seconds'])} |",
         f"| process wall time (Python, bpy and the file included) | {sec(n['process_wall_seconds'])} | "
         f"{sec(c['process_wall_seconds'])} |",
         f"| native volume memory (grids + hierarchy) | {gb(m['native_bytes'])}, {_fmt(m['ratio'])}x the "
         f"{m['grids_are']} ({gb(m['grid_bytes'])}) | |", "",
         f"Delta tracking on this cloud (a separate process, the core directly, {sc['spp']} spp): "
         f"{d['lookups']:,} lookups, {d['real_collisions']:,} real collisions, {d['shadow_rays']:,} shadow rays; "
         f"free-path lookups per real collision {_fmt(d['free_path_lookups_per_real_collision'])}, lookups per "
         f"shadow ray {_fmt(d['lookups_per_shadow_ray'])}, all lookups per real collision "
         f"{_fmt(d['lookups_per_real_collision'])}. Loading took {pr['load_seconds']:.2f} s, rendering "
         f"{pr['render_seconds']:.2f} s.", "",
         f"Unit costs on this grid (`unit_costs`, one thread): a lookup at random points (out of cache, the worst "
         f"case) {uc['lookup_ns']:.1f} ns; at the tentative collisions of delta-tracked walks with their sun "
         f"shadow rays, read in their order with one reader per ray (as the tracker meets them): from the "
         f"camera, a path per pixel in the render's tile order, {_fmt(uc.get('lookup_render_ns'), '.1f')} ns "
         f"({uc.get('render_lookups', 0):,} lookups), from random points {_fmt(uc.get('lookup_track_ns'), '.1f')} "
         f"ns; along random rays at one-voxel steps {_fmt(uc.get('lookup_ray_ns'), '.1f')} ns; a cell step "
         f"{_fmt(uc.get('visit_ns'), '.1f')} ns (the marginal cost of a cell without an event; setting up a walker "
         f"for a ray adds {_fmt(uc.get('ray_setup_ns'), '.1f')} ns per ray).", ""]
    return L


def report(out, results, figs, cmd):
    L = [f"# Nimbus benchmark ({results['profile']})", "",
         f"Reproduce everything below: `{cmd}`", "",
         f"Date {results['date']}, code {results['code']}, threads {results['threads']}, resolution "
         f"{results['res'][0]}x{results['res'][1]}, {BOUNCES} bounces" + "".join(f" ({s}: {n})" for s, n in SCENE_BOUNCES.items()) + f". Times are wall-clock seconds of this one run, "
         "Nimbus and Cycles side by side in one process; compare ratios, not absolute numbers.", "",
         "## Targets", ""]
    for text, ok in targets(results):
        L.append(f"- {'**not measured**' if ok is None else '**met**' if ok else '**not met**'}: {text}")
    L.append("")
    if results["scenes"]:
        L += ["## References", "",
              "| scene | reference | its own noise (relative MSE) | Cycles cross-check: relative MSE | "
              "channel means (Nimbus / Cycles) |",
              "|---|---|---|---|---|"]
        for scene, r in results["scenes"].items():
            a = r["reference"]
            L.append(f"| {scene} | auto, {results['ref_spp']} spp ({a['seconds']:.1f} s) | {a['noise']:.2e} | "
                     f"{a['rel_mse_vs_cycles']:.2e} "
                     f"(Cycles at {results['cycles_ref_spp']} spp) | "
                     f"{' '.join(f'{m:.4f}' for m in a['mean_nimbus'])} / {' '.join(f'{m:.4f}' for m in a['mean_cycles'])} |")
        L += ["", f"## Equal time ({results['equal_time_budget']} s of sampling)", "",
              f"Command: `{cmd}`", "", f"![equal time]({figs['equal_time']})", "",
              "Relative MSE against the reference when both renderers sample for the same time limit, less the "
              "reference's own noise (its two independent halves give it; see References); ratios per scene "
              f"in the order {', '.join(results['scenes'])}. Wall time adds scene set-up (Nimbus: VDB load and octree; "
              "Cycles: scene sync), shown in the last column. The table is seed 1; "
              + ", ".join(f"`{n}`" for n in SEEDED_ROWS) + " also ran with seeds 2 to "
              f"{results.get('seeds', 1)} at this budget, and the targets take the median over the seeds of "
              "each seed's ratio (per scene: " + "; ".join(
                  f"{s} Cycles / auto " + ", ".join(f"{x / y:.2f}" for x, y in zip(
                      r.get("equal_time_seeds", {}).get("cycles", []), r.get("equal_time_seeds", {}).get("auto", [])))
                  for s, r in results["scenes"].items()) + ").", "",
              "| method | " + " | ".join(results["scenes"]) + " | ratio to Cycles | ratio to delta | wall seconds |",
              "|---|" + "---|" * (len(results["scenes"]) + 3)]
        for name in [m for m, _ in METHODS] + CYCLES_ROWS:
            vals = [r["equal_time"][name] for r in results["scenes"].values()]
            rc = [r["equal_time"][name] / r["equal_time"]["cycles"] for r in results["scenes"].values()]
            rd = [r["equal_time"][name] / r["equal_time"]["delta"] for r in results["scenes"].values()]
            wall = [r["wall_at_equal_time"][name] for r in results["scenes"].values()]
            L.append(f"| {name} | " + " | ".join(f"{v:.2e}" for v in vals) + " | " + ", ".join(f"{x:.3g}" for x in rc)
                     + " | " + ", ".join(f"{x:.3g}" for x in rd) + " | " + ", ".join(f"{x:.1f}" for x in wall) + " |")
        # Issue 11's ablation: efficiency (1 / (MSE x time) at the same time limit, so the MSE
        # ratio) of auto and of auto with each switch flipped, against both Cycles rows.
        L += ["", "### Ablation: efficiency against Cycles", "",
              "Efficiency relative to Cycles = Cycles' relative MSE / the row's, both sampling for the same "
              f"{results['equal_time_budget']} s (> 1: Nimbus is ahead). Cycles runs at the fair settings "
              "(same bounces, no clamping, denoising or adaptive sampling, box filter, no guiding); "
              "`cycles-guided` adds its path guiding (OpenPGL, volumes included). `auto` as the defaults are; "
              "`auto-random` turns the Sobol sampler off (independent random numbers); `auto-reservoir` and "
              "`auto-free-path` force the scatter "
              "sampling that auto picks per scene (here: " +
              ", ".join(f"{s} {_auto_scatter(r)}" for s, r in results["scenes"].items()) +
              "); `auto-distance` turns equiangular sampling of local lights off; `auto-adjoint` turns "
              "adjoint-driven Russian roulette and splitting on; `auto-urm` and `auto-telescoping` estimate "
              "shadow rays by unbiased ray marching and by telescoping (auto: ratio or residual ratio "
              "tracking).", "",
              "| row | " + " | ".join(f"{s}: vs Cycles / guided" for s in results["scenes"]) + " |",
              "|---|" + "---|" * len(results["scenes"])]
        for name in ABLATION:
            cells = []
            for r in results["scenes"].values():
                e = r["equal_time"]
                cells.append(f"{e['cycles'] / e[name]:.2f} / {e['cycles-guided'] / e[name]:.2f}")
            L.append(f"| {name} | " + " | ".join(cells) + " |")
        # Issue 14: adaptive sampling against fixed sampling, each renderer against itself.
        L += ["", "### Adaptive sampling against fixed sampling", "",
              f"Both renderers with their noise threshold at {ADAPTIVE_THRESHOLD} (Cycles' default, its automatic "
              "minimum of samples) against the same renderer with fixed sampling, at the same time limit: "
              "fixed relative MSE / adaptive (> 1: adaptive sampling helps).", "",
              "| renderer | " + " | ".join(results["scenes"]) + " |", "|---|" + "---|" * len(results["scenes"]),
              "| Nimbus (auto) | " + " | ".join(f"{r['equal_time']['auto'] / r['equal_time']['auto-adaptive']:.2f}"
                                                for r in results["scenes"].values()) + " |",
              "| Cycles | " + " | ".join(f"{r['equal_time']['cycles'] / r['equal_time']['cycles-adaptive']:.2f}"
                                         for r in results["scenes"].values()) + " |"]
        L += ["", "## Convergence", ""]
        for scene in results["scenes"]:
            L += [f"Command: `{cmd.split(' --scenes')[0]} --scenes {scene}`", "", f"![{scene}]({figs[scene]})", ""]
    if results.get("depth_table"):
        L += ["## Octree depth on the cloud (the seed's table)", "",
              f"Command: `{cmd.split(' --scenes')[0]} --scenes cloud`", "",
              "The octree is built with a node-visit cost of 0.05 lookups here, so that the depth cap rather than "
              "the cost model limits refinement. Time split estimated from the counters times the measured unit costs "
              f"({results['unit_costs']['lookup_ns']:.1f} ns per lookup, "
              f"{_fmt(results['unit_costs'].get('visit_ns'), '.1f')} ns per node visit), in thread-seconds.", "",
              "| depth | node visits (delta / decomp) | lookups delta | lookups decomposition | time lookups d / dc | "
              "time traversal d / dc | rest d / dc |", "|---|---|---|---|---|---|---|"]
        for depth in (1, 4, 8, 16):
            d = next(r for r in results["depth_table"] if r["depth"] == depth and r["method"] == "delta")
            c = next(r for r in results["depth_table"] if r["depth"] == depth and r["method"] == "decomposition")
            L.append(f"| {depth} | {_fmt(d['node_visits'], ',')} / {_fmt(c['node_visits'], ',')} | {d['lookups']:,} | {c['lookups']:,} | "
                     f"{d['t_lookups']:.3f} / {c['t_lookups']:.3f} s | {d['t_traversal']:.3f} / {c['t_traversal']:.3f} s"
                     f" | {d['t_rest']:.3f} / {c['t_rest']:.3f} s |")
        L.append("")
    tp = results.get("throughput")
    if tp:
        L += ["## Throughput (cloud, auto)", "", f"Command: `{cmd.split(' --scenes')[0]} --scenes cloud`", "",
              f"- samples/s: {tp['samples_per_s']:,.0f} (1 thread: {tp['samples_per_s_1_thread']:,.0f}; "
              f"2 threads / 1 thread = {tp['scaling_2_over_1']:.2f})",
              f"- lookups/s: {tp['lookups_per_s']:,.0f}; {tp['ns_per_lookup']:.1f} ns per lookup at random points"
              f" ({_fmt(tp.get('ns_per_lookup_along_rays'), '.1f')} along rays at one-voxel steps, "
              f"{_fmt(tp.get('ns_per_lookup_tracked'), '.1f')} at a tracker's tentative collisions); "
              f"{_fmt(tp['ns_per_node_visit'], '.1f')} ns per cell step (marginal; "
              f"{_fmt(tp.get('ns_per_ray_setup'), '.1f')} ns per ray to set up a walker)",
              f"- lookups per real collision: {tp['lookups_per_real_collision']:.2f}",
              f"- memory: grid {tp['grid_bytes'] / 1e6:.2f} MB + hierarchy {tp['octree_bytes'] / 1e6:.2f} MB vs the "
              f"VDB's in-core size {tp['vdb_bytes'] / 1e6:.2f} MB (ratio {_fmt(tp['memory_ratio'])}); image buffers "
              f"{tp['image_bytes'] / 1e6:.2f} MB", ""]
    lk = results.get("lookups")
    if lk:
        L += ["## Lookups per collision (default settings)", "", f"Command: `{results.get('base_cmd', cmd)} --sections lookups`",
              "", f"{results['lookup_spp']} spp at {results['res'][0]}x{results['res'][1]}, the same seed for every "
              "method; delta's shadow rays are ratio-tracked, decomposition's residual-ratio-tracked (auto). A lookup is "
              "one evaluation of one grid at one point; free-path and shadow lookups are counted apart where the core "
              "reports them (n/a: it does not).", "",
              "| scene | method (chosen) | lookups | free-path lookups / real collision | shadow lookups / shadow ray | "
              "all lookups / real collision | lookups / delta's |", "|---|---|---|---|---|---|---|"]
        for scene, r in lk.items():
            for method in ("delta", "decomposition", "auto"):
                m = r[method]
                L.append(f"| {scene} | {method} ({m['chosen']}) | {m['lookups']:,} | "
                         f"{_fmt(m['free_path_lookups_per_real_collision'])} | {_fmt(m['lookups_per_shadow_ray'])} | "
                         f"{_fmt(m['lookups_per_real_collision'])} | {m['lookups'] / max(1, r['delta']['lookups']):.3f} |")
        L += ["", "Models chosen by auto: " + "; ".join(f"{scene}: {', '.join(r['auto']['volumes'])}"
                                                        for scene, r in lk.items()), ""]
    sc = results.get("scale")
    if sc:
        L += scale_report(sc, results.get("base_cmd", cmd))
    if results.get("viewport"):
        L += viewport_report(results["viewport"], results.get("base_cmd", cmd))
    if results.get("farm"):
        from .farm.bench import farm_report
        L += farm_report(results["farm"], results.get("base_cmd", cmd))
    if results.get("first"):
        from .bench_first import first_render_report
        L += first_render_report(results["first"], results.get("base_cmd", cmd))
    if results.get("cancel"):
        L += ["## Cancel latency", "", f"Command: `{cmd}`", "",
              f"Each scene renders at {CANCEL_SPP:,} spp; after some seconds of sampling, `cancel()`; the time is from "
              "the call until every worker has stopped.", "",
              "| scene | sampled before cancel, s | cancel to done, s |", "|---|---|---|"]
        for scene, r in results["cancel"].items():
            L.append(f"| {scene} | {r['sampled_seconds']:.2f} | {r['seconds']:.4f} |")
        L.append("")
    lc = results.get("load_cancel")
    if lc:
        L += ["## Cancel while loading", "", f"Command: `{cmd}`", "",
              "Each scene loads once to measure its load time (VDB reads, octree builds), then loads again and is "
              "cancelled halfway through that time; the time is from `cancel()` until the loader is done.", "",
              "| scene | load, s | cancel to done, s | cancelled | progress at cancel | stage at cancel |",
              "|---|---|---|---|---|---|"]
        for scene, r in lc.items():
            L.append(f"| {scene} | {r['load_seconds']:.3f} | {r['cancel_seconds']:.4f} | {r['cancelled']} | "
                     f"{r['progress_at_cancel']:.2f} | {r['stage_at_cancel']} |")
        L.append("")
    rr = results.get("renders")
    if rr:
        L += ["## Consecutive renders in one process", "", f"Command: `{cmd}`", "",
              f"{rr['scene']}: {rr['core_renders']} core sessions (1 spp), then {rr['engine_renders']} engine renders "
              "(bpy.ops.render.render, 1 spp, 25 % resolution); resident memory after each.", "",
              f"- core: first {rr['core_rss'][0] / 1e6:.1f} MB, after the second {rr['core_rss'][1] / 1e6:.1f} MB, "
              f"growth after the second {rr['core_growth_bytes'] / 1e6:.3f} MB",
              f"- engine: first {rr['engine_rss'][0] / 1e6:.1f} MB, after the second {rr['engine_rss'][1] / 1e6:.1f} "
              f"MB, growth after the second {rr['engine_growth_bytes'] / 1e6:.3f} MB", ""]
    if results.get("stability"):
        L += ["## Stability on stress media", "", f"Command: `{cmd}`", "", f"![stability]({figs['stability']})", "",
              "| medium | method | mean (R G B) | exact | largest weight | NaN/Inf | diverged |",
              "|---|---|---|---|---|---|---|"]
        for r in results["stability"]:
            L.append(f"| {r['medium']} | {r['method']} | {' '.join(f'{v:.4f}' for v in r['mean'])} | "
                     f"{' '.join(f'{v:.4f}' for v in r['exact'])} | {r['max_weight']:.3g} | {r['nonfinite']} | "
                     f"{r['diverged']} |")
        L.append("")
    if results.get("variance"):
        from .bench_variance import variance_report
        v = results["variance"]
        L += variance_report(v, f"{results.get('base_cmd', cmd)} --sections variance --scenes {','.join(v['scenes'])}")
    (out / "report.md").write_text("\n".join(L) + "\n")


def parse_dims(text):
    try:
        dims = tuple(int(v) for v in text.lower().split("x"))
    except ValueError:
        dims = ()
    if len(dims) != 3 or min(dims) < 8:
        raise argparse.ArgumentTypeError(f"expected XxYxZ with every side >= 8, not '{text}'")
    return dims


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--scale-worker"]:  # one render of the Scale section (or a viewport run), in its own process
        cfg = json.loads(argv[1])
        return viewport_worker(cfg) if cfg.get("mode") == "viewport" else scale_worker(cfg)
    ap = argparse.ArgumentParser(prog="build.py bench")
    ap.add_argument("--quick", action="store_true", help="small images and budgets (a smoke run, < 5 minutes)")
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated: " + ", ".join(SCENES))
    ap.add_argument("--sections", default=",".join(SECTIONS), help="comma-separated: " + ", ".join(SECTIONS))
    ap.add_argument("--scale-dims", type=parse_dims,
                    help="the Scale section's generated cloud, XxYxZ voxels (default 1024x512x1024; --quick: 64x32x64)")
    ap.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    ap.add_argument("--out", help="output folder (default bench/results/<date>[-quick])")
    args = ap.parse_args(argv)
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        if s not in SCENES:
            raise SystemExit(f"bench: unknown scene '{s}' (available: {', '.join(SCENES)})")
    sections = [s for s in args.sections.split(",") if s]
    for s in sections:
        if s not in SECTIONS:
            raise SystemExit(f"bench: unknown section '{s}' (available: {', '.join(SECTIONS)})")
    profile = "quick" if args.quick else "full"
    p = PROFILES[profile]
    scale_dims = args.scale_dims or p["scale_dims"]
    date = datetime.date.today().isoformat()
    out = Path(args.out) if args.out else REPO / "bench" / "results" / (date + ("-quick" if args.quick else ""))
    out.mkdir(parents=True, exist_ok=True)
    cmd = "python3 build.py bench" + (" --quick" if args.quick else "") + \
        (f" --scenes {','.join(scenes)}" if scenes != list(SCENES) else "") + \
        (f" --sections {','.join(sections)}" if sections != SECTIONS else "") + \
        (f" --scale-dims {'x'.join(map(str, scale_dims))}" if args.scale_dims else "") + \
        (f" --threads {args.threads}" if args.threads else "")

    base_cmd = "python3 build.py bench" + (" --quick" if args.quick else "") + \
        (f" --threads {args.threads}" if args.threads else "")
    b = Bench(p, args.threads)
    results = {"base_cmd": base_cmd, "profile": profile, "date": date, "code": code_version(), "threads": args.threads or "all",
               "res": p["res"], "ref_spp": p["ref_spp"], "cycles_ref_spp": p["cycles_ref_spp"],
               "lookup_spp": p["lookup_spp"], "equal_time_budget": p["budgets"][-1], "seeds": p.get("seeds", 1),
               "sections": sections,
               "scenes": {}}
    descs = {}
    for scene in scenes:
        descs[scene] = b.export(scene)
        if "scenes" not in sections:
            continue
        desc = descs[scene]
        ref, cyc, secs, cached, noise = reference(b, scene, desc)
        conv = convergence(b, scene, desc, ref, noise)
        names = [m for m, _ in METHODS] + CYCLES_ROWS
        results["scenes"][scene] = {
            "reference": {"seconds": secs, "cached": cached, "rel_mse_vs_cycles": rel_mse(cyc, ref) - noise,
                          "noise": noise,
                          "mean_nimbus": ref[..., :3].mean(axis=(0, 1)).tolist(),
                          "mean_cycles": cyc[..., :3].mean(axis=(0, 1)).tolist()},
            "convergence": conv,
            "equal_time": {n: at_budget(conv, n, p["budgets"][-1]) for n in names},
            "wall_at_equal_time": {n: wall_at_budget(conv, n, p["budgets"][-1]) for n in names},
            "samples_at_equal_time": {n: samples_at_budget(conv, n, p["budgets"][-1]) for n in names},
            "equal_time_seeds": {n: seeded_at_budget(conv, n, p["budgets"][-1]) for n in SEEDED_ROWS},
        }
    cloud = b.export("cloud")
    if {"throughput", "depth"} & set(sections):
        costs = b.core.native.unit_costs(dict(cloud, settings={}), p["unit_cost_n"])
        results["unit_costs"] = dict(costs)
    if "throughput" in sections:
        results["throughput"] = throughput(b, cloud, costs)
    results["depth_table"] = depth_table(b, cloud, costs) if "depth" in sections and "cloud" in scenes else []
    if "lookups" in sections:
        log("lookups per collision")
        results["lookups"] = lookups_section(b, {s: (cloud if s == "cloud" else b.export(s)) for s in LOOKUP_SCENES})
    if "scale" in sections:
        results["scale"] = scale_section(b, scale_dims, p["scale_res"])
    if "viewport" in sections:
        results["viewport"] = viewport_section(b, scale_dims, p["scale_res"])
    if "farm" in sections:
        from .farm.bench import farm_section
        results["farm"] = farm_section(profile, log)
    if "first" in sections:
        from .bench_first import first_render_section
        results["first"] = first_render_section(profile, rel_mse, log)
    if "cancel" in sections and descs:
        log("cancel latency")
        results["cancel"] = cancel_latency(b, descs)
    if "load_cancel" in sections and descs:
        log("cancel while loading")
        results["load_cancel"] = load_cancel(b, descs)
    if "renders" in sections:
        log("consecutive renders")
        results["renders"] = repeated_renders(b, "cloud", cloud)
    if "stability" in sections:
        log("stability")
        results["stability"] = stability(p["stress_n"])
    if "variance" in sections:
        from .bench_variance import SCENES as VARIANCE_SCENES, variance_section
        results["variance"] = variance_section(b, profile, [s for s in scenes if s in VARIANCE_SCENES] or ["cloud"],
                                               bounces, log)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    figs = charts(out, results, cmd)
    report(out, results, figs, cmd)
    log(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    import os
    code = main()
    sys.stdout.flush()
    os._exit(code)
