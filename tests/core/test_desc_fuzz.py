"""Property-based fuzzing of the scene description (issue 9, "fuzzing"): random keys,
types, NaN, huge numbers, empty arrays and nested junk handed to Session and
SceneLoader give only clean exceptions (RuntimeError, ValueError, TypeError, with a
message), never a crash or a hang; valid but extreme scenes render without NaN pixels.

The fuzzing runs in a subprocess (this file run as a script), so a segfault fails the
test instead of killing pytest. It loops Hypothesis runs until NIMBUS_FUZZ_SECONDS
(default 30) are spent; each run has a fixed seed (printed), so a failure reproduces
with `python tests/core/test_desc_fuzz.py --seconds 1 --seed SEED`.
"""
import argparse
import faulthandler
import math
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def test_scene_description_fuzz():
    # CI runs this twice, plainly and under ASan and UBSan; the sanitized run, which also
    # catches memory errors that do not crash, gets the longer budget.
    budget = float(os.environ.get("NIMBUS_FUZZ_SECONDS", "30" if os.environ.get("NIMBUS_SANITIZED") else "10"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "addon"), str(HERE),
                                                       os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(Path(__file__)), "--seconds", str(budget), "--seed", "9"],
                          capture_output=True, text=True, timeout=budget + 300, env=env, cwd=str(ROOT))
    out = proc.stdout + proc.stderr
    print(out[-3000:])
    assert proc.returncode == 0, f"fuzzing failed (exit {proc.returncode}):\n{out[-6000:]}"
    examples = [ln for ln in proc.stdout.splitlines() if ln.startswith("examples ")]
    assert examples, out[-3000:]
    junk, valid = (int(x) for x in examples[-1].split()[1:3])
    assert junk > 0 and valid > 0, examples[-1]


# ---------------------------------------------------------------- the worker

