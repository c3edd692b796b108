"""Headless renders from the command line (run by `python3 build.py render`).

    python -m nimbus.cli render [SCENE] [--engine nimbus|cycles] [--spp N | --time-limit SEC]
        [--max-bounces N] [--res WxH] [--seed K] [--threads T] [--method NAME]
        [--spectral-scheme max|average|history] [--shadow auto|track-length|ratio|residual-ratio]
        [--octree-depth N] [--octree-visit-cost C] [--majorant-scale F] [--step VOXELS]
        [--frames A-B | --frames N] [--out FILE.exr] [--stats FILE.json]

The last line printed is the summary that scripts parse:
    nimbus: engine=<name> seconds=<s> spp=<n> lookups=<n, -1 for cycles> method=<name>
With --frames, each frame prints `frame <n>: seconds=... spp=... lookups=... method=...` after
its `wrote` lines, and the one final summary line is over all frames (seconds and lookups
summed, the smallest spp, the methods used joined by ',') and ends with ` frames=<A-B>`.
Output files: a '#' run in the --out file name is the frame number, zero-padded (Blender's rule:
out_###.exr -> out_002.exr; without --frames, the scene's current frame); with --frames and no
'#', _0002 goes before the extension (out/<scene>_<engine>_0002.exr without --out).
"""
import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCENES_DIR = REPO / "blender_scenes"
GENERATED = SCENES_DIR / "generated"
DEFAULT_SCENE = "cloud"


def resolve_scene(name):
    p = Path(name)
    if p.suffix == ".blend":
        if not p.is_file():
            raise SystemExit(f"nimbus: error: scene file not found: {p}")
        return p.resolve()
    for cand in (GENERATED / f"{name}.blend", SCENES_DIR / f"{name}.blend"):
        if cand.is_file():
            return cand
    known = sorted(x.stem for x in list(GENERATED.glob("*.blend")) + list(SCENES_DIR.glob("*.blend")))
    raise SystemExit(f"nimbus: error: no scene named '{name}' (shipped scenes: {', '.join(known) or 'none'}; "
                     "run `python3 build.py setup` to generate them)")


def parse_res(text):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 640x360, got '{text}'")
    if not (1 <= w <= 65536 and 1 <= h <= 65536):
        raise argparse.ArgumentTypeError(f"resolution {text} is out of range")
    return w, h


def positive_int(text):
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def non_negative_int(text):
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {v}")
    return v


MAX_FRAME = 1048574  # Blender's MAXFRAME


def parse_frames(text):
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text)
    if not m:
        raise argparse.ArgumentTypeError(f"frames must look like 1-3 or 5, got '{text}'")
    first = int(m.group(1))
    last = int(m.group(2)) if m.group(2) is not None else first
    if last < first:
        raise argparse.ArgumentTypeError(f"the last frame comes before the first in '{text}'")
    if last > MAX_FRAME:
        raise argparse.ArgumentTypeError(f"frames go up to {MAX_FRAME} in Blender, got '{text}'")
    return first, last


def positive_float(text):
    v = float(text)
    if not (v > 0 and v < 7 * 24 * 3600):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return v


def build_parser():
    p = argparse.ArgumentParser(prog="build.py render", description="Render a Blender volume scene.")
    p.add_argument("scene", nargs="?", default=DEFAULT_SCENE, help="a .blend path or a shipped scene name")
    p.add_argument("--engine", choices=("nimbus", "cycles"), default="nimbus")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--spp", type=positive_int, help="samples per pixel")
    g.add_argument("--time-limit", type=positive_float, help="render for this many seconds")
    p.add_argument("--max-bounces", type=non_negative_int, help="volume bounces (Cycles' meaning)")
    p.add_argument("--res", type=parse_res, help="resolution WxH")
    p.add_argument("--seed", type=non_negative_int,
                   help="sampling seed of either engine (default: the scene's Nimbus seed; 0 for Cycles)")
    p.add_argument("--threads", type=non_negative_int, help="render threads (0 = all cores)")
    p.add_argument("--method", help="Nimbus free-path method (auto, delta, decomposition, spectral, "
                   "spectral-decomposition, weighted-delta, ray-marching)")
    p.add_argument("--spectral-scheme", choices=("max", "average", "history"))
    p.add_argument("--shadow", choices=("auto", "track-length", "ratio", "residual-ratio"))
    p.add_argument("--octree-depth", type=int, choices=range(1, 17), metavar="1..16")
    p.add_argument("--octree-visit-cost", type=positive_float,
                   help="cost of an octree node visit in lookups for the octree's split decisions (default: "
                        "the measured 4; smaller builds finer trees)")
    p.add_argument("--majorant-scale", type=positive_float, help="multiply majorants (< 1: non-bounding)")
    p.add_argument("--step", type=positive_float, help="ray marching step in voxels")
    p.add_argument("--frames", type=parse_frames, metavar="A-B",
                   help="render frames A to B (or one frame N) of the animation, one image per frame "
                        "(default: the scene's current frame)")
    p.add_argument("--out", help="output EXR (a PNG preview is written beside it); with --frames, '#'s in the "
                   "file name are the frame number, or _0001 is added before the extension")
    p.add_argument("--stats", help="write render counters to this JSON file")
    return p


