"""The farm on Ray (issue 13): sample ranges merged exactly, frames, lost workers, a
restarted driver, scene errors and files shipped through the object store.

Every test but the local-mode one uses one cluster started here (`ray start --head`, two
CPUs, so two worker processes render at once), with a node cache of its own."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ADDON, ROOT, SCENES, render_cli

from nimbus.farm import bench as farm_bench, layers

RES = "40x30"
pytestmark = pytest.mark.ray  # local Ray clusters: run apart (see build.py test_suite)


def env(cache):
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ADDON), os.environ.get("PYTHONPATH", "")]),
                NIMBUS_FARM_CACHE=str(cache))


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    cache = tmp_path_factory.mktemp("node-cache")
    with farm_bench.cluster(2, cache) as address:
        yield {"address": address, "cache": cache}


def farm(*args, cache, check=True, timeout=600):
    proc = subprocess.run([sys.executable, "-m", "nimbus.farm", *map(str, args)], capture_output=True, text=True,
                          env=env(cache), timeout=timeout, cwd=ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def summary(proc):
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith("nimbus: engine=nimbus "), proc.stdout
    return dict(kv.split("=", 1) for kv in line.split()[1:])


def single(blend, out, *flags):
    """The single-process render of the same samples: the reference of every merge."""
    render_cli(blend, "--multilayer", "--out", out, *flags)
    return layers.read_layers(out)[0]


def assert_same_render(merged, ref):
    """Issue 13's bound, on every pass: |a - b| <= 1e-5 max(|a|, |b|) + 1e-7 per pixel."""
    assert sorted(merged) == sorted(ref)
    for name in ref:
        a, b = merged[name][0].astype(np.float64), ref[name][0].astype(np.float64)
        bound = 1e-5 * np.maximum(np.abs(a), np.abs(b)) + 1e-7
        bad = np.abs(a - b) > bound
        assert not bad.any(), f"{name}: {bad.sum()} pixels differ, worst {np.abs(a - b).max()}"
    assert ref["Combined"][0][..., :3].std() > 0


def copy_scene(src_blend, vdbs, dst):
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(SCENES / src_blend, dst / src_blend)
    for v in vdbs:
        shutil.copy(SCENES / v, dst / v)
    return dst / src_blend


def test_four_ranges_merge_into_the_single_render(cluster, tmp_path):
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    out = tmp_path / "out" / "grey.exr"
    proc = farm(blend, "--address", cluster["address"], "--spp", 16, "--chunks", 4, "--res", RES,
                "--out", out, "--stats", tmp_path / "stats.json", cache=cluster["cache"])
    s = summary(proc)
    assert s["farm"] == "4" and s["spp"] == "16"
    merged, _ = layers.read_layers(out)
    assert (merged["Sample Count"][0] == 16).all()
    assert out.with_suffix(".png").is_file()
    assert_same_render(merged, single(blend, tmp_path / "single.exr", "--spp", 16, "--res", RES))
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert sorted((r["offset"], r["spp"]) for r in stats["records"]) == [(0, 4), (4, 4), (8, 4), (12, 4)]
    # The ranges are different samples (a merge of four copies of one range would also be "16").
    parts = sorted(out.parent.glob(".nimbus-farm/*/*.exr"))
    assert len(parts) == 4
    first, second = (layers.read_layers(p)[0]["Combined"][0] for p in parts[:2])
    assert not np.array_equal(first, second)
    # Files go to a node once: the .blend and its VDB, whatever the number of tasks.
    shipped = blend.stat().st_size + (blend.parent / "small_cloud.vdb").stat().st_size
    assert sum(stats["fetched_bytes_per_node"].values()) == shipped == stats["shipped_bytes"]


def test_an_animation_of_three_frames_in_two_ranges_each_on_a_local_cluster(tmp_path):
    """Without --address the driver starts its own cluster on this machine."""
    blend = copy_scene("plume_sequence.blend", [f"plume_{k:04d}.vdb" for k in range(1, 5)], tmp_path / "scene")
    out = tmp_path / "out" / "plume.exr"
    proc = farm(blend, "--frames", "1-3", "--chunks", 2, "--spp", 8, "--workers", 2, "--out", out,
                "--stats", tmp_path / "stats.json", cache=tmp_path / "cache")
    s = summary(proc)
    assert s["farm"] == "6" and s["frames"] == "1-3"
    frames = [out.with_name(f"plume_{f:04d}.exr") for f in (1, 2, 3)]
    assert all(f.is_file() and f.with_suffix(".png").is_file() for f in frames)
    assert sum(ln.startswith("frame ") for ln in proc.stdout.splitlines()) == 3
    imgs = [layers.read_layers(f)[0] for f in frames]
    assert not np.array_equal(imgs[0]["Combined"][0], imgs[2]["Combined"][0])  # the plume rises, the camera moves
    render_cli(blend, "--multilayer", "--spp", 8, "--frames", "2", "--out", tmp_path / "ref_#.exr")
    assert_same_render(imgs[1], layers.read_layers(tmp_path / "ref_2.exr")[0])
    # The sequence's files of frames 1-3 only (plume_0004.vdb is not needed), each sent once.
    stats = json.loads((tmp_path / "stats.json").read_text())
    need = blend.stat().st_size + sum((blend.parent / f"plume_{k:04d}.vdb").stat().st_size for k in (1, 2, 3))
    assert stats["shipped_bytes"] == need == sum(stats["fetched_bytes_per_node"].values())


