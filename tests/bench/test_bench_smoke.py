"""The benchmark's quick profile as a smoke test: it runs, writes the report,
charts and JSON, and every number in it is finite (no speed assertions)."""
import json
import math

import pytest
from conftest import run_python


def finite_numbers(x, path="results"):
    if isinstance(x, dict):
        for k, v in x.items():
            yield from finite_numbers(v, f"{path}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from finite_numbers(v, f"{path}[{i}]")
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield path, x


# One of the scenes (the sun-lit cloud, which the depth table needs): every row runs, and
# every section but the viewport's, which test_viewport_section runs on its own. The rows
# are the same code on every scene; CI's time is better spent on the agreement tests.
SMOKE_SCENES = ["cloud"]
SMOKE_SECTIONS = ["scenes", "throughput", "depth", "lookups", "scale", "farm", "first", "cancel", "load_cancel",
                  "renders", "stability"]


@pytest.mark.ray  # its Farm section starts local Ray clusters (see build.py test_suite)
def test_quick_benchmark(tmp_path):
    out = tmp_path / "bench"
    run_python(["-m", "nimbus.bench", "--quick", "--scenes", ",".join(SMOKE_SCENES), "--sections",
                ",".join(SMOKE_SECTIONS), "--out", str(out)], timeout=900)
    report = (out / "report.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert report.startswith("# Nimbus benchmark (quick)")
    assert "python3 build.py bench --quick" in report
    assert set(results["scenes"]) == set(SMOKE_SCENES)
    for png in ["equal_time.png", "stability.png"] + [f"convergence_{s}.png" for s in results["scenes"]]:
        assert (out / png).stat().st_size > 1000, png
        assert f"({png})" in report
    numbers = list(finite_numbers(results))
    assert len(numbers) > 100
    bad = [p for p, v in numbers if not math.isfinite(v)]
    assert not bad, bad[:10]
    for scene in results["scenes"].values():
        assert {"cycles", "cycles-guided", "auto", "delta", "spectral-decomposition", "auto-random", "auto-reservoir",
                "auto-free-path", "auto-distance", "auto-adjoint", "auto-adaptive", "auto-urm", "auto-telescoping",
                "cycles-adaptive"} <= set(scene["equal_time"])
        scatter = {r["method"]: r["scatter"] for r in scene["convergence"] if "scatter" in r}
        assert scatter["auto-reservoir"] == "reservoir" and scatter["auto-free-path"] == "free-path"
        shadow = {r["method"]: r["shadow"] for r in scene["convergence"] if "shadow" in r}
        assert shadow["auto-urm"] == "unbiased-ray-marching" and shadow["auto-telescoping"] == "telescoping"
    assert "### Ablation: efficiency against Cycles" in report
    assert "### Adaptive sampling against fixed sampling" in report
    assert "auto's efficiency at least 4x Cycles' on every benchmark scene (median of 2 seeded runs" in report
    for scene in results["scenes"].values():  # the headline rows ran with a second seed: other images
        seeds = scene["equal_time_seeds"]
        assert set(seeds) == {"auto", "cycles", "cycles-guided"} and all(len(v) == 2 for v in seeds.values())
        assert seeds["auto"][0] == scene["equal_time"]["auto"] and seeds["auto"][1] != seeds["auto"][0]
        assert seeds["cycles"][1] != seeds["cycles"][0]
    assert "auto's variance per sample (relMSE x spp) at most Cycles' on every benchmark scene" in report
    for scene in results["scenes"].values():  # Cycles' samples at equal time, from its progress text
        assert scene["samples_at_equal_time"]["cycles"] > 0 and scene["samples_at_equal_time"]["auto"] > 0
    assert "met" in report and len(results["depth_table"]) == 8
    # Lookups per collision on the shipped cloud and the mesh-derived fog box
    assert set(results["lookups"]) == {"cloud", "fog_box"}
    for r in results["lookups"].values():
        assert r["delta"]["chosen"] == "delta" and r["decomposition"]["chosen"] == "decomposition"
        assert r["delta"]["real_collisions"] > 0 and r["delta"]["shadow_rays"] > 0
    assert "fog_box, default settings: decomposition at most 1/2 the lookups of delta" in report
    # The Scale section runs on a tiny generated cloud in --quick (never the production size)
    sc = results["scale"]
    assert sc["cloud"]["dims"] == [64, 32, 64]
    assert sc["cloud"]["active_voxels"] == sc["cloud"]["nonzero_voxels"] > 0  # zero voxels stay inactive
    assert sc["cloud"]["active_voxels"] < sc["cloud"]["box_voxels"]
    for engine in ("nimbus", "cycles"):
        e = sc[engine]
        assert e["peak_rss"] >= e["self_max_rss"] > 50e6
        assert 0 < e["setup_seconds"] <= e["render_call_seconds"] <= e["process_wall_seconds"]
        assert 0 < e["first_tile_seconds"] <= e["render_call_seconds"]
    assert sc["nimbus"]["stats"]["lookups"] > 0 and sc["delta"]["real_collisions"] > 0
    uc = sc["probe"]["unit_costs"]
    assert uc["lookup_ns"] > 0 and uc["lookup_track_ns"] > 0
    assert uc["lookup_render_ns"] > 0 and uc["render_lookups"] > 0  # the camera's paths meet the cloud
    assert "## Scale: a production-size cloud" in report
    # The Farm section (issue 13): both runs rendered every range; a multi-frame job ships each file once
    fm = results["farm"]
    assert fm["runs"]["1"]["tasks"] == fm["runs"]["2"]["tasks"] == fm["ranges"]
    assert fm["runs"]["2"]["pids"] == 2 and fm["throughput_ratio"] > 0 and 0 < fm["task_overhead_share"] < 1
    f = fm["frames_job"]
    assert f["tasks"] == f["frames"] and list(f["fetched_bytes_per_node"].values()) == [f["files_bytes"]]
    assert "## Farm" in report and "Farm: throughput with 2 workers over 1" in report
    first = results["first"]  # the First render section (issue 14): the shipped command, denoised
    assert 0 < first["rel_mse"] < first["raw_rel_mse"] and first["wall_seconds"] > 0
    assert "## First render" in report and "First render: `python3 build.py render`" in report
    for text in ("Production cloud: Nimbus peak RSS <= Cycles'", "Production cloud: set-up (load + build)",
                 "Production cloud: native volume memory", "Delta, production cloud: lookups per shadow ray",
                 "a lookup inside a render (at a tracker's tentative collisions along its rays, paths from the "
                 "camera in render order) <= 40 ns"):
        assert text in report, text


def test_viewport_section(tmp_path):
    """The Viewport section (issue 12) drives the add-on's viewport on the shipped cloud and the
    (quick: tiny) generated cloud: view changes read and build nothing, a closed viewport keeps
    no grid, an animation over a static VDB reads it once (counts, no speed assertions)."""
    out = tmp_path / "bench"
    run_python(["-m", "nimbus.bench", "--quick", "--sections", "viewport", "--out", str(out)], timeout=600)
    report = (out / "report.md").read_text()
    vp = json.loads((out / "results.json").read_text())["viewport"]
    assert "## Viewport" in report and vp["production_dims"] == [64, 32, 64]
    for name in ("cloud", "production"):
        r = vp[name]
        assert r["first_view"]["loads"] == 1 and r["reload"]["loads"] == 1
        assert all(v["loads"] == 0 and v["builds"] == 0 for v in r["views"] + [r["resize"]])
        assert r["colour_edit"]["loads"] == 0 and r["grids_after_close"] == 0
        assert all(0 < v["seconds"] < 60 for v in r["views"])
    a, q = vp["cloud"]["animation"], vp["cloud"]["sequence"]
    assert a["loads"] == 1 and a["grids_after"] == 0
    assert q["loads"] == q["frames"] == 20 and max(q["alive"]) <= 2 and q["grids_after"] == 0
    for text in ("Shipped cloud: a view change to the first refreshed pixels <= 50 ms",
                 "Production cloud: a material colour edit", "A VDB sequence of 20 frames"):
        assert text in report, text


def test_sections(tmp_path):
    """--sections runs only what it names; an unknown one is an error."""
    out = tmp_path / "bench"
    run_python(["-m", "nimbus.bench", "--quick", "--sections", "lookups", "--out", str(out)], timeout=600)
    report = (out / "report.md").read_text()
    results = json.loads((out / "results.json").read_text())
    assert "--sections lookups" in report and "## Lookups per collision" in report
    assert "## Equal time" not in report and "## Scale" not in report and "## Stability" not in report
    assert results["scenes"] == {} and "scale" not in results and set(results["lookups"]) == {"cloud", "fog_box"}
    proc = run_python(["-m", "nimbus.bench", "--quick", "--sections", "nope", "--out", str(out)], check=False)
    assert proc.returncode != 0 and "unknown section 'nope'" in proc.stderr


def test_reference_does_not_share_the_measured_renders_random_numbers():
    # The equal-time renders use seed 1; a reference rendered with it would repeat their
    # first samples (auto's error would look smaller than it is).
    code = """
import inspect
from nimbus import bench
src = inspect.getsource(bench.reference)
print("RESULT", bench.REFERENCE_SEED, "REFERENCE_SEED" in src)
"""
    out = run_python(["-c", code]).stdout.split("RESULT")[-1].split()
    assert int(out[0]) != 1 and out[1] == "True"


def test_per_sample_variance_recovers_a_known_variance():
    # Renders of spp samples each, of pixels whose one-sample variance is known: the estimate
    # is within 4 of its own standard errors (chi-square: sqrt(2 / ((renders - 1) pixels))).
    code = """
import numpy as np
from nimbus.bench_variance import per_sample_variance
rng = np.random.default_rng(3)
renders, pixels, spp = 6, 20000, 16
sigma2 = rng.uniform(0.5, 2.0, size=(pixels, 3))  # one sample's variance per pixel and channel
mean = rng.uniform(0.0, 1.0, size=(pixels, 3))
imgs = mean + rng.normal(size=(renders, pixels, 3)) * np.sqrt(sigma2 / spp)
print("RESULT", per_sample_variance(imgs, spp), sigma2.mean(), np.sqrt(2.0 / ((renders - 1) * pixels * 3)))
"""
    est, exact, rel_se = map(float, run_python(["-c", code]).stdout.split("RESULT")[-1].split())
    assert abs(est - exact) <= 4 * rel_se * exact, (est, exact, rel_se)


def test_variance_section(tmp_path):
    """The Variance section (issue 11, item 0) on the quick profile: every row ran for both
    renderers, and the light split adds up: the sun's image and the world's sum to the whole
    scene's (light is linear), in either renderer, within 4 standard errors of the means."""
    out = tmp_path / "bench"
    run_python(["-m", "nimbus.bench", "--quick", "--scenes", "cloud", "--sections", "variance", "--out", str(out)],
               timeout=600)
    report = (out / "report.md").read_text()
    v = json.loads((out / "results.json").read_text())["variance"]
    assert "## Where the variance comes from" in report and "--sections variance --scenes cloud" in report
    rows = {(r["lights"], r["bounces"]): r for r in v["scenes"]["cloud"]}
    assert set(rows) == {("all", 0), ("all", 1), ("all", 8), ("lamps", 8), ("world", 8)}
    assert set(rows[("all", 8)]["nimbus"]) == {"auto", "auto, unbiased ray-marching shadows",
                                               "auto, telescoping shadows", "auto, reservoir scatter vertices"}
    n = v["spp"] * v["seeds"] * v["pixels"]["cloud"]
    for who in ("nimbus", "cycles"):
        part = [rows[k][who]["auto"] if who == "nimbus" else rows[k][who] for k in (("all", 8), ("lamps", 8), ("world", 8))]
        assert all(p["variance"] > 0 and math.isfinite(p["variance"]) for p in part)
        se = math.sqrt(sum(p["variance"] for p in part) / n)
        assert abs(part[0]["mean"] - part[1]["mean"] - part[2]["mean"]) <= 4 * se, (who, part, se)
        # More bounces bring more light (the means grow with the scattering order).
        means = [(rows[("all", b)][who]["auto"] if who == "nimbus" else rows[("all", b)][who])["mean"] for b in (0, 1, 8)]
        assert means[0] < means[1] < means[2], (who, means)
