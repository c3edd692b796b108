"""The farm driver (`python3 build.py farm`): frames and sample ranges as Ray tasks, merged.

    python3 build.py farm SCENE [--address auto|HOST:PORT] [--frames A-B] [--chunks K]
        [--shared-fs] [--retries N] [--workers N] [render flags] [--out FILE.exr] [--stats FILE.json]

Each frame's samples [S0, S0 + spp) are split into K ranges; every (frame, range) is a Ray task
that renders through the same path as `build.py render` (nimbus.farm.worker) and returns a
multilayer EXR with every pass and the per-pixel sample count. A frame's ranges are merged
(nimbus.farm.layers) into one multilayer EXR plus the PNG preview beside it, named as
`build.py render` names them. Finished ranges are kept under <out folder>/.nimbus-farm/<job>/,
so a driver started again on the same job renders only what is missing. The last line is the
render summary with ` farm=<tasks rendered by this run>` after it."""
import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from .. import cli
from . import assets, layers
from .tasks import SceneError, forget_running

# Render flags a task passes on unchanged (argparse dest, flag).
PASSED_FLAGS = (("max_bounces", "--max-bounces"), ("seed", "--seed"), ("method", "--method"),
                ("spectral_scheme", "--spectral-scheme"), ("shadow", "--shadow"), ("scatter", "--scatter"),
                ("volume_sampling", "--volume-sampling"), ("sampler", "--sampler"),
                ("octree_depth", "--octree-depth"), ("octree_visit_cost", "--octree-visit-cost"),
                ("majorant_scale", "--majorant-scale"), ("step", "--step"),
                ("adaptive_threshold", "--adaptive-threshold"), ("adaptive_min_samples", "--adaptive-min-samples"))


class FarmError(RuntimeError):
    """A job that cannot run or failed (a message for the user)."""


def build_parser():
    p = cli.build_parser()
    p.prog = "build.py farm"
    p.description = "Render a Blender volume scene on a Ray cluster: frames and sample ranges as tasks, merged."
    p.add_argument("--address", help="the Ray cluster ('auto': the one `ray start` runs on this machine; "
                   "HOST:PORT); default: a local cluster on this machine, 127.0.0.1 only")
    p.add_argument("--chunks", type=cli.ranged(int, 1, 1 << 16), default=4,
                   help="sample ranges per frame (default 4)")
    p.add_argument("--shared-fs", action="store_true",
                   help="workers read the .blend and its files at the driver's paths (no shipping)")
    p.add_argument("--retries", type=cli.ranged(int, 0, 100), default=3,
                   help="times a task whose worker died is run again elsewhere (default 3)")
    p.add_argument("--workers", type=cli.ranged(int, 1, 4096),
                   help="CPUs of the local cluster (default: all cores); ignored with --address")
    return p


def frame_file(out, frame, animation):
    """The output of `frame`, as `build.py render` names it: the last run of '#'s in the file
    name is the frame (zero-padded); an animation without one gets _0001 before the extension."""
    name = out.name
    runs = list(re.finditer(r"#+", name))
    if runs:
        m = runs[-1]
        return out.with_name(f"{name[:m.start()]}{frame:0{len(m.group())}d}{name[m.end():]}")
    return out.with_name(f"{out.stem}_{frame:04d}{out.suffix}") if animation else out


def split(total, chunks):
    """[(offset, count)] of `chunks` ranges as equal as possible covering [0, total)."""
    base, extra = divmod(total, chunks)
    out, at = [], 0
    for k in range(chunks):
        n = base + (1 if k < extra else 0)
        out.append((at, n))
        at += n
    return out