KILLER = """
import json, os, signal, time, ray
ray.init(address=%r, log_to_driver=False, logging_level="error")
from nimbus.farm.tasks import running
deadline = time.monotonic() + 120
while time.monotonic() < deadline:
    for where in running().values():  # found through Ray: the worker that renders a range now
        try:
            if not open("/proc/%%d/cmdline" %% where["pid"], "rb").read().startswith(b"ray::render_range"):
                continue  # (not a Ray worker rendering a range: never kill another process)
            os.kill(where["pid"], signal.SIGKILL)
        except (ProcessLookupError, FileNotFoundError):
            continue  # it finished between the look and the kill
        print("KILLED " + json.dumps(where), flush=True)
        raise SystemExit(0)
    time.sleep(0.01)
print("KILLED null")
"""


def test_a_worker_killed_mid_task_is_retried_and_the_image_is_the_same(cluster, tmp_path):
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    out = tmp_path / "out" / "grey.exr"
    flags = ["--spp", 512, "--res", RES]
    killer = subprocess.Popen([sys.executable, "-c", KILLER % cluster["address"]], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env("/nonexistent"))
    time.sleep(3)  # (connected before the job starts)
    proc = farm(blend, "--address", cluster["address"], "--chunks", 2, "--out", out, "--stats",
                tmp_path / "stats.json", *flags, cache=cluster["cache"])
    kout, kerr = killer.communicate(timeout=120)
    victim = json.loads(next(ln[7:] for ln in kout.splitlines() if ln.startswith("KILLED ")))
    assert victim is not None, "no task was seen running: " + kerr[-2000:]
    assert summary(proc)["farm"] == "2"
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):  # its render died with it (PR_SET_PDEATHSIG)
        os.kill(victim["render_pid"], 0)
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert len(stats["records"]) == 2 and victim["pid"] not in {r["pid"] for r in stats["records"]}
    merged, _ = layers.read_layers(out)
    assert (merged["Sample Count"][0] == 512).all()  # no range lost, none counted twice
    assert_same_render(merged, single(blend, tmp_path / "single.exr", *flags))


