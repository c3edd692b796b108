"""Headless renders from the command line (run by `python3 build.py render`).

    python -m nimbus.cli render [SCENE] [--engine nimbus|cycles] [--spp N | --time-limit SEC]
        [--sample-offset S0] [--adaptive-threshold T] [--adaptive-min-samples N] [--denoise] [--max-bounces N] [--res WxH] [--seed K] [--threads T] [--method NAME]
        [--spectral-scheme max|average|history|mis] [--shadow auto|track-length|ratio|residual-ratio|unbiased-ray-marching|telescoping]
        [--sampler random|sobol] [--scatter auto|free-path|reservoir] [--volume-sampling distance|multiple-importance] [--octree-depth N] [--octree-visit-cost C] [--majorant-scale F] [--step VOXELS]
        [--frames A-B | --frames N] [--out FILE.exr] [--multilayer] [--stats FILE.json]

The last line printed is the summary that scripts parse:
    nimbus: engine=<name> seconds=<s> spp=<n> lookups=<n, -1 for cycles> method=<name>
With --frames, each frame prints `frame <n>: seconds=... spp=... lookups=... method=...` after
its `wrote` lines, and the one final summary line is over all frames (seconds and lookups
summed, the smallest spp, the methods used joined by ',') and ends with ` frames=<A-B>`.
Output files: a '#' run in the --out file name is the frame number, zero-padded (Blender's rule:
out_###.exr -> out_002.exr; without --frames, the scene's current frame); with --frames and no
'#', _0002 goes before the extension (out/<scene>_<engine>_0002.exr without --out).
Exit status: 0; 1 when the render reported an error (the image is still written where it could
be); 2 for a bad argument (each flag's message names its range); 130 after Ctrl-C, which stops
the render and keeps what it rendered (a second Ctrl-C leaves at once).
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
        if p.is_dir():
            raise SystemExit(f"nimbus: error: scene {p} is a directory, not a .blend file")
        if not p.is_file():
            raise SystemExit(f"nimbus: error: scene file not found: {p}")
        return p.resolve()
    for cand in (GENERATED / f"{name}.blend", SCENES_DIR / f"{name}.blend"):
        if cand.is_file():
            return cand
    known = sorted(x.stem for x in list(GENERATED.glob("*.blend")) + list(SCENES_DIR.glob("*.blend")))
    raise SystemExit(f"nimbus: error: no scene named '{name}' (shipped scenes: {', '.join(known) or 'none'}; "
                     "run `python3 build.py setup` to generate them)")


def _core():
    from nimbus import core
    return core


def parse_res(text):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 640x360, got '{text}'")
    why = _core().resolution_error(w, h)  # the core's own limit, checked before Blender allocates anything
    if why:
        raise argparse.ArgumentTypeError(why)
    return w, h


def blender_resolution(w, h):
    """(resolution_x, resolution_y, resolution_percentage) that make Blender render exactly w x h:
    Blender's sides are at least 4 pixels, so a smaller image is a larger one at a percentage
    that divides it exactly (1x1 = 4x4 at 25 %). None when Blender cannot make that size."""
    for k in (1, 2, 4, 5, 10, 20, 25, 50, 100):  # 100 / k is a whole percentage
        if min(w, h) * k >= 4 and max(w, h) * k <= 65536:
            return w * k, h * k, 100 // k
    return None


def ranged(kind, lo, hi, unit="", lo_open=False):
    """An argparse type for a number in [lo, hi] ((lo, hi] with lo_open); the message names the range
    (argparse adds the flag's name)."""
    what = "an integer" if kind is int else "a number"
    fmt = str if kind is int else (lambda v: f"{v:g}")
    rng = f"more than {fmt(lo)} and at most {fmt(hi)}" if lo_open else f"between {fmt(lo)} and {fmt(hi)}"
    unit = f" {unit}" if unit else ""

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what} {rng}{unit}, got '{text}'")
        if not ((v > lo) if lo_open else (v >= lo)) or not v <= hi:  # NaN fails both
            raise argparse.ArgumentTypeError(f"must be {rng}{unit}, got {text}")
        return v
    return parse


