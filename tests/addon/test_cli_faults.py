"""Faults on the command line (issue 9): Ctrl-C, over-large resolutions, flag ranges and
messages, bad --out paths. Each render runs in its own Blender process."""
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time

import numpy as np
from conftest import ADDON, ROOT, SCENES, bpy_script, read_exr, render_cli, run_python

# Address-space cap for renders that, before the fixes, allocated full-frame images: a regression
# then fails with MemoryError instead of filling the shared machine's memory.
MEMORY_CAP = 8 << 30


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ADDON), os.environ.get("PYTHONPATH", "")]))


def _cap_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))


def cli_capped(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "nimbus.cli", "render", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=_env(), preexec_fn=_cap_memory)


def test_ctrl_c_cancels_the_render_and_keeps_the_image(tmp_path):
    out = tmp_path / "int.exr"
    proc = subprocess.Popen([sys.executable, "-m", "nimbus.cli", "render", "grey_small", "--spp", "1000000",
                             "--threads", "2", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
    lines, started = [], threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "shadow rays:" in line:  # printed just before the session starts sampling
                started.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert started.wait(120), "".join(lines)
        time.sleep(0.5)  # well inside the render: a million samples per pixel take hours
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=120)  # a guard against a hang only
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(10)
    stderr = proc.stderr.read()
    stdout = "".join(lines)
    assert rc not in (139, -signal.SIGSEGV), (rc, stdout, stderr)
    assert rc == 130, (rc, stdout, stderr)
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    assert stdout.strip().splitlines()[-1].startswith("nimbus: engine=nimbus"), stdout  # the summary still ends it
    img = read_exr(out)
    assert img.shape == (36, 48, 3) and np.isfinite(img).all()


def test_resolution_beyond_the_core_limit_is_refused_before_blender_starts(tmp_path):
    for res, words in (("20001x20000", ("20001x20000", "400,000,000")), ("65536x65536", ("65536x65536",))):
        proc = cli_capped("grey_small", "--res", res, "--out", tmp_path / "r.exr")
        text = proc.stdout + proc.stderr
        assert proc.returncode == 2, (proc.returncode, text)  # argparse's usage error
        assert all(w in proc.stderr for w in words) and "--res" in proc.stderr, proc.stderr
        assert "Read blend" not in text and "Traceback" not in text, text
    assert not (tmp_path / "r.exr").exists()


def test_each_flag_names_itself_and_its_range(tmp_path):
    cases = {
        ("--majorant-scale", "0"): ("between 0.01 and 100",),
        ("--majorant-scale", "0.001"): ("between 0.01 and 100",),  # was run at 0.01 without a word
        ("--majorant-scale", "nan"): ("between 0.01 and 100",),
        ("--step", "0"): ("between 0.01 and 1000 voxels",),
        ("--octree-visit-cost", "1e9"): ("between 0.01 and 1000 lookups",),
        ("--max-bounces", "100001"): ("between 0 and 100000",),  # was clamped by the property
        ("--spp", "16777217"): ("between 1 and 16777216",),
        ("--threads", "5000"): ("between 0 and 1024",),
        ("--seed", "4294967296"): ("between 0 and 2147483647",),
        ("--time-limit", "0"): ("more than 0 and at most 604800 seconds",),
    }
    for (flag, value), words in cases.items():
        proc = render_cli("grey_small", flag, value, "--out", tmp_path / "f.exr", check=False)
        assert proc.returncode != 0, (flag, value)
        assert f"argument {flag}:" in proc.stderr and all(w in proc.stderr for w in words), proc.stderr
        assert "Traceback" not in proc.stderr and "positive number of seconds" not in proc.stderr, proc.stderr


def test_tiny_resolutions_render_exactly_and_no_engine_error_line(tmp_path):
    """Blender's sides are at least 4 pixels (it clamped 1x1 to 4x4); the CLI renders what was asked.
    The add-on registers before the file opens, so Blender never reports the engine missing."""
    for w, h in ((1, 1), (3, 2), (5, 4)):
        out = tmp_path / f"t{w}x{h}.exr"
        proc = render_cli("grey_small", "--spp", "1", "--res", f"{w}x{h}", "--majorant-scale", "0.01",
                          "--out", out)
        text = proc.stdout + proc.stderr
        assert "not available" not in text, text
        assert read_exr(out).shape == (h, w, 3)


def test_out_that_cannot_be_a_file_gives_a_message_not_a_traceback(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for out, words in ((tmp_path, ("is a directory",)), (blocker / "x.exr", ("cannot create the folder",))):
        proc = render_cli("grey_small", "--spp", "1", "--out", out, check=False)
        assert proc.returncode != 0
        assert "Traceback" not in proc.stderr and all(w in proc.stderr for w in words), proc.stderr
        assert str(out) in proc.stderr


def test_a_volume_error_is_printed_once(tmp_path):
    """A truncated VDB: the message appeared once from the engine and twice more from the CLI."""
    data = (SCENES / "cloud.vdb").read_bytes()
    vdb = tmp_path / "truncated.vdb"
    vdb.write_bytes(data[:len(data) // 2])
    blend = tmp_path / "t.blend"
    run_python(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
        bpy.data.volumes["Cloud"].filepath = {str(vdb)!r}
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """))
    proc = render_cli(blend, "--spp", "1", "--out", tmp_path / "t.exr", check=False)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text
    assert text.count("truncated.vdb") == 1, text


def test_a_smoke_domain_without_its_cache_is_named(tmp_path):
    """A Mantaflow gas domain (Quick Smoke's cube with its Principled Volume) whose cache has
    no files for the frame: an error names the domain and the missing file, the domain is
    left out (filling the cube would be a silently wrong image), and the frame still
    renders. The UNI cache format, which Nimbus does not read, is named too."""
    cache = tmp_path / "smoke_cache"
    # (Replay mode: Blender itself writes the frame's config when it tries to bake; not its data.)
    for fmt, expect in (("OPENVDB", f"its fluid cache has no frame 1: {cache}"),
                        ("UNI", "its cache is in the UNI format")):
        blend = tmp_path / f"smoke_{fmt}.blend"
        run_python(bpy_script(f"""
            import os
            bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'grey_small.blend')!r})
            bpy.ops.mesh.primitive_cube_add(size=1.0)
            dom = bpy.context.object
            dom.name = "Smoke Domain"
            m = dom.modifiers.new("Fluid", "FLUID")
            m.fluid_type = "DOMAIN"
            m.domain_settings.domain_type = "GAS"
            m.domain_settings.cache_directory = {str(cache)!r}
            m.domain_settings.cache_data_format = {fmt!r}
            dom.data.materials.append(bpy.data.volumes["Cloud"].materials[0])
            bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
            os._exit(0)  # (this bpy's Mantaflow aborts when it is torn down)
        """))
        out = tmp_path / f"s_{fmt}.exr"
        proc = render_cli(blend, "--spp", "1", "--out", out, check=False)
        text = proc.stdout + proc.stderr
        assert proc.returncode == 1, text
        assert "smoke domain 'Smoke Domain'" in proc.stderr and expect in proc.stderr, text
        assert read_exr(out).shape[2] == 3  # the cloud still renders


def test_a_smoke_cache_without_colour_grids_reads_the_domain_colour(tmp_path):
    """A cache without colour grids (one smoke colour): Cycles' colour attribute is the domain's
    active colour everywhere; the export gives the core a constant colour lattice over the
    grid, and the scene builds."""
    cache = tmp_path / "cache"
    code = bpy_script(f"""
        import gzip, json, os, struct, sys
        import numpy as np
        from nimbus import core
        from nimbus.export import export_scene
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.mesh.primitive_cube_add(size=2.0)
        ob = bpy.context.object
        m = ob.modifiers.new("Fluid", "FLUID")
        m.fluid_type = "DOMAIN"
        d = m.domain_settings
        d.domain_type = "GAS"
        d.resolution_max = 8
        d.cache_directory = {str(cache)!r}
        d.cache_type = "MODULAR"  # (reads the cache; Replay would try to bake frame 1)
        mat = bpy.data.materials.new("Smoke")
        pv = mat.node_tree.nodes.new("ShaderNodeVolumePrincipled")
        out = mat.node_tree.nodes["Material Output"]
        mat.node_tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
        mat.node_tree.nodes.remove(mat.node_tree.nodes["Principled BSDF"])
        pv.inputs["Color Attribute"].default_value = "color"
        ob.data.materials.append(mat)
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        cam.location = (0, -6, 0)
        cam.rotation_euler = (1.5708, 0, 0)
        bpy.context.scene.collection.objects.link(cam)
        bpy.context.scene.camera = cam
        # The cache, after the settings (Blender deletes a domain's cache when they change).
        os.makedirs({str(cache / "data")!r}), os.makedirs({str(cache / "config")!r})
        dens = np.zeros((8, 8, 8), np.float32)
        dens[2:6, 2:6, 2:6] = 1.0
        core.native.write_vdb({str(cache / "data" / "fluid_data_0001.vdb")!r}, {{"density": dens}}, np.eye(4))
        raw = struct.pack("<i3iff3f3f3f3i3f16f3i3i3i3fi4s", 0, 8, 8, 8, 0.125, 0.1, *[-1.0] * 3, *[1.0] * 3,
                          *[-1.0] * 3, 0, 0, 0, 0.0, 0.0, 0.0, *np.eye(4).ravel().tolist(), 8, 8, 8, 0, 0, 0,
                          8, 8, 8, 0.2, 0.5, 0.9, 0, b"C01\\0")
        open({str(cache / "config" / "config_0001.uni")!r}, "wb").write(gzip.compress(raw))
        desc, msgs = export_scene(bpy.context.evaluated_depsgraph_get(), {{"spp": 1}})
        if not desc["volumes"]:
            print("RESULT", json.dumps({{"msgs": msgs}}))
            sys.stdout.flush()
            os._exit(0)
        vol = desc["volumes"][0]
        col = vol["grids"]["color"]
        core.native.SceneLoader(desc).scene()  # (raises if the core refuses it)
        print("RESULT", json.dumps({{"msgs": msgs, "colour": np.asarray(col["array"]).tolist(),
                                    "to_world": col["index_to_world"], "density_to_world": vol["index_to_world"],
                                    "index_min": vol["index_min"]}}))
        sys.stdout.flush()
        os._exit(0)  # (this bpy's Mantaflow aborts when it is torn down)
    """)
    proc = run_python(code, check=False)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line, proc.stdout[-2000:] + proc.stderr[-3000:]
    r = json.loads(line[7:])
    assert not [m for sev, m in r["msgs"] if sev == "ERROR"] and "colour" in r, r["msgs"]
    assert np.allclose(r["colour"], np.broadcast_to([0.2, 0.5, 0.9], (2, 2, 2, 3))), r["colour"]
    # The lattice's corners are the first and the last voxel of the 8^3 grid over [-1, 1]^3
    # (Cycles' placement: voxel i at -1 + 2 i / 8 + 1 / 8).
    to_world = np.array(r["to_world"])
    assert np.allclose(to_world @ [0, 0, 0, 1], [-0.875, -0.875, -0.875, 1])
    assert np.allclose(to_world @ [1, 1, 1, 1], [0.875, 0.875, 0.875, 1])
    dens = np.array(r["density_to_world"])
    assert r["index_min"] == [2, 2, 2] and np.allclose(dens @ [2, 2, 2, 1], [-0.375, -0.375, -0.375, 1])


def test_a_bad_smoke_cache_config_is_named(tmp_path):
    """The smoke reader's config parser: a file that is not gzip, one of the wrong size, and
    one whose resolution is not a grid's each raise a message; a good one gives its fields."""
    import gzip
    import struct
    fmt = "<i3iff3f3f3f3i3f16f3i3i3i3fi4s"
    good = struct.pack(fmt, 0, 8, 6, 4, 0.125, 0.1, *[-1.0] * 3, *[1.0] * 3, *[-1.0] * 3, 0, 0, 0, 0, 0, 0,
                       *[0.0] * 16, 8, 6, 4, 0, 0, 0, 8, 6, 4, 0.7, 0.7, 0.7, 0, b"C01\0")
    bad_res = struct.pack(fmt, 0, 0, 6, 4, *[0.0] * 11, 0, 0, 0, *[0.0] * 19, 8, 6, 4, 0, 0, 0, 8, 6, 4,
                          0.0, 0.0, 0.0, 0, b"C01\0")
    files = {"good": gzip.compress(good), "plain": good, "short": gzip.compress(good[:100]),
             "res": gzip.compress(bad_res)}
    for name, data in files.items():
        (tmp_path / f"{name}.uni").write_bytes(data)
    out = run_python(bpy_script(f"""
        import json, os
        from nimbus.export import smoke
        got = {{}}
        for name in {sorted(files)!r}:
            try:
                c = smoke._read_config(os.path.join({str(tmp_path)!r}, name + ".uni"))
                got[name] = [c["res"], c["p1"], c["base_res"]]
            except Exception as e:
                got[name] = type(e).__name__ + ": " + str(e)
        print("RESULT", json.dumps(got))
    """)).stdout
    got = json.loads(next(ln for ln in out.splitlines() if ln.startswith("RESULT "))[7:])
    assert got["good"] == [[8, 6, 4], [1.0, 1.0, 1.0], [8, 6, 4]], got
    assert "Not a gzipped file" in got["plain"] or "BadGzipFile" in got["plain"], got
    assert "bytes, not the 204 of a Mantaflow cache configuration" in got["short"], got
    assert "is not a grid's" in got["res"], got


def test_every_render_flag_states_its_default():
    """Issue 14, item 3: `build.py render --help` gives every flag's default."""
    from nimbus import cli
    p = cli.build_parser()
    missing = [a.option_strings or a.dest for a in p._actions
               if a.dest != "help" and "default" not in (a.help or "")]
    assert not missing, missing