def configure_cycles(scene, spp, time_limit, bounces, threads, seed=0):
    """The fair Cycles settings of shared/docs/cycles.md."""
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    if time_limit:
        c.samples = 1 << 24
        c.time_limit = time_limit
    else:
        c.samples = spp
        c.time_limit = 0.0
    c.use_denoising = False
    c.use_adaptive_sampling = False
    c.use_guiding = False
    c.volume_biased = False
    c.volume_bounces = c.max_bounces = bounces
    # Volume boundaries are transparent surfaces for Cycles; Nimbus has none, so
    # never let that limit end paths early.
    c.transparent_max_bounces = max(bounces, 64)
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.seed = seed
    c.use_animated_seed = False


def write_png_preview(exr_path, png_path):
    import numpy as np
    import OpenEXR
    from PIL import Image

    with OpenEXR.File(str(exr_path)) as f:
        ch = f.parts[0].channels
        rgb = ch["RGBA"].pixels[..., :3] if "RGBA" in ch else ch["RGB"].pixels
    rgb = np.nan_to_num(np.asarray(rgb, np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.clip(rgb, 0.0031308, None), 1 / 2.4) - 0.055)
    Image.fromarray((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)).save(png_path)


def render(args):
    import bpy

    import nimbus

    blend = resolve_scene(args.scene)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    nimbus.register()
    scene = bpy.context.scene
    if args.res:
        scene.render.resolution_x, scene.render.resolution_y = args.res
        scene.render.resolution_percentage = 100
    if args.threads is not None:
        scene.render.threads_mode = "FIXED" if args.threads > 0 else "AUTO"
        if args.threads > 0:
            scene.render.threads = args.threads
    ns = scene.nimbus
    if args.spp:
        ns.samples = args.spp
        ns.time_limit = 0.0
    if args.time_limit:
        ns.time_limit = args.time_limit
    if args.max_bounces is not None:
        ns.max_bounces = args.max_bounces
    if args.seed is not None:
        ns.seed = args.seed
    if args.method:
        from nimbus import core
        if args.method not in core.METHODS:
            raise SystemExit(f"nimbus: error: unknown method '{args.method}' (available: {', '.join(core.METHODS)})")
        ns.method = args.method
    for opt in ("spectral_scheme", "shadow", "octree_depth", "octree_visit_cost", "majorant_scale", "step"):
        if getattr(args, opt) is not None:
            setattr(ns, opt, getattr(args, opt))

    if args.engine == "cycles":
        configure_cycles(scene, ns.samples, args.time_limit, ns.max_bounces, args.threads or 0, args.seed or 0)
    else:
        scene.render.engine = "NIMBUS"

    out = Path(args.out) if args.out else REPO / "out" / f"{blend.stem}_{args.engine}.exr"
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    im = scene.render.image_settings
    im.file_format = "OPEN_EXR"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    scene.render.use_file_extension = False
    scene.render.use_compositing = False
    scene.render.use_sequencer = False

    if args.frames is None:
        rec = render_frame(args, scene, ns, frame_output(scene, out, scene.frame_current, still=True))
        return report([rec], args, blend)
    first, last = args.frames
    records = []
    for frame in range(first, last + 1):
        scene.frame_set(frame)
        rec = render_frame(args, scene, ns, frame_output(scene, out, frame), frame)
        print(f"frame {frame}: seconds={rec['seconds']:.3f} spp={rec['spp']} lookups={rec['lookups']} "
              f"method={rec['method']}", flush=True)
        records.append(rec)
    return report(records, args, blend)


