"""The extension zip of `python3 build.py package`, installed the way a Blender user
installs it (Install from Disk) into an empty Blender user folder, then rendering."""
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
from conftest import ADDON, ROOT, SCENES, read_exr

_spec = importlib.util.spec_from_file_location("nimbus_build", ROOT / "build.py")
build = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build)  # only defines functions; nothing is built or set up


def test_package_contents(tmp_path):
    path = build.write_package(tmp_path / "a.zip")  # zips and validates; no set-up, no native build
    assert path == (tmp_path / "a.zip").resolve()
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        manifest = zf.read("blender_manifest.toml").decode()
    assert names == sorted(names) and len(set(names)) == len(names)
    wheel = build.build_wheel()
    for want in ("blender_manifest.toml", "__init__.py", "engine.py", "core.py", "properties.py", "ui.py",
                 "export/__init__.py", "export/volumes.py", f"wheels/{wheel.name}"):
        assert want in names, want
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".o"))]
    # The native code ships only inside the wheel (with its libraries), never built for this machine's.
    assert not [n for n in names if n.endswith(".so") or n.endswith("nimbus_vdb_reader")]
    assert "cli.py" not in names and "bench.py" not in names and not [n for n in names if n.startswith("farm/")]
    source = (ROOT / "addon" / "nimbus" / "blender_manifest.toml").read_text()
    assert f'wheels = ["./wheels/{wheel.name}"]' in manifest
    assert manifest.replace(f'wheels = ["./wheels/{wheel.name}"]\n', "") == source
    assert "manylinux" in wheel.name  # auditwheel found a manylinux tag: only allow-listed libraries outside it
    # Deterministic: the same files give the same bytes.
    again = build.write_package(tmp_path / "b.zip")
    assert again.read_bytes() == path.read_bytes()
    # The default name carries the manifest's version and the platform.
    version = build.manifest_value("version")
    assert version and f'version = "{version}"' in manifest
    assert build.default_package_path() == ROOT / "dist" / f"nimbus-{version}-linux-x64.zip"


INSTALL_AND_RENDER = textwrap.dedent("""
    import json, os, sys
    ADDON, USER, ZIP, BLEND, OUT = {args!r}

    def inside(path, folder):
        return os.path.realpath(path).startswith(os.path.realpath(folder) + os.sep)

    # The venv's nimbus-addon.pth puts the source tree on sys.path: take it off, and
    # prove that `nimbus` cannot be imported from anywhere but the installed copy.
    sys.path[:] = [p for p in sys.path if os.path.realpath(p or os.getcwd()) != os.path.realpath(ADDON)]
    import importlib.util
    source_importable = importlib.util.find_spec("nimbus") is not None

    import bpy, addon_utils
    prefs = bpy.context.preferences
    r = dict(source_importable=source_importable,
             online=prefs.system.use_online_access,
             extensions_dir=bpy.utils.user_resource("EXTENSIONS"),
             addons_before=sorted(a.module for a in prefs.addons))
    status = bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default",
                                                      enable_on_install=True, overwrite=True)
    r["install"] = sorted(status)
    module = "bl_ext.user_default.nimbus"
    pkg = sys.modules.get(module)
    native = sys.modules.get("nimbus_core._nimbus_core")  # from the wheel the manifest lists
    r.update(enabled=module in prefs.addons,
             module_file=getattr(pkg, "__file__", None),
             native_file=getattr(native, "__file__", None),
             source_loaded=sorted(m for m, v in sys.modules.items()
                                  if (m == "nimbus" or m.startswith("nimbus."))
                                  or inside(getattr(v, "__file__", None) or "/", ADDON)))

    def engines():
        return [getattr(c, "bl_idname", None) for c in bpy.types.RenderEngine.__subclasses__()]
    r["engines_installed"] = engines()

    bpy.ops.wm.open_mainfile(filepath=BLEND)  # re-applies the add-ons of the preferences
    r["engines_after_open"] = engines()
    r["enabled_after_open"] = module in prefs.addons
    scene = bpy.context.scene
    scene.render.engine = "NIMBUS"
    scene.nimbus.samples = 4
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.use_file_extension = False
    scene.render.filepath = OUT
    r["raised"] = None
    try:
        bpy.ops.render.render(write_still=True)
    except RuntimeError as e:  # an ERROR report makes the operator raise
        r["raised"] = str(e)
    r["engine"] = scene.render.engine
    r["size"] = [scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage]
    print("RESULT " + json.dumps(r), flush=True)
""")