MAX_FRAME = 1048574  # Blender's MAXFRAME
MAX_SEED = 2 ** 31 - 1  # scene.nimbus.seed is a Blender int
MAX_THREADS = 1024  # Blender's render.threads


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


def build_parser():
    LIMITS = _core().LIMITS
    p = argparse.ArgumentParser(prog="build.py render", description="Render a Blender volume scene.")
    p.add_argument("scene", nargs="?", default=DEFAULT_SCENE,
                   help=f"a .blend path or a shipped scene name (default: {DEFAULT_SCENE})")
    p.add_argument("--engine", choices=("nimbus", "cycles"), default="nimbus",
                   help="the renderer (default: nimbus; cycles renders with Cycles' fair settings)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--spp", type=ranged(int, *LIMITS["spp"]), help="samples per pixel (default: the scene's Samples)")
    g.add_argument("--time-limit", type=ranged(float, *LIMITS["time_limit"], "seconds", lo_open=True),
                   help="render for this many seconds (default: the scene's Time Limit; 0 there: --spp)")
    p.add_argument("--sample-offset", type=ranged(int, *LIMITS["sample_offset"]), metavar="S0",
                   help="Nimbus renders samples [S0, S0 + spp) of every pixel: renders of one seed over "
                        "adjoining ranges merge into the render of their union (default 0)")
    p.add_argument("--adaptive-threshold", type=ranged(float, *LIMITS["adaptive_threshold"]), metavar="T",
                   help="adaptive sampling with noise threshold T (Cycles' test; 0.01 is Cycles' default): a pixel "
                        "stops once converged, the render once all have; 0 turns it off (default: the scene's "
                        "setting)")
    p.add_argument("--adaptive-min-samples", type=ranged(int, *LIMITS["adaptive_min_samples"]), metavar="N",
                   help="samples before adaptive sampling may stop a pixel (0: automatic, as Cycles; default: the "
                        "scene's Min Samples)")
    p.add_argument("--denoise", action=argparse.BooleanOptionalAction,
                   help="denoise the final image with Open Image Denoise, guided by the denoising data (Nimbus; "
                        "default: the scene's Denoise setting); --multilayer then also keeps the Noisy Image")
    p.add_argument("--max-bounces", type=ranged(int, *LIMITS["max_bounces"]),
                   help="volume bounces (Cycles' meaning; default: the scene's Max Bounces)")
    p.add_argument("--res", type=parse_res, help="resolution WxH (default: the scene's, times its percentage)")
    p.add_argument("--seed", type=ranged(int, 0, MAX_SEED),
                   help="sampling seed of either engine (default: the scene's Nimbus seed; 0 for Cycles)")
    p.add_argument("--threads", type=ranged(int, 0, MAX_THREADS),
                   help="render threads (0 = all cores; default: the scene's Threads setting)")
    p.add_argument("--method", help="Nimbus free-path method (auto, delta, decomposition, spectral, "
                   "spectral-decomposition, weighted-delta, ray-marching; default: the scene's, auto in new scenes)")
    p.add_argument("--spectral-scheme", choices=("max", "average", "history", "mis"),
                   help="spectral tracking's probabilities; mis: a hero channel tracked with its own majorant, "
                   "weighted by spectral MIS (default: the scene's, history in new scenes)")
    p.add_argument("--shadow", choices=("auto", "track-length", "ratio", "residual-ratio", "unbiased-ray-marching",
                                         "telescoping"),
                   help="transmittance estimator of shadow rays (default: the scene's, auto in new scenes)")
    p.add_argument("--scatter", choices=("auto", "free-path", "reservoir"),
                   help="Nimbus' scatter vertices: where the free path collides, or one per segment from its "
                        "ratio-tracked tentative collisions (reservoir); auto: the reservoir under --method auto "
                        "where it pays (default: the scene's, auto in new scenes)")
    p.add_argument("--volume-sampling", choices=("distance", "multiple-importance"),
                   help="Nimbus' single scattering from point, spot and area lights: at the free path's "
                        "vertices only, or also at an equiangular point per segment, weighted against them "
                        "(default: the scene's, multiple-importance in new scenes)")
    p.add_argument("--sampler", choices=("random", "sobol"),
                   help="Nimbus' numbers for pixel, lens, light, phase, free-path and shadow-ray distances and "
                        "roulette: random, or each pixel's Owen-scrambled Sobol sequence (default: the scene's, sobol "
                        "in new scenes)")
    p.add_argument("--octree-depth", type=int, choices=range(1, 17), metavar="1..16",
                   help="how fine majorant cells may get (default: the scene's, 12 in new scenes)")
    p.add_argument("--octree-visit-cost", type=ranged(float, *LIMITS["octree_visit_cost"], "lookups"),
                   help="cost of a majorant cell step in lookups, for the choice of cell size (default: the "
                        "scene's, 0.25 in new scenes; smaller: finer cells)")
    p.add_argument("--majorant-thinning", action=argparse.BooleanOptionalAction,
                   help="also keep finer majorant cells where they pay, thinning free paths' tentative "
                        "collisions by their bounds (default: the scene's, on in new scenes)")
    p.add_argument("--majorant-scale", type=ranged(float, *LIMITS["majorant_scale"]),
                   help="multiply majorants (< 1: non-bounding; default: the scene's, 1 in new scenes)")
    p.add_argument("--step", type=ranged(float, *LIMITS["step"], "voxels"),
                   help="ray marching step in voxels (default: the scene's, 1 in new scenes)")
    p.add_argument("--adjoint-splitting", action=argparse.BooleanOptionalAction,
                   help="adjoint-driven Russian roulette and splitting: a short pre-pass's guesses of the radiance "
                        "paths carry back and of the image set a weight window at every path vertex (unbiased; "
                        "default: the scene's, off in new scenes)")
    p.add_argument("--adjoint-window", type=ranged(float, *LIMITS["adjoint_window"]),
                   help="width of that weight window, its upper over its lower bound (default: the scene's, 5 in "
                        "new scenes; narrower: more splits and roulette)")
    p.add_argument("--frames", type=parse_frames, metavar="A-B",
                   help="render frames A to B (or one frame N) of the animation, one image per frame "
                        "(default: the scene's current frame)")
    p.add_argument("--out", help="output EXR (a PNG preview is written beside it; default: "
                   "out/<scene>_<engine>.exr); with --frames, '#'s in the file name are the frame number, or _0001 "
                   "is added before the extension")
    p.add_argument("--multilayer", action="store_true",
                   help="write a multilayer EXR with every pass (Combined, the light passes, Lookups, Sample "
                        "Count, the denoising data) instead of Combined alone (default: off)")
    p.add_argument("--stats", help="write render counters to this JSON file (default: none)")
    return p