def frame_output(scene, out, frame, still=False):
    """The image path of `frame`: a '#' run in the file name is the frame (Blender's own
    frame_path); without one, an animation frame gets _0001 before the extension."""
    if "#" not in out.name:
        if still:
            return out
        out = out.with_name(f"{out.stem}_####{out.suffix}")
    scene.render.filepath = str(out)
    return Path(scene.render.frame_path(frame=frame))


def render_frame(args, scene, ns, out, frame=None):
    """Render the scene's current frame to `out` (EXR and PNG preview); what it did, as a dict."""
    import bpy

    from nimbus import engine as nimbus_engine

    scene.render.filepath = str(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    where = f"frame {frame}: " if frame is not None else ""
    t0 = time.perf_counter()
    try:
        bpy.ops.render.render(write_still=True)
        blender_error = None
    except RuntimeError as e:  # Blender's own errors ("No camera found in scene") and ERROR reports
        blender_error = str(e).strip()
    wall = time.perf_counter() - t0
    if not out.is_file():
        raise SystemExit(f"nimbus: error: {where}{blender_error or 'the render wrote no image to ' + str(out)}")
    png = out.with_suffix(".png")
    write_png_preview(out, png)

    info = dict(nimbus_engine.LAST_RENDER) if args.engine == "nimbus" else {}
    if args.engine == "nimbus":
        seconds, spp, lookups, method = info.get("seconds", wall), info.get("spp", 0), info.get("lookups", 0), \
            info.get("method", ns.method)
    else:
        seconds, spp, lookups = wall, scene.cycles.samples if not args.time_limit else -1, -1
        method = "null-scattering"
    print(f"wrote {out}")
    print(f"wrote {png}")
    errors = ([info["error"]] if info.get("error") else []) + info.get("errors", [])
    for e in errors:
        print(f"nimbus: error: {where}{e}", file=sys.stderr)
    return {"frame": frame if frame is not None else scene.frame_current, "file": str(out), "seconds": seconds,
            "spp": spp, "lookups": lookups, "method": method, "stats": info.get("stats", {}),
            "plan": info.get("plan", {}), "warnings": info.get("warnings", []), "errors": errors}


def _sum_stats(all_stats):
    """Counters summed over frames; maxima ('max_*') the largest."""
    total = {}
    for st in all_stats:
        for k, v in st.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                total[k] = max(total.get(k, v), v) if k.startswith("max") else total.get(k, 0) + v
    return total


def report(records, args, blend):
    """The --stats file and the summary line; the exit status."""
    animation = args.frames is not None
    seconds = sum(r["seconds"] for r in records)
    spps = [r["spp"] for r in records]
    spp = -1 if -1 in spps else min(spps)
    lookups = -1 if args.engine == "cycles" else sum(r["lookups"] for r in records)
    method = ",".join(dict.fromkeys(r["method"] for r in records))
    prefix = (lambda r: f"frame {r['frame']}: ") if animation else (lambda r: "")
    errors = [prefix(r) + e for r in records for e in r["errors"]]
    if args.stats:
        d = {"engine": args.engine, "scene": str(blend), "seconds": seconds, "spp": spp, "lookups": lookups,
             "method": method,
             "stats": _sum_stats(r["stats"] for r in records) if animation else records[0]["stats"],
             "plan": records[-1]["plan"],
             "warnings": [prefix(r) + w for r in records for w in r["warnings"]],
             "errors": errors}
        if animation:
            d["frames"] = records
        Path(args.stats).write_text(json.dumps(d, indent=2))
    tail = f" frames={args.frames[0]}-{args.frames[1]}" if animation else ""
    print(f"nimbus: engine={args.engine} seconds={seconds:.3f} spp={spp} lookups={lookups} method={method}{tail}",
          flush=True)
    return 1 if errors else 0


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "render":
        print(__doc__)
        return 2
    args = build_parser().parse_args(argv[1:])
    return render(args)


if __name__ == "__main__":
    # Blender's exit can hang on worker threads in some builds; flush and leave directly.
    code = main()
    if "nimbus.export.volumes" in sys.modules:  # os._exit skips atexit: procedural volumes' temporary VDBs
        sys.modules["nimbus.export.volumes"].remove_temp_vdbs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)
