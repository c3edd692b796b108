#!/usr/bin/env python3
"""Nimbus build driver: set-up, native build, renders, tests, the extension package.

    python3 build.py setup      apt packages, .venv, native module, scenes (idempotent)
    python3 build.py render ... render a shipped scene or a .blend (see --help)
    python3 build.py farm ...   render on a Ray cluster: frames x sample ranges, merged (see --help)
    python3 build.py test [PATHS] [PYTEST ARGS]
                                run the test suite in two processes, then the tests marked
                                ray in one (or the chosen test files, in one process)
    python3 build.py test --sanitize [PATHS]
                                build the core with ASan and UBSan (g++) into native/build/asan
                                and run tests/core (or PATHS) against it; the normal build is
                                untouched
    python3 build.py fuzz [--seconds N]
                                libFuzzer on the VDB loader (clang, installed on demand) for N s
                                (default 60), seeded from the shipped VDBs; prints exec/s and
                                coverage, fails on a crash in Nimbus' code
    python3 build.py bench ...  speed/accuracy benchmark
    python3 build.py package [--out PATH]
                                set-up, then the Blender extension zip (Install from Disk);
                                default dist/nimbus-<version>-linux-x64.zip

Runs with any Python 3; the work happens in .venv (Python 3.11, as bpy needs).
"""
import base64
import hashlib
import os
import re
import shutil
import subprocess
import sys
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
VENV_PY = VENV / "bin" / "python"
NATIVE_SRC = ROOT / "native" / "src"
NATIVE_BUILD = ROOT / "native" / "build"
ADDON = ROOT / "addon"
PACKAGE = ADDON / "nimbus"
SCENES = ROOT / "blender_scenes"
DIST = ROOT / "dist"
MANIFEST = PACKAGE / "blender_manifest.toml"
# Repository tools in the package that an installed extension does not ship: they find
# scenes and tests through the repository and import the package as `nimbus`, while
# Blender imports an installed extension as `bl_ext.<repository>.nimbus`.
PACKAGE_DEV_ONLY = ("cli.py", "bench.py", "bench_first.py", "bench_variance.py", "farm")
PACKAGE_PLATFORM = "linux-x64"

# Debian packages whose headers OpenVDB's C++ headers include, and Embree (mesh domains).
APT_PACKAGES = ["g++", "libopenvdb-dev", "libnanovdb-dev", "libboost-dev", "libtbb-dev", "libblosc-dev", "libimath-dev",
                "libembree-dev"]
# Only `package` needs this (auditwheel rewrites run paths with it); installed on demand.
PACKAGE_APT_PACKAGES = ["patchelf"]
# The native module and its reader ship in the extension as this wheel (Blender installs
# the wheels a manifest lists), repaired by auditwheel: every library outside the
# manylinux allow-list is bundled, so the extension loads on any Linux x64 Blender 5.0
# whose glibc is at least the build machine's.
WHEEL_PACKAGE = "nimbus_core"
WHEEL_DIR = ROOT / "dist" / "wheels"
# Only `fuzz` (clang's libFuzzer and ASan runtimes) needs these; installed on demand.
FUZZ_APT_PACKAGES = ["clang", "libclang-rt-14-dev"]
PY_REQUIREMENTS = [
    "bpy==5.0.1",
    "numpy>=1.24,<2",
    "OpenEXR==3.5.3",
    "pybind11==3.1.0",
    "pytest==9.2.0",
    "pytest-xdist==3.9.0",  # build.py test runs the suite in TEST_WORKERS processes
    "matplotlib==3.11.2",
    "hypothesis==6.173.2",
    "ray==2.61.0",  # the farm (build.py farm): tasks, retries and the object store
    "auditwheel==6.6.0",  # build.py package: the native wheel with its libraries bundled (6.7+ needs a newer patchelf than Debian 12 has)
]
TEST_WORKERS = 2  # at most (and at most the cores): each test's renders use two threads already
CXXFLAGS = ["-std=c++17", "-O3", "-fPIC", "-Wall", "-Wno-deprecated-declarations",
            "-fno-math-errno", "-DNDEBUG", "-pthread"]
# For the module's sources that do not use OpenVDB: calls inside the module bind locally
# and inline (no PLT hop per lookup). Sources that use OpenVDB keep default visibility:
# OpenVDB compares type info across its library boundary.
LOCAL_FLAGS = ["-fvisibility=hidden", "-fno-semantic-interposition"]
LIBS = ["-lopenvdb", "-lembree3", "-ltbb", "-pthread"]


def log(msg):
    print(f"[build] {msg}", flush=True)