def worker(seconds, first_seed, only_run=None):
    import numpy as np
    from hypothesis import HealthCheck, given, seed, settings
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays
    from nimbus import core
    from scenes import camera_looking_along_y, grid_volume, scene

    warnings.simplefilter("ignore", RuntimeWarning)  # numpy's float64 -> float32 overflow on huge junk
    native = core.native
    keys = sorted({row["key"] for row in native.schema()})
    clean = (RuntimeError, ValueError, TypeError)

    floats = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
        [0.0, -0.0, 1e-300, 1e300, -1e300, 3.5e38, 1e30, -1e30, float("nan"), float("inf")])
    ints = st.integers(-2 ** 70, 2 ** 70) | st.sampled_from([0, 1, -1, 2 ** 31, 2 ** 63, 65536, 65537])
    small_arrays = arrays(st.sampled_from([np.float32, np.float64, np.int32, np.bool_]),
                          st.lists(st.integers(0, 4), min_size=0, max_size=4).map(tuple),
                          elements=None)
    leaves = st.none() | st.booleans() | ints | floats | st.text(max_size=8) | st.sampled_from(keys) | small_arrays
    junk = st.recursive(leaves, lambda c: st.lists(c, max_size=5) | st.tuples(c, c, c)
                        | st.dictionaries(st.sampled_from(keys) | st.text(max_size=6), c, max_size=5),
                        max_leaves=20)

    def base():
        v = grid_volume(np.ones((3, 3, 3), np.float32), material={"density": 1.0})
        d = scene([v], res=(3, 2), spp=1, threads=1, max_bounces=1)
        d["volumes"].append({"name": "s", "density_array": np.ones((2, 2, 2), np.float32),
                             "shader": [{"type": "scatter", "grid": "density"}, {"type": "emission"}]})
        d["lights"] = [{"type": "POINT", "position": (0, 0, 2)}]
        return d

    def paths(obj, prefix=()):
        yield prefix
        if isinstance(obj, dict):
            for k, v in obj.items():
                yield from paths(v, prefix + (k,))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                yield from paths(v, prefix + (i,))

    def set_path(obj, path, value):
        for p in path[:-1]:
            obj = obj[p]
        obj[path[-1]] = value

    counts = {"junk": 0, "valid": 0}

    def watchdog():
        # A hang fails at once with every thread's stack (the test's timeout is the last resort).
        faulthandler.dump_traceback_later(120, exit=True)

    def check_clean(fn):
        try:
            return fn()
        except clean as e:
            assert str(e).strip(), f"empty message from {type(e).__name__}"
            return None

    def junk_case(data):
        counts["junk"] += 1
        watchdog()
        d = base()
        all_paths = list(paths(d))
        for _ in range(data.draw(st.integers(1, 3))):
            how = data.draw(st.sampled_from(["replace", "add", "delete"]))
            path = data.draw(st.sampled_from(all_paths))
            if how == "replace" and path:
                try:
                    set_path(d, path, data.draw(junk))
                except (KeyError, IndexError, TypeError):
                    pass
            elif how == "add":
                target = d
                try:
                    for p in path:
                        target = target[p]
                except (KeyError, IndexError, TypeError):
                    continue
                if isinstance(target, dict):
                    target[data.draw(st.sampled_from(keys) | st.text(max_size=6))] = data.draw(junk)
            elif how == "delete" and path:
                try:
                    parent = d
                    for p in path[:-1]:
                        parent = parent[p]
                    del parent[path[-1]]
                except (KeyError, IndexError, TypeError):
                    pass
            all_paths = list(paths(d))
        if data.draw(st.booleans()):
            d = data.draw(junk) if data.draw(st.integers(0, 9)) == 0 else d
        # Build only: a mutated resolution may be legal and huge, which is not this test's subject.
        check_clean(lambda: native.SceneLoader(d).scene())
        loader = check_clean(lambda: native.SceneLoader(d))
        if loader is not None:
            loader.cancel()
            assert loader.wait(60)
            try:
                loader.scene()
            except clean as e:
                assert str(e).strip()
        check_clean(lambda: native.estimate(d, (0, -3, 0), (0, 1, 0), 0.0, 10.0, "ratio", -1, 4, 1))

    # Extreme: down to nothing and up to densities whose tentative steps fall below float
    # resolution or whose sigma x density overflows (the trackers cross those in closed form).
    extreme = st.sampled_from([0.0, 1e-30, 1e-6, 0.5, 1.0, 30.0, 1e12, 1e30])
    sizes = st.sampled_from([0.0, 1e-30, 1e-6, 0.5, 1.0, 30.0])
    colour = st.tuples(*[st.sampled_from([-1e3, -1.0, 0.0, 0.3, 1.0, 5.0, 1e3])] * 3)
    medium_colour = st.tuples(*[st.sampled_from([-1.0, 0.0, 0.3, 1.0, 5.0])] * 3)

    def valid_case(data):
        counts["valid"] += 1
        watchdog()
        n = tuple(data.draw(st.integers(1, 6)) for _ in range(3))
        vals = data.draw(arrays(np.float32, n, elements=st.sampled_from(
            [0.0, 1.0, 0.5, -3.0, 100.0, float("nan"), float("inf"), 2.0 ** -100])))
        scale = data.draw(st.sampled_from([1e-3, 0.05, 1.0]))
        vol = grid_volume(vals, voxel=scale * 0.1, material={
            "density": data.draw(extreme), "color": data.draw(medium_colour),
            "absorption_color": data.draw(colour),
            "anisotropy": data.draw(st.sampled_from([-1.0, -0.999, 0.0, 0.7, 1.0])),
            "emission_strength": data.draw(st.sampled_from([0.0, 1.0, 1e6])),
            "blackbody_intensity": data.draw(st.sampled_from([0.0, 1.0])),
            "temperature": data.draw(st.sampled_from([0.0, 800.0, 6500.0, 1e5]))})
        vol["density_scale"] = data.draw(st.sampled_from([1e-6, 1.0, 3.0]))
        vol["grids"] = {"temperature": np.abs(np.nan_to_num(vals))}
        vol["material"]["temperature_grid"] = data.draw(st.sampled_from(["", "temperature"]))
        cam = camera_looking_along_y(ortho=data.draw(st.booleans()), half=scale * data.draw(
            st.sampled_from([0.0, 0.2, 1.0, 1e3])))
        if not cam["type"] == "ORTHO" and cam["frame"][0][0] == 0.0:
            cam["frame"] = [(1e-3, 1e-3, -1.0)] * 4
        world = data.draw(colour)
        d = scene([vol], camera=cam, res=(data.draw(st.integers(1, 4)), data.draw(st.integers(1, 3))),
                  world=tuple(abs(c) for c in world), spp=data.draw(st.integers(1, 2)), threads=1,
                  max_bounces=data.draw(st.integers(0, 3)),
                  method=data.draw(st.sampled_from(list(core.METHODS))),
                  suns=[{"to_light": (0.2, -1.0, 0.3), "irradiance": tuple(abs(c) for c in data.draw(colour)),
                         "angle": data.draw(st.sampled_from([0.0, 0.1, math.pi, 10.0]))}])
        d["lights"] = [{"type": "POINT", "position": (0.0, -scale, 0.0), "radius": data.draw(sizes),
                        "power": tuple(abs(c) * 1e3 for c in data.draw(colour))}]
        if os.environ.get("NIMBUS_FUZZ_VERBOSE"):
            print(repr(d), flush=True)
        s = core.Session(d)
        s.start()
        s.wait()
        img = s.image()
        assert not np.isnan(img).any(), (s.warnings, s.errors)
        for p in ("volume_direct", "volume_indirect", "emission"):
            assert not np.isnan(s.image(p)).any(), p

    opts = settings(max_examples=40, deadline=None, database=None, derandomize=False,
                    suppress_health_check=list(HealthCheck))
    t_end = time.monotonic() + seconds
    run = 0
    while time.monotonic() < t_end:
        for case in (junk_case, valid_case):
            s = first_seed * 100003 + run
            if only_run is None or run == only_run:
                print(f"run {run} {case.__name__} seed {s}", flush=True)
                seed(s)(opts(given(st.data())(case)))()
            run += 1
        if only_run is not None and run > only_run:
            break
    print(f"examples {counts['junk']} {counts['valid']}  (junk, valid) in {run} runs", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=9)
    ap.add_argument("--run", type=int, default=None, help="repeat only this run (its number is printed)")
    a = ap.parse_args()
    sys.path[:0] = [str(ROOT / "addon"), str(HERE)]
    worker(a.seconds, a.seed, a.run)