def discover(blend, frames):
    """assets.discover in a bpy process of its own (the driver keeps bpy and Ray apart)."""
    argv = [sys.executable, "-m", "nimbus.farm.assets", str(blend)]
    if frames:
        argv += ["--frames", f"{frames[0]}-{frames[1]}"]
    proc = subprocess.run(argv, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("ASSETS "):
            return json.loads(line[7:])
    raise FarmError(f"could not read {blend}: {(proc.stderr or proc.stdout).strip()[-2000:]}")


class Farm:
    """One farm job. prepare() reads the scene and plans the ranges, connect() joins Ray,
    ship() puts the files in the object store, run() renders what is missing and merges."""

    def __init__(self, args):
        self.args = args
        self.blend = cli.resolve_scene(args.scene)
        self.ray = None
        self.refs = {}
        self.records = []
        self.tasks_run = 0
        self.merge_seconds = {}  # frame -> seconds to read, merge and write its ranges
        self.merged = set()  # frames written
        self.done = {}  # (frame, offset, n) -> record of each finished range
        self.seconds = 0.0

    @classmethod
    def from_argv(cls, argv):
        return cls(build_parser().parse_args(argv))

    # ---------------------------------------------------------------- plan
    def prepare(self):
        a = self.args
        if a.engine != "nimbus":
            raise FarmError("the farm renders with Nimbus (--engine cycles is for single renders)")
        if a.time_limit:
            raise FarmError("--time-limit cannot be merged exactly across ranges; give --spp")
        if a.multilayer:
            raise FarmError("the farm always writes multilayer EXRs; leave --multilayer out")
        found = discover(self.blend, a.frames)
        self.found = found
        if found["problems"] and not a.shared_fs:
            raise FarmError("; ".join(found["problems"]))
        if found["missing"] and not a.shared_fs:
            raise FarmError("; ".join(f"VDB or image file not found: {p}" for p in found["missing"]))
        sc = found["scene"]
        if not a.spp and sc["time_limit"] > 0:
            raise FarmError(f"{self.blend.name} renders to a time limit ({sc['time_limit']:g} s), which cannot be "
                            "merged exactly across ranges; give --spp")
        adaptive = a.adaptive_threshold if a.adaptive_threshold is not None else sc["adaptive_threshold"]
        if adaptive > 0:
            raise FarmError("adaptive sampling cannot be merged exactly across ranges (each range would stop its "
                            "pixels by its own noise); give --adaptive-threshold 0 for a fixed sample count")
        self.spp = a.spp or sc["samples"]
        if a.chunks > self.spp:
            raise FarmError(f"--chunks {a.chunks} is more ranges than samples per pixel ({self.spp})")
        self.animation = a.frames is not None
        self.frames = list(range(a.frames[0], a.frames[1] + 1)) if self.animation else [sc["frame_current"]]
        self.threads = a.threads if a.threads else 1
        flags = ["--threads", str(self.threads)]
        if a.res:
            flags += ["--res", f"{a.res[0]}x{a.res[1]}"]
        for dest, flag in PASSED_FLAGS:
            v = getattr(a, dest)
            if v is not None:
                flags += [flag, str(v)]
        # Denoising runs after the merge, on the merged image and denoising data: tasks never denoise.
        self.denoise = a.denoise if a.denoise is not None else sc["denoise"]
        self.denoise_with = (sc["denoising_input_passes"], sc["denoising_prefilter"] == "ACCURATE")
        flags += ["--no-denoise"]
        self.flags = flags
        self.base = a.sample_offset or 0
        self.ranges = [(self.base + o, n) for o, n in split(self.spp, a.chunks)]
        self.hashes = {p: assets.file_digest(p) for p in [str(self.blend)] + found["files"]}
        key = json.dumps({"blend": self.hashes[str(self.blend)], "files": sorted(self.hashes.values()),
                          "flags": flags}, sort_keys=True)
        self.job = hashlib.sha256(key.encode()).hexdigest()[:16]
        self.out = cli.output_path(argparse.Namespace(out=a.out, engine="farm"), self.blend)
        self.parts = self.out.parent / ".nimbus-farm" / self.job
        self.parts.mkdir(parents=True, exist_ok=True)
        return self

    def part_path(self, frame, offset, n):
        return self.parts / f"f{frame:07d}_s{offset:08d}_n{n:08d}.exr"

    def done_ranges(self):
        """{(frame, offset, n): record} of ranges finished by earlier runs of this job."""
        done = {}
        for f in self.frames:
            for o, n in self.ranges:
                exr = self.part_path(f, o, n)
                rec = exr.with_suffix(".json")
                # The EXR is moved into place whole, then its record written: a record marks a range done.
                if exr.is_file() and rec.is_file():
                    try:
                        done[(f, o, n)] = json.loads(rec.read_text())
                    except ValueError:
                        pass  # a record cut short: render the range again
        return done

    # ---------------------------------------------------------------- cluster
    def connect(self):
        import ray

        self.ray = ray
        if ray.is_initialized():
            return self
        common = dict(log_to_driver=False, logging_level="warning")
        if self.args.address:
            ray.init(address=self.args.address, **common)
        else:
            ray.init(address="local", num_cpus=self.args.workers or os.cpu_count(), include_dashboard=False,
                     _node_ip_address="127.0.0.1", **common)
        return self

    def ship(self):
        """Every file once into the object store (not with --shared-fs)."""
        if self.args.shared_fs:
            return self
        for path, digest in self.hashes.items():
            if digest not in self.refs:
                self.refs[digest] = self.ray.put(Path(path).read_bytes())
        return self

    def spec(self, frame, offset, n):
        s = {"job": self.job, "frame": frame, "offset": offset, "spp": n, "flags": self.flags,
             "shared_fs": self.args.shared_fs}
        if self.args.shared_fs:
            s["blend_path"] = str(self.blend)
        else:
            b = str(self.blend)
            s["blend"] = {"hash": self.hashes[b], "ref": [self.refs[self.hashes[b]]]}
            s["files"] = [{"path": p, "hash": self.hashes[p], "ref": [self.refs[self.hashes[p]]]}
                          for p in self.found["files"]]
            s["remap"] = self.found["remap"]
        return s

    # ---------------------------------------------------------------- run
    def run(self):
        from .tasks import render_range

        ray = self.ray
        t0 = time.perf_counter()
        done = self.done = self.done_ranges()
        total = len(self.frames) * len(self.ranges)
        if done:
            print(f"farm: resuming job {self.job}: {len(done)} of {total} ranges already rendered", flush=True)
        forget_running(self.job)  # what a killed driver of this job left in the cluster's store
        remote = ray.remote(render_range).options(num_cpus=self.threads, max_retries=self.args.retries,
                                                  retry_exceptions=False)
        pending = {}
        for f in self.frames:
            for o, n in self.ranges:
                if (f, o, n) not in done:
                    pending[remote.remote(self.spec(f, o, n))] = (f, o, n)
        for f in self.frames:
            self._merge_if_complete(f, done)
        progress = Progress(total, len(done), self.spp * len(self.frames), sum(k[2] for k in done))
        progress.show()
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    f, o, n = pending.pop(ref)
                    try:
                        res = ray.get(ref)
                    except ray.exceptions.RayTaskError as e:
                        cause = getattr(e, "cause", None)
                        raise FarmError(str(cause) if isinstance(cause, SceneError) else
                                        f"frame {f}, samples [{o}, {o + n}): {cause or e}") from None
                    except ray.exceptions.RayError as e:  # workers died more often than --retries
                        raise FarmError(f"frame {f}, samples [{o}, {o + n}) failed after {self.args.retries} "
                                        f"retries: {type(e).__name__}: {str(e).splitlines()[0]}") from None
                    self.tasks_run += 1
                    exr = self.part_path(f, o, n)
                    tmp = exr.with_name(exr.name + ".part")
                    tmp.write_bytes(res.pop("exr"))
                    tmp.replace(exr)
                    rec = dict(res, frame=f, offset=o, spp=n)
                    exr.with_suffix(".json").write_text(json.dumps(rec))  # last: it marks the range done
                    done[(f, o, n)] = rec
                    self.records.append(rec)
                    progress.add(n)
                    self._merge_if_complete(f, done)
                if not ready:
                    progress.show()
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            progress.close()
            forget_running(self.job)
        self.seconds = time.perf_counter() - t0
        return self

    def _merge_if_complete(self, frame, done):
        keys = [(frame, o, n) for o, n in self.ranges]
        if not all(k in done for k in keys):
            return
        out = frame_file(self.out, frame, self.animation)
        if frame in self.merged:
            return
        t0 = time.perf_counter()
        parts = [layers.read_layers(self.part_path(*k)) for k in keys]
        merged = layers.merge_layers([p for p, _ in parts])
        if self.denoise:
            merged = denoise_merged(merged, *self.denoise_with)
        out.parent.mkdir(parents=True, exist_ok=True)
        layers.write_layers(out, merged, parts[0][1])
        png = out.with_suffix(".png")
        cli.write_png_preview(out, png)
        self.merged.add(frame)
        self.merge_seconds[frame] = time.perf_counter() - t0
        seconds = sum(done[k].get("render_seconds", 0) for k in keys)
        print(f"frame {frame}: wrote {out} ({len(keys)} ranges, spp={self.spp}, render seconds={seconds:.3f})",
              flush=True)

    # ---------------------------------------------------------------- report
    def summary(self):
        recs = list(self.done.values())
        lookups = sum(r.get("lookups", 0) for r in recs)
        method = ",".join(dict.fromkeys(r.get("method", "") for r in recs)) or "none"
        tail = f" frames={self.frames[0]}-{self.frames[-1]}" if self.animation else ""
        return (f"nimbus: engine=nimbus seconds={self.seconds:.3f} spp={self.spp} "
                f"lookups={lookups} method={method}{tail} farm={self.tasks_run}")

    def write_stats(self, path):
        per_node = {}
        for r in self.records:
            per_node[r["node"]] = per_node.get(r["node"], 0) + r["fetched_bytes"]
        Path(path).write_text(json.dumps({
            "job": self.job, "tasks": self.tasks_run, "resumed": len(self.done) - self.tasks_run,
            "frames": self.frames, "ranges": self.ranges, "spp": self.spp, "seconds": self.seconds,
            "shipped_bytes": sum(Path(p).stat().st_size for p in self.hashes) if not self.args.shared_fs else 0,
            "fetched_bytes_per_node": per_node, "merge_seconds": self.merge_seconds, "records": self.records},
            indent=2))


def denoise_merged(merged, input_passes, prefilter):
    """Combined denoised (nimbus.denoise, the OIDN of the bpy wheel beside the driver's Ray), the
    merged image kept as Noisy Image, as a render with Denoise and Denoising Data writes them."""
    from .. import denoise

    color = merged["Combined"][0]
    albedo = merged.get("Denoising Albedo", (None,))[0] if input_passes != "RGB" else None
    normal = merged.get("Denoising Normal", (None,))[0] if input_passes == "RGB_ALBEDO_NORMAL" else None
    try:
        den = denoise.denoise_image(color, albedo, normal, prefilter=prefilter)
    except denoise.DenoiseError as e:
        raise FarmError(f"denoising the merged frame failed: {e}") from None
    return dict(merged, **{"Noisy Image": merged["Combined"], "Combined": (den, merged["Combined"][1])})


class Progress:
    """A bar on a terminal, a line per finished range otherwise: ranges done, samples per
    pixel per second (over the frames), time left."""

    def __init__(self, total, done, spp_total, spp_done):
        self.total, self.count, self.spp_total, self.spp_done = total, done, spp_total, spp_done
        self.start_spp, self.t0 = spp_done, time.perf_counter()
        self.tty = sys.stdout.isatty()

    def add(self, spp):
        self.count += 1
        self.spp_done += spp
        self.show(line=True)

    def show(self, line=False):
        if not self.tty and not line:
            return
        dt = time.perf_counter() - self.t0
        rate = (self.spp_done - self.start_spp) / dt if dt > 0 else 0.0
        left = (self.spp_total - self.spp_done) / rate if rate > 0 else float("nan")
        bar = "#" * int(20 * self.count / max(1, self.total))
        eta = f"{left:.0f} s left" if left == left else "time left unknown"
        text = f"farm: [{bar:<20}] {self.count}/{self.total} ranges | {rate:.2f} samples/s per pixel | {eta}"
        print(("\r" + text) if self.tty else text, end="" if self.tty else "\n", flush=True)

    def close(self):
        if self.tty:
            print(flush=True)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return e.code
    code = 0
    try:
        farm = Farm(args)
    except SystemExit as e:  # cli.resolve_scene's message ("nimbus: error: ...")
        print(e.code, file=sys.stderr, flush=True)
        return 1
    try:
        farm.prepare().connect().ship().run()
    except SystemExit as e:  # cli.output_path's message
        print(e.code, file=sys.stderr, flush=True)
        code = 1
    except (FarmError, layers.LayerError) as e:
        print(f"nimbus: error: {e}", file=sys.stderr, flush=True)
        code = 1
    except KeyboardInterrupt:
        print("nimbus: interrupted (Ctrl-C); finished ranges are kept, run the same command to resume",
              file=sys.stderr, flush=True)
        code = 130
    finally:
        if farm.ray is not None and farm.ray.is_initialized():
            farm.ray.shutdown()  # (before the os._exit of __main__, which skips atexit)
    if hasattr(farm, "spp"):
        if args.stats:
            farm.write_stats(args.stats)
        print(farm.summary(), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
