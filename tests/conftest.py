"""Shared test helpers. Tests run under the project's .venv (python3 build.py test)."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ADDON = ROOT / "addon"
SCENES = ROOT / "blender_scenes" / "generated"
if str(ADDON) not in sys.path:
    sys.path.insert(0, str(ADDON))


def pytest_configure(config):
    config.addinivalue_line("markers", "ray: starts local Ray clusters; build.py runs these in one process, apart")


def run_python(code_or_args, timeout=300, check=True, cwd=ROOT):
    """Run Python (a code string, or argv after the interpreter) in a fresh
    process: bpy keeps global state, and a crash must fail a test, not the run."""
    args = ["-c", code_or_args] if isinstance(code_or_args, str) else list(code_or_args)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ADDON), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable] + args, capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n"
                             f"{proc.stderr[-4000:]}")
    return proc


# The start of a bpy test script: Nimbus registered, `result(...)` prints the RESULT line.
BPY_PRELUDE = textwrap.dedent("""
    import json, bpy
    import nimbus
    nimbus.register()
    from nimbus import engine as nimbus_engine
    def result(**kw):
        print("RESULT " + json.dumps(kw), flush=True)
""")


def bpy_script(body, prelude=""):
    """BPY_PRELUDE, then `prelude` and `body` (both dedented)."""
    return BPY_PRELUDE + textwrap.dedent(prelude) + textwrap.dedent(body)


def run_bpy_json(code, timeout=300):
    """Run a bpy script that ends by printing one line 'RESULT <json>'."""
    proc = run_python(code, timeout=timeout)
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise AssertionError(f"no RESULT line\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")


def render_cli(*args, timeout=900, check=True):
    return run_python(["-m", "nimbus.cli", "render", *map(str, args)], timeout=timeout, check=check)


def summary(proc):
    """Parse the CLI's summary line (the last line printed)."""
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("nimbus: "), last
    return dict(kv.split("=", 1) for kv in last[len("nimbus: "):].split())


def read_exr(path, alpha=False):
    """RGB (or with alpha=True RGBA) as float64, rows top-down."""
    import OpenEXR
    with OpenEXR.File(str(path)) as f:
        ch = f.parts[0].channels
        px = ch["RGBA"].pixels if "RGBA" in ch else ch["RGB"].pixels
        return np.array(px[..., :4] if alpha else px[..., :3], dtype=np.float64)


@pytest.fixture(scope="session")
def core():
    from nimbus import core as c
    return c