def run(cmd, **kw):
    kw.setdefault("check", True)
    return subprocess.run([str(c) for c in cmd], **kw)


# ---------------------------------------------------------------- set-up steps

def ensure_apt(packages=APT_PACKAGES):
    missing = [p for p in packages
               if subprocess.run(["dpkg-query", "-W", "-f=${Status}", p], capture_output=True, text=True)
               .stdout.strip() != "install ok installed"]
    if not missing:
        return
    cmd = ["apt-get", "install", "-y", "--no-install-recommends"] + missing
    if os.geteuid() != 0:
        sys.exit("[build] missing Debian packages; run as root:\n  sudo apt-get update && sudo "
                 + " ".join(cmd))
    log("installing Debian packages: " + " ".join(missing))
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    run(["apt-get", "update", "-q"], env=env, stdout=subprocess.DEVNULL)
    run(cmd, env=env, stdout=subprocess.DEVNULL)


def find_python311():
    if sys.version_info[:2] == (3, 11):
        return sys.executable
    for name in ("python3.11",):
        path = shutil.which(name)
        if path:
            return path
    sys.exit("[build] Python 3.11 is needed (bpy 5.0.1 is built for it); install python3.11 and retry")


def ensure_venv():
    stamp = VENV / ".nimbus-requirements"
    want = hashlib.sha256("\n".join(PY_REQUIREMENTS).encode()).hexdigest()
    if VENV_PY.exists() and stamp.exists() and stamp.read_text() == want:
        return
    if not VENV_PY.exists():
        log("creating .venv (Python 3.11)")
        run([find_python311(), "-m", "venv", VENV])
    log("installing Python packages: " + ", ".join(PY_REQUIREMENTS))
    run([VENV_PY, "-m", "pip", "install", "-q", "--disable-pip-version-check"] + PY_REQUIREMENTS)
    # Make the add-on package importable as `nimbus` in the venv (headless bpy scripts).
    site = subprocess.run([VENV_PY, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "nimbus-addon.pth").write_text(str(ADDON) + "\n")
    stamp.write_text(want)


def python_build_info():
    code = ("import sysconfig, pybind11; print(sysconfig.get_paths()['include']); "
            "print(pybind11.get_include()); print(sysconfig.get_config_var('EXT_SUFFIX'))")
    out = subprocess.run([VENV_PY, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    return out[0], out[1], out[2]


def native_module_path():
    return PACKAGE / ("_nimbus_core" + python_build_info()[2])


def run_compiles(commands, what):
    """Each (source, command) on all cores, the slowest first (OpenVDB's and pybind11's
    includers), so that no long compile starts last; stops at the first failure."""
    def cost(job):
        text = Path(job[0]).read_text()
        return ("openvdb/" in text, "pybind11" in text, len(text))

    commands = sorted(commands, key=cost, reverse=True)
    with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
        results = pool.map(lambda job: subprocess.run([str(a) for a in job[1]], capture_output=True, text=True),
                           commands)
        for (src, _), res in zip(commands, results):
            if res.returncode != 0:
                sys.stderr.write(res.stdout + res.stderr)
                sys.exit(f"[build] compiling {Path(src).name}{what} failed")


def compile_parallel(jobs, flags, what):
    """g++ -c for each (source, object) in `jobs` (run_compiles)."""
    run_compiles([(src, ["g++", *flags, *([] if "openvdb/" in Path(src).read_text() else LOCAL_FLAGS), "-c",
                         src, "-o", obj]) for src, obj in jobs], what)


def build_native():
    py_inc, pb_inc, suffix = python_build_info()
    target = PACKAGE / ("_nimbus_core" + suffix)
    NATIVE_BUILD.mkdir(parents=True, exist_ok=True)
    headers = sorted(NATIVE_SRC.glob("*.h"))
    newest_header = max((h.stat().st_mtime for h in headers), default=0)
    flags_file = NATIVE_BUILD / "flags"
    flags = " ".join(CXXFLAGS + LOCAL_FLAGS + LIBS + [py_inc, pb_inc])
    flags_changed = not flags_file.exists() or flags_file.read_text() != flags
    jobs = []
    objects = []
    for src in sorted(NATIVE_SRC.glob("*.cpp")):
        obj = NATIVE_BUILD / (src.stem + ".o")
        objects.append(obj)
        if flags_changed or not obj.exists() or obj.stat().st_mtime < max(src.stat().st_mtime, newest_header):
            jobs.append((src, obj))
    if jobs:
        log(f"compiling {len(jobs)} native source file(s)")
        compile_parallel(jobs, CXXFLAGS + ["-I", py_inc, "-I", pb_inc], "")
    if jobs or not target.exists() or any(o.stat().st_mtime > target.stat().st_mtime for o in objects):
        log(f"linking {target.relative_to(ROOT)}")
        run(["g++", "-shared", "-o", target, *objects, *LIBS])
    build_reader(py_inc, pb_inc, flags_changed)
    flags_file.write_text(flags)
    return target


READER_SRC = ROOT / "native" / "reader" / "vdb_reader.cpp"
READER_OBJECTS = ("vdb_io", "vdb_loader", "grid")  # the module's own objects it links


def build_reader(py_inc, pb_inc, force=False):
    """The VDB reader executable beside the module (vdb_loader.h: each grid is read in a
    fresh process, so a fault inside OpenVDB cannot take Blender down)."""
    exe = PACKAGE / "nimbus_vdb_reader"
    obj = NATIVE_BUILD / "vdb_reader_main.o"
    headers = sorted(NATIVE_SRC.glob("*.h"))
    if force or stale(obj, [READER_SRC] + headers):
        run(["g++", *CXXFLAGS, "-I", NATIVE_SRC, "-c", READER_SRC, "-o", obj])
    objects = [obj] + [NATIVE_BUILD / f"{n}.o" for n in READER_OBJECTS]
    if force or stale(exe, objects):
        log(f"linking {exe.relative_to(ROOT)}")
        run(["g++", "-o", exe, *objects, *DEBUG_LIBS])  # OpenVDB's half floats need libImath here
    return exe


def build_scenes():
    run([VENV_PY, SCENES / "make_scenes.py", "--if-stale"])


def setup():
    ensure_apt()
    ensure_venv()
    build_native()
    build_scenes()


# ---------------------------------------------------------------- fuzzing and sanitizers

FUZZ_BUILD = NATIVE_BUILD / "fuzz"
ASAN_BUILD = NATIVE_BUILD / "asan"
FUZZ_DIR = ROOT / "native" / "fuzz"
# Nimbus' loader code, built with the fuzzer's instrumentation (libopenvdb is not).
FUZZ_SOURCES = [FUZZ_DIR / "vdb_fuzz.cpp", NATIVE_SRC / "vdb_loader.cpp", NATIVE_SRC / "vdb_io.cpp",
                NATIVE_SRC / "grid.cpp"]
FUZZ_FLAGS = ["-std=c++17", "-g1", "-O1", "-fno-omit-frame-pointer", "-Wno-deprecated-declarations",
              "-fsanitize=fuzzer,address,undefined", "-fno-sanitize=vptr", "-fno-sanitize-recover=undefined",
              "-pthread"]
FUZZ_MAX_LEN = 32768  # seeds above this are cut to it
# Unoptimised builds call Imath's half conversion instead of inlining it (libimath-dev).
DEBUG_LIBS = LIBS + ["-lImath"]
SANITIZE_DESELECT = ["tests/core/test_render.py::test_cancel_stops_quickly",
                     # compiles its own driver from the sources without sanitizers: a repeat
                     "tests/core/test_majorant_cancel.py::test_majorant_build_stops_on_cancel",
                     # long statistical runs (a sixth of the sanitized time) over code that the
                     # other equiangular and overlapping-volume tests run under the sanitizers too
                     "tests/core/test_equiangular.py::test_single_scattering_from_a_point_light_matches_quadrature",
                     "tests/core/test_tracking_faults.py::test_twenty_coincident_volumes_act_as_one_twenty_times_denser"]
SANITIZE_FLAGS = ["-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=undefined"]


def stale(target, sources, stamp_text=None, stamp=None):
    """True if `target` is missing or older than any source, or its flags stamp differs."""
    if stamp is not None and (not stamp.exists() or stamp.read_text() != stamp_text):
        return True
    if not target.exists():
        return True
    t = target.stat().st_mtime
    return any(p.stat().st_mtime > t for p in sources)


def build_fuzzer():
    ensure_apt(FUZZ_APT_PACKAGES)
    FUZZ_BUILD.mkdir(parents=True, exist_ok=True)
    exe = FUZZ_BUILD / "vdb_fuzz"
    headers = sorted(NATIVE_SRC.glob("*.h"))
    compile_flags = [f.replace("-fsanitize=fuzzer,", "-fsanitize=fuzzer-no-link,") for f in FUZZ_FLAGS]
    objects, todo = [], []
    for src in FUZZ_SOURCES:
        obj = FUZZ_BUILD / (src.stem + ".o")
        objects.append(obj)
        # OpenVDB's templates instantiated in vdb_io.cpp (tree reading) keep edge coverage
        # but not comparison tracing, which made each execution 2.5x slower.
        extra = ["-fno-sanitize-coverage=trace-cmp"] if src.name == "vdb_io.cpp" else []
        cmd = ["clang++", *compile_flags, *extra, "-I", NATIVE_SRC, "-c", src, "-o", obj]
        stamp = FUZZ_BUILD / (src.stem + ".flags")
        if stale(obj, [src] + headers, " ".join(map(str, cmd)), stamp):
            todo.append((src, cmd, stamp))
    if todo:
        log(f"compiling {', '.join(src.name for src, _, _ in todo)} for the fuzzer "
            "(clang, -fsanitize=fuzzer,address,undefined)")
        run_compiles([(src, cmd) for src, cmd, _ in todo], " for the fuzzer")
        for _, cmd, stamp in todo:
            stamp.write_text(" ".join(map(str, cmd)))
    if stale(exe, objects):
        run(["clang++", *FUZZ_FLAGS, *objects, "-o", exe, *DEBUG_LIBS])
    return exe


SEED_SCRIPT = """
import sys, numpy as np
from nimbus import core
out = sys.argv[1]
w = lambda name, grids, m=np.eye(4): core.native.write_vdb(f"{out}/{name}.vdb", grids, m)
a = np.zeros((6, 5, 4), np.float32); a[1:4, 1:3, 1:3] = 0.5; a[2, 2, 2] = -1
w("tiny_float", {"density": a})
w("two_grids", {"density": a, "temperature": 2 * a}, np.diag([0.1, 0.2, 0.3, 1.0]))
w("vector", {"velocity": np.ones((3, 3, 3, 3), np.float32)})
t = np.zeros((18, 18, 18), np.float32); t[:16, :16, :16] = 1.0
w("tiles", {"density": t})
w("empty", {"density": np.zeros((2, 2, 2), np.float32)})
# An int32 tree stores 4-byte values as a float tree does: a patched type name makes one.
i = np.zeros((5, 5, 5), np.int32); i[1:4, 1:4, 1:4] = 2
w("int32", {"density": i.view(np.float32)})
p = f"{out}/int32.vdb"
open(p, "wb").write(open(p, "rb").read().replace(b"Tree_float_5_4_3", b"Tree_int32_5_4_3"))
"""


def fuzz_seeds():
    """The seed corpus: the shipped VDBs that fit FUZZ_MAX_LEN, the first bytes of the
    larger ones, and a few tiny files (float, two grids, vector, tiles, empty)."""
    seeds = FUZZ_BUILD / "seeds"
    shutil.rmtree(seeds, ignore_errors=True)
    seeds.mkdir(parents=True)
    for vdb in sorted((SCENES / "generated").glob("*.vdb")):
        data = vdb.read_bytes()
        (seeds / vdb.name).write_bytes(data[:FUZZ_MAX_LEN])
    run([VENV_PY, "-c", SEED_SCRIPT, seeds], env=dict(os.environ, PYTHONPATH=str(ADDON)))
    return seeds


RUNTIME_FRAME = re.compile(r"^(__asan|__interceptor|__sanitizer|__ubsan|__lsan|operator new|operator delete|"
                           r"malloc|calloc|realloc|free|std::__throw|__cxa|abort|raise|__GI_|fuzzer::)")


def first_frame(report):
    """(function, location) of the first stack frame of a sanitizer report that is not the
    sanitizer's runtime, libc or libstdc++: the code that did the bad access. The location
    is a source file:line where symbols exist (Nimbus' code), else the module."""
    for line in report.splitlines():
        m = re.match(r"\s*#\d+ 0x[0-9a-f]+ in (.*)$", line)
        if not m:
            continue
        text = m.group(1)
        mod = re.search(r" \((/[^()]*?)(\+0x[0-9a-f]+)?\)( \(BuildId: \w+\))?$", text)
        if mod:
            func, where = text[:mod.start()], mod.group(1)
        else:
            func, _, where = text.rpartition(" ")
        if RUNTIME_FRAME.match(func) or re.search(r"libc\.so|libstdc\+\+|libgcc|compiler-rt|ld-linux", where):
            continue
        return func, where
    return "?", "?"


def in_nimbus(where):
    return "/native/src/" in where or "/native/fuzz/" in where


def fuzz(seconds):
    setup()
    exe = build_fuzzer()
    seeds = fuzz_seeds()
    corpus = FUZZ_BUILD / "corpus"  # kept between runs, so coverage accumulates
    artifacts = FUZZ_BUILD / "artifacts"
    corpus.mkdir(exist_ok=True)
    shutil.rmtree(artifacts, ignore_errors=True)
    artifacts.mkdir()
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=0:allocator_may_return_null=1:handle_abort=1",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    # -fork keeps the run going past a crash inside OpenVDB (which the loader contains
    # with its forked reader); every crash is then classified below.
    cmd = [exe, "-fork=1", "-ignore_crashes=1", "-ignore_ooms=1", "-ignore_timeouts=1",
           f"-max_total_time={seconds}", f"-max_len={FUZZ_MAX_LEN}", "-timeout=20", "-rss_limit_mb=2048",
           "-malloc_limit_mb=65536",  # huge claimed sizes fail as bad_alloc (see vdb_fuzz.cpp), not as OOM
           "-print_final_stats=1", f"-artifact_prefix={artifacts}/", corpus, seeds]
    log(f"fuzzing the VDB loader for {seconds} s")
    start = time.time()
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env)
    elapsed = time.time() - start
    (FUZZ_BUILD / "last_run.log").write_text(proc.stdout + proc.stderr)
    stats = [ln for ln in (proc.stdout + proc.stderr).splitlines() if re.match(r"#\d+: cov: ", ln)]
    faults = {}
    for art in sorted(artifacts.iterdir()):
        for _ in range(5):  # some faults inside OpenVDB depend on uninitialised memory
            res = subprocess.run([str(exe), str(art)], capture_output=True, text=True, env=env, timeout=120)
            if res.returncode != 0:
                break
        report = res.stdout + res.stderr
        kind = re.search(r"ERROR: (?:AddressSanitizer|UndefinedBehaviorSanitizer|libFuzzer): ([\w-]+)", report)
        kind = kind.group(1) if kind else art.name.split("-")[0]
        if kind == "allocator" or "requested allocation size" in report:
            kind = "huge-allocation"
        if "runtime error:" in report:
            kind = "undefined-behaviour"
        func, where = first_frame(report) if res.returncode != 0 else ("(nondeterministic: does not reproduce in 5 runs)", "?")
        func = re.sub(r"<[^<>]*>", "", re.sub(r"<[^<>]*>", "", func)).replace("openvdb::v10_0::", "openvdb::")
        faults.setdefault((kind, where, func), []).append(art.name)
    nimbus = {k: v for k, v in faults.items() if in_nimbus(k[1])}
    table = []
    for (kind, where, func), arts in sorted(faults.items()):
        owner = "NIMBUS" if (kind, where, func) in nimbus else "OpenVDB"
        table.append(f"{owner}: {kind} in {func} ({Path(where).name}): {len(arts)} input(s), e.g. {arts[0]}")
    (FUZZ_BUILD / "faults.txt").write_text("".join(t + "\n" for t in table))
    for t in table:
        log("fault " + t)
    if proc.returncode != 0 and not stats:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        sys.exit(f"[build] the fuzzer failed (exit {proc.returncode})")
    last = stats[-1] if stats else ""
    m = re.match(r"#(\d+):.*time: (\d+)s", last)
    rate = f"{int(m.group(1)) / max(1, int(m.group(2))):.0f} exec/s overall; " if m else ""
    log(f"fuzzed for {elapsed:.0f} s; {rate}final stats: {last or 'none'}")
    if nimbus:
        sys.exit(f"[build] {sum(len(v) for v in nimbus.values())} crash(es) in Nimbus' code; "
                 f"reproduce with {exe} <input>")
    log(f"no crash in Nimbus' code ({sum(len(v) for v in faults.values())} input(s) crash OpenVDB itself, "
        "which the reader process contains)")
    return 0


def build_sanitized():
    """The core built with ASan and UBSan (g++) into native/build/asan, as a complete copy
    of the package (the .py files and the sanitized module) in native/build/asan/pkg."""
    py_inc, pb_inc, suffix = python_build_info()
    # -g1: line tables only, which is what the sanitizers' stack traces print (a third less
    # compile time than -g).
    flags = [f for f in CXXFLAGS if f not in ("-O3", "-DNDEBUG")] + ["-O1", "-g1"] + SANITIZE_FLAGS
    pkg = ASAN_BUILD / "pkg" / "nimbus"
    target = pkg / ("_nimbus_core" + suffix)
    ASAN_BUILD.mkdir(parents=True, exist_ok=True)
    headers = sorted(NATIVE_SRC.glob("*.h"))
    stamp = " ".join(flags + DEBUG_LIBS + [py_inc, pb_inc])
    flags_file = ASAN_BUILD / "flags"
    jobs, objects = [], []
    for src in sorted(NATIVE_SRC.glob("*.cpp")):
        obj = ASAN_BUILD / (src.stem + ".o")
        objects.append(obj)
        if stale(obj, [src] + headers, stamp, flags_file):
            jobs.append((src, obj))
    if jobs:
        log(f"compiling {len(jobs)} native source file(s) with ASan and UBSan")
        compile_parallel(jobs, flags + ["-I", py_inc, "-I", pb_inc], " (sanitized)")
    flags_file.write_text(stamp)
    # The package's Python files, fresh each time (they are small).
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if path.is_dir() or "__pycache__" in rel.parts or path.suffix in (".so", ".pyc", ".o", ".zip"):
            continue
        dest = pkg / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        if not dest.exists() or dest.read_bytes() != path.read_bytes():
            shutil.copy2(path, dest)
    if jobs or stale(target, objects):
        log(f"linking {target.relative_to(ROOT)}")
        run(["g++", "-shared", *SANITIZE_FLAGS, "-o", target, *objects, *DEBUG_LIBS])
    return pkg.parent


def sanitized_env(pkg_root):
    def lib(name):
        return subprocess.run(["g++", f"-print-file-name={name}"], capture_output=True, text=True,
                              check=True).stdout.strip()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(pkg_root), str(ADDON), env.get("PYTHONPATH")]))
    # ASan's runtime must come first in an uninstrumented Python, and libstdc++ must be
    # loaded when it starts, or it cannot intercept C++ throws. Python's and NumPy's
    # allocations live to exit by design, so no leak check.
    env["LD_PRELOAD"] = os.pathsep.join(filter(None, [lib("libasan.so"), lib("libstdc++.so.6"),
                                                      env.get("LD_PRELOAD")]))
    env["ASAN_OPTIONS"] = "detect_leaks=0:abort_on_error=1:strict_init_order=1:detect_stack_use_after_return=0"
    env["UBSAN_OPTIONS"] = "print_stacktrace=1:halt_on_error=1"
    env["NIMBUS_SANITIZED"] = "1"
    return env