def test_a_restarted_driver_resumes_without_rendering_finished_ranges(cluster, tmp_path):
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    out = tmp_path / "out" / "grey.exr"
    args = [sys.executable, "-m", "nimbus.farm", blend, "--address", cluster["address"], "--chunks", 4,
            "--spp", 32, "--res", RES, "--threads", 1, "--out", out]
    driver = subprocess.Popen(list(map(str, args)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env(cluster["cache"]), cwd=ROOT)
    deadline = time.monotonic() + 300
    while not list(out.parent.glob(".nimbus-farm/*/*.json")) and time.monotonic() < deadline:
        time.sleep(0.02)
    driver.kill()  # the driver dies; its tasks go with it
    driver.wait()
    kept = len(list(out.parent.glob(".nimbus-farm/*/*.json")))
    assert 1 <= kept, "no range finished before the driver was killed"
    if kept == 4:
        pytest.fail("every range finished before the kill: nothing left to resume")
    proc = farm(*args[3:], cache=cluster["cache"])
    assert f"{kept} of 4 ranges already rendered" in proc.stdout
    assert summary(proc)["farm"] == str(4 - kept)  # renders counted: only the missing ranges
    merged, _ = layers.read_layers(out)
    assert_same_render(merged, single(blend, tmp_path / "single.exr", "--spp", 32, "--res", RES))


def test_a_missing_vdb_fails_the_job_with_its_path(cluster, tmp_path):
    blend = copy_scene("grey_small.blend", [], tmp_path / "scene")  # the VDB is not copied
    vdb = blend.parent / "small_cloud.vdb"
    shipped = farm(blend, "--address", cluster["address"], "--spp", 4, "--chunks", 2, "--res", RES,
                   "--out", tmp_path / "a.exr", cache=cluster["cache"], check=False)
    assert shipped.returncode == 1 and str(vdb) in shipped.stderr, shipped.stderr
    # With --shared-fs the workers find out: the render's own error, once, not retried.
    shared = farm(blend, "--address", cluster["address"], "--spp", 4, "--chunks", 2, "--res", RES, "--shared-fs",
                  "--out", tmp_path / "b.exr", cache=cluster["cache"], check=False)
    assert shared.returncode == 1 and str(vdb) in shared.stderr, shared.stderr
    assert summary(shared)["farm"] == "0"
    assert not (tmp_path / "b.exr").exists()


def test_files_reach_a_worker_through_the_object_store(cluster, tmp_path):
    """The driver ships, then the scene's folder disappears: the workers never needed it."""
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    ref = single(blend, tmp_path / "single.exr", "--spp", 8, "--res", RES)
    out = tmp_path / "out" / "grey.exr"
    code = f"""
import shutil, sys
from nimbus.farm import driver
f = driver.Farm.from_argv([{str(blend)!r}, "--address", {cluster['address']!r}, "--spp", "8", "--chunks", "2",
                           "--res", {RES!r}, "--out", {str(out)!r}])
f.prepare().connect().ship()
shutil.move({str(blend.parent)!r}, {str(tmp_path / 'hidden')!r})
f.run()
print(f.summary())
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env(cluster["cache"]),
                          timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not blend.exists() and summary(proc)["farm"] == "2"
    assert_same_render(layers.read_layers(out)[0], ref)


def test_refusals_name_what_cannot_be_merged(tmp_path):
    for flags, words in ((["--time-limit", "5"], "--time-limit"), (["--engine", "cycles"], "Nimbus"),
                         (["--spp", "2", "--chunks", "3"], "--chunks 3"),
                         (["--adaptive-threshold", "0.01"], "adaptive sampling")):
        proc = farm("grey_small", *flags, "--out", tmp_path / "x.exr", cache=tmp_path / "cache", check=False)
        assert proc.returncode == 1 and words in proc.stderr, (flags, proc.stderr)


def test_render_on_farm_from_blender(cluster, tmp_path):
    """Issue 13, item 6: the operator submits the saved .blend through the driver (a
    subprocess: Ray stays out of Blender), shows its progress and loads the merged frame into
    an Image; it refuses a file never saved and a time limit."""
    from conftest import bpy_script, run_bpy_json
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    out = tmp_path / "farm" / "frame_####.exr"
    code = bpy_script(f"""
        import time
        from nimbus import farm_ops
        refusals = []
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.context.scene.render.engine = "NIMBUS"
        try:
            bpy.ops.nimbus.farm_render()  # a file never saved
        except RuntimeError as e:
            refusals.append(str(e))
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        scene = bpy.context.scene
        ns = scene.nimbus
        ns.samples, ns.farm_chunks, ns.farm_output, ns.farm_address = 8, 2, {str(out)!r}, {cluster['address']!r}
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 40, 30, 100
        ns.time_limit = 5.0
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
        try:
            bpy.ops.nimbus.farm_render()
        except RuntimeError as e:
            refusals.append(str(e))
        ns.time_limit = 0.0
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
        bpy.ops.nimbus.farm_render()
        statuses = []
        deadline = time.monotonic() + 300
        while farm_ops._poll_job() is not None and time.monotonic() < deadline:
            statuses.append(bpy.context.window_manager.nimbus_farm_status)
            time.sleep(0.2)
        img = bpy.data.images.get("Nimbus Farm 1")
        result(refusals=refusals, statuses=statuses, final=bpy.context.window_manager.nimbus_farm_status,
               image=img.filepath if img else None,
               summary=farm_ops.JOB.summary, code=farm_ops.JOB.returncode)
    """)
    r = run_bpy_json(code, timeout=600)
    assert "save the .blend first" in r["refusals"][0] and "time limit" in r["refusals"][1], r["refusals"]
    assert r["code"] == 0 and r["final"] == "Farm: done (1 frames)", r
    assert r["summary"].endswith("farm=2")
    assert any("ranges" in s for s in r["statuses"])
    frame = tmp_path / "farm" / "frame_0001.exr"
    assert r["image"] == str(frame)
    assert (layers.read_layers(frame)[0]["Sample Count"][0] == 8).all()


def test_denoising_runs_after_the_merge(cluster, tmp_path):
    """Ranges are merged undenoised (a denoised range does not merge); the driver denoises the
    merged frame with the merged denoising data and keeps the merge as Noisy Image."""
    blend = copy_scene("grey_small.blend", ["small_cloud.vdb"], tmp_path / "scene")
    out = tmp_path / "out" / "grey.exr"
    farm(blend, "--address", cluster["address"], "--spp", 16, "--chunks", 2, "--res", RES, "--denoise",
         "--out", out, cache=cluster["cache"])
    merged, _ = layers.read_layers(out)
    ref = single(blend, tmp_path / "single.exr", "--spp", 16, "--res", RES, "--no-denoise")
    for name in ref:  # every pass but Combined as merged; the merged Combined is kept as Noisy Image
        if name != "Combined":
            assert_same_render({name: merged[name], "Combined": merged["Noisy Image"]},
                               {name: ref[name], "Combined": ref["Combined"]})
    noisy, denoised = merged["Noisy Image"][0], merged["Combined"][0]
    assert not np.array_equal(noisy, denoised)
    # Denoising smooths: the image's pixel-to-pixel differences shrink.
    assert np.abs(np.diff(denoised[..., :3], axis=1)).mean() < np.abs(np.diff(noisy[..., :3], axis=1)).mean()
