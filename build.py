#!/usr/bin/env python3
"""Nimbus build driver: set-up, native build, renders, tests, the extension package.

    python3 build.py setup      apt packages, .venv, native module, scenes (idempotent)
    python3 build.py render ... render a shipped scene or a .blend (see --help)
    python3 build.py test       run the test suite
    python3 build.py bench ...  speed/accuracy benchmark
    python3 build.py package [--out PATH]
                                set-up, then the Blender extension zip (Install from Disk);
                                default dist/nimbus-<version>-linux-x64.zip

Runs with any Python 3; the work happens in .venv (Python 3.11, as bpy needs).
"""
import hashlib
import os
import re
import shutil
import subprocess
import sys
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
PACKAGE_DEV_ONLY = ("cli.py", "bench.py")
PACKAGE_PLATFORM = "linux-x64"

# Debian packages whose headers OpenVDB's C++ headers include.
APT_PACKAGES = ["g++", "libopenvdb-dev", "libboost-dev", "libtbb-dev", "libblosc-dev", "libimath-dev"]
# Only `fuzz` (clang's libFuzzer and ASan runtimes) needs these; installed on demand.
FUZZ_APT_PACKAGES = ["clang", "libclang-rt-14-dev"]
PY_REQUIREMENTS = [
    "bpy==5.0.1",
    "numpy>=1.24,<2",
    "OpenEXR==3.5.3",
    "pybind11==3.1.0",
    "pytest==9.2.0",
    "matplotlib==3.11.2",
    "hypothesis==6.173.2",
]
CXXFLAGS = ["-std=c++17", "-O3", "-fPIC", "-Wall", "-Wno-deprecated-declarations",
            "-fno-math-errno", "-DNDEBUG", "-pthread"]
LIBS = ["-lopenvdb", "-ltbb", "-pthread"]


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


def build_native():
    py_inc, pb_inc, suffix = python_build_info()
    target = PACKAGE / ("_nimbus_core" + suffix)
    NATIVE_BUILD.mkdir(parents=True, exist_ok=True)
    headers = sorted(NATIVE_SRC.glob("*.h"))
    newest_header = max((h.stat().st_mtime for h in headers), default=0)
    flags_file = NATIVE_BUILD / "flags"
    flags = " ".join(CXXFLAGS + LIBS + [py_inc, pb_inc])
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

        def compile_one(job):
            src, obj = job
            return subprocess.run(["g++", *CXXFLAGS, "-I", py_inc, "-I", pb_inc, "-c", str(src), "-o", str(obj)],
                                  capture_output=True, text=True)

        with ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1)) as pool:
            for (src, _), res in zip(jobs, pool.map(compile_one, jobs)):
                if res.returncode != 0:
                    sys.stderr.write(res.stdout + res.stderr)
                    sys.exit(f"[build] compiling {src.name} failed")
    if jobs or not target.exists() or any(o.stat().st_mtime > target.stat().st_mtime for o in objects):
        log(f"linking {target.relative_to(ROOT)}")
        run(["g++", "-shared", "-o", target, *objects, *LIBS])
    flags_file.write_text(flags)
    return target


def build_scenes():
    run([VENV_PY, SCENES / "make_scenes.py", "--if-stale"])


def setup():
    ensure_apt()
    ensure_venv()
    build_native()
    build_scenes()


# ---------------------------------------------------------------- extension package

def manifest_value(key):
    """A top-level string value of the extension manifest (build.py runs on any Python 3,
    so no tomllib)."""
    m = re.search(rf'^{key}\s*=\s*"([^"]*)"', MANIFEST.read_text(), re.MULTILINE)
    if not m:
        sys.exit(f"[build] {MANIFEST.relative_to(ROOT)} has no {key}")
    return m.group(1)


def package_files():
    """(source path, name in the zip) of everything the installed extension needs: the
    manifest at the root, the package's Python files and data, and the native module
    built for this Python; no caches, dot-files or repository tools."""
    native = native_module_path()
    if not native.is_file():
        sys.exit(f"[build] {native.relative_to(ROOT)} is missing; run `python3 build.py setup`")
    files = []
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if not path.is_file() or path.is_symlink():
            continue
        if any(part == "__pycache__" or part.startswith(".") for part in rel.parts):
            continue
        if path.suffix in (".pyc", ".pyo", ".o", ".zip") or str(rel) in PACKAGE_DEV_ONLY:
            continue
        if path.suffix == ".so" and path != native:  # native modules built for other Pythons
            continue
        files.append((path, rel.as_posix()))
    return files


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
            info.external_attr = ((0o755 if os.access(src, os.X_OK) else 0o644) | 0o100000) << 16
            zf.writestr(info, src.read_bytes(), compresslevel=9)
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

def venv_exec(args, cwd=ROOT):
    """Replace this process with a .venv Python command (keeps exit codes and signals)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ADDON), env.get("PYTHONPATH")]))
    sys.stdout.flush()
    os.chdir(cwd)
    os.execve(str(VENV_PY), [str(VENV_PY)] + [str(a) for a in args], env)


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
    if cmd == "test":
        setup()
        # Chosen test files or node ids replace the default of the whole suite.
        chosen = any(Path(a.split("::")[0]).exists() for a in rest if not a.startswith("-"))
        venv_exec(["-m", "pytest", "-q", "-p", "no:cacheprovider"] + ([] if chosen else ["tests"]) + rest)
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
    sys.exit(f"[build] unknown command '{cmd}' (setup, render, test, bench, package)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
