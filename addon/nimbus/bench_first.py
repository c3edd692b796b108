"""The benchmark's First render section (issue 14, item 3): the image a new user's
`python3 build.py render` makes, timed as they meet it (the command's wall time, set-up
excluded: Blender's start, loading, rendering, denoising and writing), against a converged
reference of the same scene."""
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
PROFILES = {"full": {"ref_spp": 2048, "res": None}, "quick": {"ref_spp": 256, "res": "96x54"}}
WALL_TARGET_S = 12.0
REL_MSE_TARGET = 3e-4


def _render(out, *flags):
    argv = [sys.executable, "-m", "nimbus.cli", "render", "--out", str(out), *map(str, flags)]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"render failed: {proc.stderr[-2000:]}")
    import OpenEXR
    with OpenEXR.File(str(out)) as f:
        return np.array(f.parts[0].channels["RGBA"].pixels, np.float64), wall


def first_render_section(profile, rel_mse, log=print):
    p = PROFILES[profile]
    res = ["--res", p["res"]] if p["res"] else []
    with tempfile.TemporaryDirectory(prefix="nimbus-first-") as tmp:
        log(f"first render: the reference ({p['ref_spp']} spp)")
        ref, ref_wall = _render(Path(tmp) / "ref.exr", *res, "--spp", p["ref_spp"], "--seed", 7919, "--no-denoise")
        log("first render: `build.py render` as shipped")
        img, wall = _render(Path(tmp) / "first.exr", *res)
        raw, raw_wall = _render(Path(tmp) / "raw.exr", *res, "--no-denoise")
    return {"ref_spp": p["ref_spp"], "res": p["res"] or "the scene's", "wall_seconds": wall,
            "rel_mse": rel_mse(img, ref), "raw_wall_seconds": raw_wall, "raw_rel_mse": rel_mse(raw, ref),
            "ref_wall_seconds": ref_wall}


def first_render_targets(r):
    return [(f"First render: `python3 build.py render` (set-up excluded) reaches relMSE <= {REL_MSE_TARGET:g} against a "
             f"{r['ref_spp']}-spp reference within {WALL_TARGET_S:g} s (measured {r['rel_mse']:.2e} in "
             f"{r['wall_seconds']:.1f} s)", r["rel_mse"] <= REL_MSE_TARGET and r["wall_seconds"] <= WALL_TARGET_S)]


def first_render_report(r, base):
    return ["## First render", "", f"Command: `{base} --sections first`", "",
            "`python3 build.py render` as a new user runs it (the shipped cloud at its own settings: 64 spp, "
            f"Denoise on; resolution {r['res']}), timed from the command's start to its exit, set-up excluded, "
            f"against a {r['ref_spp']}-spp reference:", "",
            "| render | wall | relative MSE |", "|---|---|---|",
            f"| as shipped (denoised) | {r['wall_seconds']:.1f} s | {r['rel_mse']:.2e} |",
            f"| the same, `--no-denoise` | {r['raw_wall_seconds']:.1f} s | {r['raw_rel_mse']:.2e} |", ""]