# PEP 600's libraries a manylinux wheel may take from the system.
MANYLINUX_ALLOWED = {"libgcc_s.so.1", "libstdc++.so.6", "libm.so.6", "libdl.so.2", "librt.so.1", "libc.so.6",
                     "libnsl.so.1", "libutil.so.1", "libpthread.so.0", "libresolv.so.2", "libX11.so.6",
                     "libXext.so.6", "libXrender.so.1", "libICE.so.6", "libSM.so.6", "libGL.so.1",
                     "libgobject-2.0.so.0", "libgthread-2.0.so.0", "libglib-2.0.so.0", "libz.so.1", "libexpat.so.1",
                     "ld-linux-x86-64.so.2"}


def test_install_from_disk_into_empty_user_folder_and_render(tmp_path):
    zip_path = build.write_package(tmp_path / "nimbus.zip")
    user = tmp_path / "blender_user"
    user.mkdir()
    out = tmp_path / "render.exr"
    code = INSTALL_AND_RENDER.format(args=(str(ADDON), str(user), str(zip_path),
                                           str(SCENES / "grey_small.blend"), str(out)))
    env = {k: v for k, v in os.environ.items()
           if k not in ("BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS",
                        "BLENDER_USER_DATAFILES", "BLENDER_SYSTEM_SCRIPTS", "BLENDER_SYSTEM_EXTENSIONS")}
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in env.get("PYTHONPATH", "").split(os.pathsep)
        if p and os.path.realpath(p) != os.path.realpath(ADDON))
    env["BLENDER_USER_RESOURCES"] = str(user)
    env.pop("LD_LIBRARY_PATH", None)  # the extension must find its libraries by itself
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180,
                          cwd=tmp_path, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, (f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}\n"
                                            f"--- stderr\n{proc.stderr[-4000:]}")
    r = json.loads(lines[-1][len("RESULT "):])

    # An empty user folder, offline, and no way to import the source tree.
    assert r["source_importable"] is False
    assert r["online"] is False
    assert os.path.realpath(r["extensions_dir"]).startswith(os.path.realpath(user) + os.sep)
    assert not [m for m in r["addons_before"] if "nimbus" in m]
    # Installed and enabled from the zip; the running code is the installed copy.
    assert r["install"] == ["FINISHED"]
    assert r["enabled"] and r["enabled_after_open"]
    installed = user / "extensions" / "user_default" / "nimbus"
    assert (installed / "blender_manifest.toml").is_file()
    assert r["module_file"] == str(installed / "__init__.py")
    native = Path(r["native_file"])
    assert native.name == build.native_module_path().name and native.parent.name == "nimbus_core"
    assert os.path.realpath(native).startswith(os.path.realpath(user) + os.sep)  # in the user folder
    assert r["source_loaded"] == []
    # Every library the module and its reader load is the extension's own or on the manylinux
    # allow-list, found with LD_LIBRARY_PATH empty (as the render below ran).
    for elf in (native, native.with_name("nimbus_vdb_reader")):
        ldd = subprocess.run(["ldd", str(elf)], capture_output=True, text=True, env={"PATH": os.environ["PATH"]})
        assert ldd.returncode == 0 and "not found" not in ldd.stdout, ldd.stdout
        for line in ldd.stdout.splitlines():
            name, _, where = line.strip().partition(" => ")
            path = where.split(" (")[0]
            if not path or name.startswith(("linux-vdso", "/lib64/ld-linux")):
                continue
            inside = os.path.realpath(path).startswith(os.path.realpath(user) + os.sep)
            assert inside or name in MANYLINUX_ALLOWED, (elf.name, line)
    assert "NIMBUS" in r["engines_installed"] and "NIMBUS" in r["engines_after_open"]
    # It renders.
    assert r["raised"] is None, r["raised"]
    assert r["engine"] == "NIMBUS"
    img = read_exr(out)
    w, h, pct = r["size"]
    assert img.shape == (h * pct // 100, w * pct // 100, 3)
    assert np.isfinite(img).all()
    assert img.mean() > 1e-3 and img.max() > 1e-2