def test_sanitized(rest):
    setup()
    pkg_root = build_sanitized()
    env = sanitized_env(pkg_root)
    # Make sure the tests import the sanitized module, not addon/nimbus/.
    check = ("from nimbus import core; f = core.native.__file__; "
             f"assert f.startswith({str(pkg_root)!r}), f; print(f)")
    found = subprocess.run([VENV_PY, "-c", check], env=env, capture_output=True, text=True)
    if found.returncode != 0:
        sys.exit("[build] the sanitized module is not the one imported:\n" + found.stdout + found.stderr)
    log(f"running the core tests under ASan and UBSan ({found.stdout.strip()})")
    args = [VENV_PY, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    if not chosen_tests(rest):  # (the core tests start no Ray cluster: all in test_workers() processes)
        args += ["-n", str(test_workers()), "--dist", "loadfile", "tests/core"]
    # A test that bounds wall time, which ASan's slow-down on a shared machine makes meaningless.
    args += [f"--deselect={t}" for t in SANITIZE_DESELECT] + rest
    sys.stdout.flush()
    os.chdir(ROOT)
    os.execve(str(VENV_PY), [str(a) for a in args], env)


# ---------------------------------------------------------------- extension package

def manifest_value(key):
    """A top-level string value of the extension manifest (build.py runs on any Python 3,
    so no tomllib)."""
    m = re.search(rf'^{key}\s*=\s*"([^"]*)"', MANIFEST.read_text(), re.MULTILINE)
    if not m:
        sys.exit(f"[build] {MANIFEST.relative_to(ROOT)} has no {key}")
    return m.group(1)


def _wheel_record(files):
    rows = []
    for name, data in files:
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        rows.append(f"{name},sha256={digest},{len(data)}")
    return rows


def build_wheel():
    """dist/wheels/nimbus_core-<version>-cp311-cp311-manylinux_*.whl: the native module and
    its reader (nimbus_core/), repaired by auditwheel (libraries bundled in nimbus_core.libs/
    with $ORIGIN run paths). Built again only when the native build is newer. Its path."""
    native = native_module_path()
    reader = PACKAGE / "nimbus_vdb_reader"
    for f in (native, reader):
        if not f.is_file():
            sys.exit(f"[build] {f.relative_to(ROOT)} is missing; run `python3 build.py setup`")
    version = manifest_value("version")
    py = "cp311"  # (bpy 5.0 is built for Python 3.11, and so is the module)
    existing = sorted(WHEEL_DIR.glob(f"{WHEEL_PACKAGE}-{version}-{py}-{py}-manylinux*.whl"))
    newest = max(native.stat().st_mtime, reader.stat().st_mtime, Path(__file__).stat().st_mtime)
    if len(existing) == 1 and existing[0].stat().st_mtime >= newest:
        return existing[0]
    ensure_apt(PACKAGE_APT_PACKAGES)
    ensure_venv()
    raw_dir = ROOT / "dist" / "wheel-raw"
    shutil.rmtree(raw_dir, ignore_errors=True)
    raw_dir.mkdir(parents=True)
    dist_info = f"{WHEEL_PACKAGE}-{version}.dist-info"
    files = [(f"{WHEEL_PACKAGE}/__init__.py", b'"""Nimbus\' native core (the _nimbus_core module) and its VDB reader."""\n'),
             (f"{WHEEL_PACKAGE}/{native.name}", native.read_bytes()),
             (f"{WHEEL_PACKAGE}/{reader.name}", reader.read_bytes()),
             (f"{dist_info}/METADATA", f"Metadata-Version: 2.1\nName: {WHEEL_PACKAGE}\nVersion: {version}\n"
              "Summary: Nimbus' native volume tracker core for its Blender extension\n".encode()),
             (f"{dist_info}/WHEEL", f"Wheel-Version: 1.0\nGenerator: nimbus-build\nRoot-Is-Purelib: false\n"
              f"Tag: {py}-{py}-linux_x86_64\n".encode())]
    record = _wheel_record(files) + [f"{dist_info}/RECORD,,"]
    files.append((f"{dist_info}/RECORD", ("\n".join(record) + "\n").encode()))
    raw = raw_dir / f"{WHEEL_PACKAGE}-{version}-{py}-{py}-linux_x86_64.whl"
    with zipfile.ZipFile(raw, "w") as zf:
        for name, data in files:
            info = zipfile.ZipInfo(name, date_time=(2025, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            mode = 0o755 if name.endswith(("nimbus_vdb_reader", ".so")) else 0o644
            info.external_attr = (mode | 0o100000) << 16
            zf.writestr(info, data)
    for old in existing:
        old.unlink()
    WHEEL_DIR.mkdir(parents=True, exist_ok=True)
    log("repairing the native wheel with auditwheel (bundling its libraries)")
    env = dict(os.environ, SOURCE_DATE_EPOCH="1735689600")  # (reproducible zip times)
    run([VENV_PY, "-m", "auditwheel", "repair", "--strip", "-w", WHEEL_DIR, raw], env=env, stdout=subprocess.DEVNULL)
    found = sorted(WHEEL_DIR.glob(f"{WHEEL_PACKAGE}-{version}-{py}-{py}-manylinux*.whl"))
    if len(found) != 1:
        sys.exit(f"[build] auditwheel left {len(found)} wheels in {WHEEL_DIR}")
    return found[0]


def package_manifest(wheel):
    """The manifest with the wheel listed (`wheels`, a top-level key: before the first table)."""
    text = MANIFEST.read_text()
    line = f'wheels = ["./wheels/{wheel.name}"]\n'
    at = text.find("\n[")
    return text[:at + 1] + line + text[at + 1:] if at >= 0 else text + line


def package_files():
    """(source path or bytes, name in the zip) of everything the installed extension needs:
    the manifest at the root (listing the native wheel), the package's Python files and data,
    and the native wheel under wheels/; no caches, dot-files, repository tools or the
    module as built here (it links this machine's libraries)."""
    wheel = build_wheel()
    native = native_module_path()
    files = [(package_manifest(wheel).encode(), "blender_manifest.toml"), (wheel, f"wheels/{wheel.name}")]
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if not path.is_file() or path.is_symlink():
            continue
        if any(part == "__pycache__" or part.startswith(".") for part in rel.parts):
            continue
        if path.suffix in (".pyc", ".pyo", ".o", ".zip") or rel.parts[0] in PACKAGE_DEV_ONLY:
            continue
        if path.suffix == ".so" or path.name == "nimbus_vdb_reader" or path == MANIFEST:  # (in the wheel)
            continue
        files.append((path, rel.as_posix()))
    return sorted(files, key=lambda f: f[1])


def blender_ext_cli():
    """Blender's own extension tool (`blender --command extension ...`), shipped in bpy."""
    found = sorted(VENV.glob("lib/python*/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    return found[-1] if found else None


def default_package_path():
    return DIST / f"{manifest_value('id')}-{manifest_value('version')}-{PACKAGE_PLATFORM}.zip"


def write_package(out=None):
    """Write the extension zip (deterministic: sorted names, fixed times) and check it
    with Blender's validator; returns its path. Needs the native module built."""
    out = Path(out if out else default_package_path()).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name("." + out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as zf:
        for src, name in package_files():
            info = zipfile.ZipInfo(name, date_time=(2025, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            data = src if isinstance(src, bytes) else src.read_bytes()
            executable = not isinstance(src, bytes) and os.access(src, os.X_OK) and src.suffix != ".whl"
            info.external_attr = ((0o755 if executable else 0o644) | 0o100000) << 16
            zf.writestr(info, data, compresslevel=9)
    cli = blender_ext_cli()
    if cli is None:
        tmp.unlink()
        sys.exit("[build] Blender's extension tool is missing from .venv (bpy); run `python3 build.py setup`")
    res = subprocess.run([VENV_PY, cli, "validate", tmp], capture_output=True, text=True)
    if res.returncode != 0:
        tmp.unlink()
        sys.exit("[build] Blender rejects the package:\n" + res.stdout + res.stderr)
    os.replace(tmp, out)
    return out


# ---------------------------------------------------------------- commands

def chosen_tests(rest):
    """Test files or node ids among pytest's arguments: they replace the default selection."""
    return any(Path(a.split("::")[0]).exists() for a in rest if not a.startswith("-"))


def test_workers():
    """pytest-xdist processes: TEST_WORKERS, at most the cores."""
    return max(1, min(TEST_WORKERS, os.cpu_count() or 1))


def venv_env():
    """The environment of .venv commands: the add-on's package importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ADDON), env.get("PYTHONPATH")]))
    return env


def test_suite(base, rest):
    """The whole suite: most tests in TEST_WORKERS processes (pytest-xdist, a file per worker at a
    time, so a module's fixtures are made once), then the tests marked `ray` in one process: each
    starts and stops local Ray clusters, and `ray stop` ends every cluster on the machine. A test
    spends much of its time in one thread (Blender's start, the export, Cycles' sync), so two
    processes on two cores finish the suite in about 0.7 of the time of one."""
    runs = [base + ["-n", str(test_workers()), "--dist", "loadfile", "-m", "not ray", "tests"] + rest,
            base + ["-m", "ray", "tests"] + rest]
    codes = []
    for args in runs:
        sys.stdout.flush()
        codes.append(subprocess.call([str(VENV_PY)] + [str(a) for a in args], cwd=ROOT, env=venv_env()))
    # (5: no test selected, e.g. by a -k that matches none of the ray tests.)
    if all(c in (0, 5) for c in codes) and any(c == 0 for c in codes):
        return 0
    return next((c for c in codes if c not in (0, 5)), 5)


def venv_exec(args, cwd=ROOT):
    """Replace this process with a .venv Python command (keeps exit codes and signals)."""
    sys.stdout.flush()
    os.chdir(cwd)
    os.execve(str(VENV_PY), [str(VENV_PY)] + [str(a) for a in args], venv_env())


def main(argv):
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "setup":
        setup()
        log("set-up complete")
        return 0
    if cmd == "render":
        setup()
        venv_exec(["-m", "nimbus.cli", "render"] + rest)
    if cmd == "test" and "--sanitize" in rest:
        test_sanitized([a for a in rest if a != "--sanitize"])
    if cmd == "fuzz":
        seconds = 60
        if rest[:1] == ["--seconds"] and len(rest) == 2 and rest[1].isdigit():
            seconds = int(rest[1])
        elif len(rest) == 1 and re.fullmatch(r"--seconds=\d+", rest[0]):
            seconds = int(rest[0].split("=")[1])
        elif rest:
            sys.exit("[build] usage: python3 build.py fuzz [--seconds N]")
        return fuzz(seconds)
    if cmd == "test":
        setup()
        base = ["-m", "pytest", "-q", "-p", "no:cacheprovider"]
        if chosen_tests(rest):
            venv_exec(base + rest)
        return test_suite(base, rest)
    if cmd == "farm":
        setup()
        venv_exec(["-m", "nimbus.farm"] + rest)
    if cmd == "bench":
        setup()
        venv_exec(["-m", "nimbus.bench"] + rest)
    if cmd == "package":
        out = None
        if rest[:1] == ["--out"] and len(rest) == 2:
            out = rest[1]
        elif len(rest) == 1 and rest[0].startswith("--out="):
            out = rest[0][len("--out="):]
        elif rest:
            sys.exit("[build] usage: python3 build.py package [--out PATH.zip]")
        setup()
        path = write_package(out)
        log(f"package written: {path}")
        print(path)
        return 0
    sys.exit(f"[build] unknown command '{cmd}' (setup, render, farm, test, fuzz, bench, package)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
