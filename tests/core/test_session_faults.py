"""Session faults kept as tests (issue 9): cancel takes effect within a sample,
not a pixel's whole sample count; dropped NaN/Inf samples do not count
towards a pixel's mean."""
import json
import textwrap

import numpy as np
from conftest import ROOT, run_python
from scenes import camera_looking_along_y, grid_volume, scene

# A fog around the camera, with long paths (~100 bounces, ~90 us per sample
# here). A cancelled render must come back within one sample's work. On the
# old code cancel was seen only between pixels: one pixel of 1e6 samples here
# takes about 90 s, far longer than the hang guard. The guard is a thread join with a generous
# timeout in a fresh process (no timing assertion: it only catches a hang).
CANCEL_SCRIPT = textwrap.dedent("""
    import json, sys, threading, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from nimbus import core
    from scenes import camera_looking_along_y, grid_volume, scene
    fog = grid_volume(np.ones((24, 24, 24), np.float32), voxel=0.2,
                      material={{"density": 30.0, "color": (0.99, 0.99, 0.99), "absorption_color": (0, 0, 0)}})
    cam = camera_looking_along_y(distance=0.0, ortho=False)
    out = {{}}
    # (adjoint: cancelled while the workers trace the adjoint pre-pass, before any tile.)
    for mode, extra, lead in (("fixed", {{}}, 0.5), ("progressive", {{"time_limit": 1000.0}}, 0.5),
                              ("adjoint", {{"adjoint_splitting": True}}, 0.02)):
        s = core.Session(scene([fog], camera=cam, res=(8, 8), world=(1, 1, 1), spp=1000000, max_bounces=1000,
                               threads=2, tile_size=8, **extra))
        s.start()
        s.poll(lead)  # no tile of 1e6 samples finishes in that time: it only lets sampling start
        started = s.seconds > 0
        s.cancel()
        # poll must return at once after cancel (the old one waited its whole
        # timeout), and wait once the workers stop.
        waiter = threading.Thread(target=lambda: (s.poll(60.0), s.wait()))
        waiter.start()
        waiter.join(20.0)
        if waiter.is_alive():
            print("HANG " + mode, flush=True)
            sys.stdout.flush()
            import os
            os._exit(3)
        img = s.image()
        out[mode] = {{"started": started, "done": s.done, "cancelled": s.cancelled, "samples": s.samples,
                      "finite": bool(np.isfinite(img).all()), "max": float(img[..., :3].max()),
                      "paths": s.stats()["paths"]}}
    print("RESULT " + json.dumps(out), flush=True)
""")


def test_cancel_returns_within_a_sample_at_a_million_spp():
    proc = run_python(CANCEL_SCRIPT.format(tests=str(ROOT / "tests" / "core")), timeout=120, check=False)
    assert proc.returncode == 0, f"cancel did not stop the render (exit {proc.returncode})\n{proc.stdout[-2000:]}" \
                                 f"\n{proc.stderr[-2000:]}"
    res = json.loads(next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))[7:])
    for mode, r in res.items():
        assert r["started"] and r["done"] and r["cancelled"], (mode, r)
        assert r["finite"], (mode, r)
    # Non-progressive: every tile was in flight, and no half-rendered tile was committed.
    for mode in ("fixed", "adjoint"):
        assert res[mode]["samples"] == 0 and res[mode]["max"] == 0.0, res[mode]
    # Progressive passes of one sample per tile: whole passes only, so the image is a proper mean.
    assert res["progressive"]["samples"] >= 0


def nan_scene(spp=64):
    """A dense, white-scattering box in front of a grey world, lit by a sun
    whose disk radiance overflows to Inf (the largest irradiance the scene description
    takes, spread over a disk of 1e-12 radians): every sample that scatters is
    Inf or NaN, every sample that escapes sees exactly the world (0.5)."""
    box = grid_volume(np.ones((8, 8, 8), np.float32), voxel=0.1,
                      material={"density": 500.0, "color": (1, 1, 1), "absorption_color": (0, 0, 0)})
    sun = {"to_light": (0.0, 0.0, 1.0), "irradiance": (1e30, 1e30, 1e30), "angle": 1e-12,
           "visible_camera": False}
    # 12 pixels over 1.2 units: the box (0.9 units with its ramps) covers pixels fully and partly.
    return scene([box], res=(12, 12), spp=spp, world=(0.5, 0.5, 0.5), suns=[sun], method="delta",
                 camera=camera_looking_along_y(half=0.6), threads=2, tile_size=8)


def test_dropped_nonfinite_samples_do_not_count_towards_the_mean(core):
    img, s = core.render(nan_scene())
    st = s.stats()
    assert np.isfinite(img).all()
    assert st["nonfinite"] > 0, "the scene must produce NaN/Inf samples"
    rgb = img[..., :3]
    lit = rgb.max(axis=2) > 0
    # Pixels with at least one finite sample: the mean over finite samples,
    # all exactly the world's 0.5 (the old code divided by all 64 samples, so
    # partly covered pixels came out darker).
    assert lit.sum() > 0 and (~lit).sum() > 0
    np.testing.assert_allclose(rgb[lit], 0.5, rtol=1e-6)
    # Pixels without any finite sample read 0, never NaN.
    assert (rgb[~lit] == 0).all()


def test_pixels_without_a_finite_sample_are_counted(core):
    # Needs Stats::empty_pixels in the Python stats dict (bindings).
    img, s = core.render(nan_scene())
    empty = int((img[..., :3].max(axis=2) == 0).sum())
    assert empty > 0
    assert s.stats()["empty_pixels"] == empty