def configure_cycles(scene, spp, time_limit, bounces, threads, seed=0):
    """The fair Cycles settings of docs/cycles.md."""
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
        # A multilayer EXR (--multilayer, the farm's) has a part per pass: take Combined's.
        part = next((p for p in f.parts if p.name().endswith(".Combined")), f.parts[0])
        ch = part.channels
        if "RGBA" in ch or "RGB" in ch:
            rgb = ch["RGBA"].pixels[..., :3] if "RGBA" in ch else ch["RGB"].pixels
        else:
            rgb = next(iter(ch.values())).pixels[..., :3]
    rgb = np.nan_to_num(np.asarray(rgb, np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.clip(rgb, 0.0031308, None), 1 / 2.4) - 0.055)
    Image.fromarray((np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)).save(png_path)


def output_path(args, blend):
    """The --out file (or the default), its folder made; SystemExit with a message when it cannot be."""
    out = (Path(args.out) if args.out else REPO / "out" / f"{blend.stem}_{args.engine}.exr").resolve()
    if out.is_dir():
        raise SystemExit(f"nimbus: error: --out {out} is a directory; give a file name such as {out / 'render.exr'}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file where a folder should be, no permission...
        raise SystemExit(f"nimbus: error: --out {out}: cannot create the folder {out.parent}: "
                         f"{e.strerror or e}")
    return out


def _set(owner, name, value, flag):
    """Set a Blender property; Blender clamps to the property's range without a word, so a value it
    changed is refused with the range it takes (the flags' own checks should already have)."""
    setattr(owner, name, value)
    got = getattr(owner, name)
    if got != value and not (isinstance(value, float) and abs(got - value) <= 1e-6 * abs(value)):
        prop = owner.bl_rna.properties[name]
        raise SystemExit(f"nimbus: error: {flag} must be between {prop.hard_min:g} and {prop.hard_max:g}, "
                         f"got {value:g}")


def _on_sigint(signum, frame):
    """Ctrl-C: the render stops as if cancelled and keeps what it rendered; a second Ctrl-C leaves at once."""
    from nimbus import engine as nimbus_engine
    if nimbus_engine.INTERRUPT.is_set():
        print("nimbus: interrupted again; leaving without finishing", file=sys.stderr, flush=True)
        os._exit(130)
    nimbus_engine.INTERRUPT.set()
    print("nimbus: interrupted (Ctrl-C); stopping the render (Ctrl-C again to leave at once)",
          file=sys.stderr, flush=True)


def render(args, after_open=None):
    """Render as the flags say; after_open(scene) runs once the .blend is open (the farm's worker
    points its datablocks at local copies there)."""
    import signal

    import bpy

    import nimbus
    from nimbus import engine as nimbus_engine

    blend = resolve_scene(args.scene)
    out = output_path(args, blend)
    res = None
    if args.res:
        res = blender_resolution(*args.res)
        if res is None:
            raise SystemExit(f"nimbus: error: Blender cannot render {args.res[0]}x{args.res[1]} (sides of fewer "
                             "than 4 pixels need the other side at most 16384)")
    nimbus_engine.INTERRUPT.clear()
    signal.signal(signal.SIGINT, _on_sigint)
    # Registered before the file opens: its scene names the NIMBUS engine, which Blender
    # otherwise reports as not available.
    nimbus.register()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    if after_open is not None:
        after_open(scene)
    if res:
        for name, value in zip(("resolution_x", "resolution_y", "resolution_percentage"), res):
            _set(scene.render, name, value, "--res")
    if args.threads is not None:
        scene.render.threads_mode = "FIXED" if args.threads > 0 else "AUTO"
        if args.threads > 0:
            _set(scene.render, "threads", args.threads, "--threads")
    ns = scene.nimbus
    if args.spp:
        _set(ns, "samples", args.spp, "--spp")
        ns.time_limit = 0.0
    if args.time_limit:
        _set(ns, "time_limit", args.time_limit, "--time-limit")
    if args.max_bounces is not None:
        _set(ns, "max_bounces", args.max_bounces, "--max-bounces")
    if args.seed is not None:
        _set(ns, "seed", args.seed, "--seed")
    if args.method:
        from nimbus import core
        if args.method not in core.METHODS:
            raise SystemExit(f"nimbus: error: unknown method '{args.method}' (available: {', '.join(core.METHODS)})")
        ns.method = args.method
    if args.sample_offset is not None:
        if args.engine == "cycles":
            scene.cycles.sample_offset = args.sample_offset
        _set(ns, "sample_offset", args.sample_offset, "--sample-offset")
    if args.adaptive_threshold is not None:
        ns.use_adaptive_sampling = args.adaptive_threshold > 0
        if args.adaptive_threshold > 0:
            _set(ns, "adaptive_threshold", args.adaptive_threshold, "--adaptive-threshold")
    if args.adaptive_min_samples is not None:
        _set(ns, "adaptive_min_samples", args.adaptive_min_samples, "--adaptive-min-samples")
    if args.denoise is not None:
        ns.use_denoising = args.denoise
    if args.multilayer:
        ns.denoising_store_passes = True  # every pass: the denoising data too
    for opt in ("spectral_scheme", "shadow", "sampler", "scatter", "volume_sampling", "octree_depth",
                "octree_visit_cost", "majorant_thinning", "majorant_scale", "step", "adjoint_splitting",
                "adjoint_window"):
        if getattr(args, opt) is not None:
            _set(ns, opt, getattr(args, opt), "--" + opt.replace("_", "-"))

    if args.engine == "cycles":
        # Cycles renders without returning to Python, where a handler would run: Ctrl-C ends the process.
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        configure_cycles(scene, ns.samples, args.time_limit, ns.max_bounces, args.threads or 0, args.seed or 0)
        if ns.use_adaptive_sampling:  # the same adaptive sampling in Cycles (its own, with these settings)
            scene.cycles.use_adaptive_sampling = True
            scene.cycles.adaptive_threshold = ns.adaptive_threshold
            scene.cycles.adaptive_min_samples = ns.adaptive_min_samples
    else:
        scene.render.engine = "NIMBUS"

    im = scene.render.image_settings
    # Blender 5 names multilayer a media type, whose one file format is OPEN_EXR_MULTILAYER.
    im.media_type = "MULTI_LAYER_IMAGE" if args.multilayer else "IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER" if args.multilayer else "OPEN_EXR"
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
    from nimbus import engine as nimbus_engine
    with nimbus_engine.FRAME_HOLD.pinned():  # one render job per frame: hold the scene across them
        for frame in range(first, last + 1):
            scene.frame_set(frame)
            rec = render_frame(args, scene, ns, frame_output(scene, out, frame), frame)
            print(f"frame {frame}: seconds={rec['seconds']:.3f} spp={rec['spp']} lookups={rec['lookups']} "
                  f"method={rec['method']}", flush=True)
            records.append(rec)
            if rec["interrupted"]:
                break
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

    where = f"frame {frame}: " if frame is not None else ""
    if nimbus_engine.INTERRUPT.is_set():  # Ctrl-C before this frame began (while the file opened)
        raise SystemExit(130)
    scene.render.filepath = str(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            out.unlink()
    except OSError as e:
        raise SystemExit(f"nimbus: error: {where}cannot write {out}: {e.strerror or e}")
    from nimbus import core
    loads = core.native.grid_cache()["loads"]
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
    # The engine printed its errors already (once each, on stderr); a fatal one is among them.
    errors = list(dict.fromkeys(info.get("errors", [])))
    interrupted = bool(info.get("interrupted")) or nimbus_engine.INTERRUPT.is_set()
    if interrupted:
        print(f"nimbus: interrupted (Ctrl-C): {where}{out} holds what was rendered ({spp} samples per pixel)",
              file=sys.stderr, flush=True)
    return {"frame": frame if frame is not None else scene.frame_current, "file": str(out), "seconds": seconds,
            "interrupted": interrupted, "spp": spp, "lookups": lookups, "method": method, "stats": info.get("stats", {}),
            "plan": info.get("plan", {}), "warnings": info.get("warnings", []), "errors": errors,
            "grid_loads": core.native.grid_cache()["loads"] - loads,  # grids read from files for this frame
            "denoised": bool(info.get("denoised"))}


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
             "errors": errors, "denoised": all(r["denoised"] for r in records)}
        if animation:
            d["frames"] = records
        try:
            Path(args.stats).write_text(json.dumps(d, indent=2))
        except OSError as e:
            print(f"nimbus: error: --stats {args.stats}: {e.strerror or e}", file=sys.stderr)
            errors.append(f"--stats {args.stats}: {e.strerror or e}")
    tail = f" frames={args.frames[0]}-{args.frames[1]}" if animation else ""
    print(f"nimbus: engine={args.engine} seconds={seconds:.3f} spp={spp} lookups={lookups} method={method}{tail}",
          flush=True)
    if any(r["interrupted"] for r in records):
        return 130  # the shell's status for Ctrl-C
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
