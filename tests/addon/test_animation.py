"""Animation: VDB sequences resolved per frame exactly as Blender does, `--frames`
on the command line, Blender's own animation render, and procedural volumes
(Mesh to Volume) exported through temporary VDBs that are removed afterwards.
Each Blender session runs in its own process."""
import json
import math
import re
import textwrap

import numpy as np
import pytest
import conftest
from conftest import SCENES, read_exr, render_cli, run_bpy_json, summary

PRELUDE = textwrap.dedent("""
    import os
    import numpy as np
    from nimbus import core
    def capture_exports():
        # Record what the engine exports per render: frame, volume files (and whether they
        # exist while the session loads them), camera position, messages.
        calls = []
        orig = nimbus_engine.export_scene
        def wrapper(depsgraph, settings):
            desc, messages = orig(depsgraph, settings)
            calls.append({"frame": depsgraph.scene.frame_current,
                          "volumes": [(v["name"], v["filepath"], os.path.isfile(v["filepath"]))
                                      for v in desc["volumes"]],
                          "camera": [row[3] for row in desc["camera"]["matrix"][:3]],
                          "messages": messages})
            return desc, messages
        nimbus_engine.export_scene = wrapper
        return calls
""")


def bpy_script(body):
    return conftest.bpy_script(body, PRELUDE)


def blender_sequence_frame(scene_frame, start, duration, offset, mode):
    """Blender's volume_sequence_frame (blenkernel/intern/volume.cc), written out
    independently: the file number of a sequence at a scene frame, None for Clip
    outside the range. C's % truncates towards zero."""
    def cmod(a, b):
        return int(math.fmod(a, b))
    frame = scene_frame - start + 1
    if mode == "CLIP":
        if frame < 1 or frame > duration:
            return None
    elif mode == "EXTEND":
        frame = min(max(frame, 1), duration)
    elif mode == "REPEAT":
        frame = cmod(frame, duration)
        frame += duration if frame < 0 else 0
        frame = frame or duration
    elif mode == "PING_PONG":
        period = 2 * duration - 2
        frame = cmod(frame, period)
        frame += period if frame < 0 else 0
        frame = frame or period
        if frame > duration:
            frame = 2 * duration - frame
    return frame + offset


def test_sequence_file_follows_the_frame_like_blender(tmp_path):
    """Three files s_0001..3; frame_start 2, duration 3; every mode with offsets 0 and 1
    over scene frames 0..9. Offset 1 reaches s_0004.vdb, which does not exist."""
    r = run_bpy_json(bpy_script(f"""
        from nimbus.export import export_scene
        from nimbus.engine import render_settings
        seq = {str(tmp_path)!r}
        for k in (1, 2, 3):
            m = np.eye(4) * 0.1
            m[3, 3] = 1
            core.native.write_vdb(os.path.join(seq, f"s_{{k:04d}}.vdb"),
                                  {{"density": np.full((4, 4, 4), k, np.float32)}}, m.tolist())
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        vol = bpy.data.volumes.new("Seq")
        vol.filepath = os.path.join(seq, "s_0001.vdb")
        ob = bpy.data.objects.new("Seq", vol)
        scene.collection.objects.link(ob)
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
        vol.is_sequence = True
        vol.frame_start = 2
        vol.frame_duration = 3
        rows = []
        for mode in ("CLIP", "EXTEND", "REPEAT", "PING_PONG"):
            for offset in (0, 1):
                vol.sequence_mode = mode
                vol.frame_offset = offset
                for frame in range(0, 10):
                    scene.frame_set(frame)
                    dg = bpy.context.evaluated_depsgraph_get()
                    desc, messages = export_scene(dg, render_settings(scene))
                    grids = ob.evaluated_get(dg).data.grids
                    rows.append(dict(mode=mode, offset=offset, frame=frame,
                                     files=[os.path.basename(v["filepath"]) for v in desc["volumes"]],
                                     blender=os.path.basename(grids.frame_filepath), messages=messages))
        result(rows=rows)
    """))
    assert len(r["rows"]) == 80
    for row in r["rows"]:
        want = blender_sequence_frame(row["frame"], 2, 3, row["offset"], row["mode"])
        errors = [m for sev, m in row["messages"] if sev == "ERROR"]
        warnings = [m for sev, m in row["messages"] if sev == "WARNING"]
        where = f"{row['mode']} offset {row['offset']} frame {row['frame']}: {row}"
        if want is None:  # Clip outside the range: Blender shows nothing, a warning, not an error
            assert row["files"] == [] and row["blender"] == "", where
            assert not errors and any("outside its VDB sequence" in w for w in warnings), where
        elif want > 3:  # the resolved file is missing: an error naming it
            assert row["files"] == [] and row["blender"] == "", where
            assert any(f"s_{want:04d}.vdb" in e and "not found" in e for e in errors), where
        else:
            assert row["files"] == [f"s_{want:04d}.vdb"] == [row["blender"]], where
            assert not errors, where


def test_cli_frames_writes_one_image_per_frame(tmp_path):
    # The acceptance check: `build.py render plume_sequence --frames 1-3` writes three images.
    stats = tmp_path / "s.json"
    proc = render_cli("plume_sequence", "--frames", "1-3", "--spp", "4", "--out", tmp_path / "a_##.exr",
                      "--stats", stats)
    s = summary(proc)
    files = [tmp_path / f"a_{k:02d}.exr" for k in (1, 2, 3)]
    assert all(f.is_file() and f.with_suffix(".png").is_file() for f in files)
    assert sorted(p.name for p in tmp_path.glob("*.exr")) == [f.name for f in files]
    lines = [re.match(r"frame (\d+): (.*)", line) for line in proc.stdout.splitlines()]
    lines = [m for m in lines if m]
    assert [int(m.group(1)) for m in lines] == [1, 2, 3]
    frames = [dict(kv.split("=", 1) for kv in m.group(2).split()) for m in lines]
    assert s["engine"] == "nimbus" and s["frames"] == "1-3" and int(s["spp"]) == 4
    assert int(s["lookups"]) == sum(int(f["lookups"]) for f in frames) > 0
    assert float(s["seconds"]) == pytest.approx(sum(float(f["seconds"]) for f in frames), abs=0.01)
    d = json.loads(stats.read_text())
    assert [f["frame"] for f in d["frames"]] == [1, 2, 3]
    assert [f["file"] for f in d["frames"]] == [str(f) for f in files]
    assert d["stats"]["lookups"] == int(s["lookups"])
    imgs = [read_exr(f) for f in files]
    assert all(i.shape == (36, 48, 3) and np.isfinite(i).all() for i in imgs)
    # The plume rises and the camera moves: every frame differs.
    for a, b in ((0, 1), (1, 2)):
        assert np.abs(imgs[a] - imgs[b]).mean() > 0.005

    # One frame, no '#' in --out: _0002 before the extension.
    proc = render_cli("plume_sequence", "--frames", "2", "--spp", "1", "--out", tmp_path / "single.exr")
    assert summary(proc)["frames"] == "2-2"
    assert (tmp_path / "single_0002.exr").is_file() and not (tmp_path / "single.exr").exists()


def test_clip_frame_outside_the_sequence_renders_no_volume(tmp_path):
    # plume_sequence plays frames 1-4 in Clip mode: frame 5 has no volume in Blender.
    proc = render_cli("plume_sequence", "--frames", "5", "--spp", "2", "--out", tmp_path / "c.exr")
    assert proc.returncode == 0
    assert "outside its VDB sequence" in proc.stdout
    assert "error" not in proc.stderr.lower()
    img = read_exr(tmp_path / "c_0005.exr")
    assert np.ptp(img, axis=(0, 1)).max() < 1e-6  # the sky only
    assert int(summary(proc)["lookups"]) == 0


def test_cli_rejects_bad_frames(tmp_path):
    for frames in ("3-1", "x", "1-2-3", "-4", "2000000"):
        proc = render_cli("plume_sequence", "--frames", frames, "--out", tmp_path / "b.exr", check=False)
        assert proc.returncode != 0, frames
        assert "--frames" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not list(tmp_path.glob("*.exr"))


def test_animation_operator_renders_each_frame(tmp_path):
    """bpy.ops.render.render(animation=True) with Nimbus, headless: the engine renders
    every frame with that frame's VDB and camera."""
    r = run_bpy_json(bpy_script(f"""
        bpy.ops.wm.open_mainfile(filepath={str(SCENES / 'plume_sequence.blend')!r})
        calls = capture_exports()
        lookups = []
        bpy.app.handlers.render_post.append(lambda *a: lookups.append(nimbus_engine.LAST_RENDER.get("lookups")))
        scene = bpy.context.scene
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 2
        scene.frame_start, scene.frame_end = 1, 3
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.filepath = {str(tmp_path / "anim_####.exr")!r}
        scene.render.use_file_extension = False
        bpy.ops.render.render(animation=True)
        result(calls=calls, lookups=lookups)
    """))
    calls = r["calls"]
    assert [c["frame"] for c in calls] == [1, 2, 3]
    for k, c in enumerate(calls, start=1):
        assert [(name, p.rsplit("/", 1)[-1]) for name, p, _ in c["volumes"]] == [("Cloud", f"plume_{k:04d}.vdb")]
        # The keyframed camera moves linearly from x = -0.3 (frame 1) to 0.3 (frame 4).
        assert c["camera"][0] == pytest.approx(-0.3 + 0.2 * (k - 1), abs=1e-5)
    assert len(r["lookups"]) == 3 and all(n > 0 for n in r["lookups"])
    imgs = [read_exr(tmp_path / f"anim_{k:04d}.exr") for k in (1, 2, 3)]
    assert np.abs(imgs[0] - imgs[2]).mean() > 0.005


def test_procedural_volumes_use_evaluated_grids_and_clean_up(tmp_path):
    """A Volume object with a Mesh to Volume modifier, a mesh whose geometry nodes make a
    volume (a VOLUME instance in the depsgraph), and a VDB volume with a modifier: all
    three render from temporary VDBs of their evaluated grids, removed after the render."""
    out = tmp_path / "p.exr"
    r = run_bpy_json(bpy_script(f"""
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(-1.2, 0, 0))
        src = bpy.context.object
        src.name = "Source"
        src.hide_render = True
        vol = bpy.data.volumes.new("FromMesh")
        ob = bpy.data.objects.new("FromMesh", vol)
        scene.collection.objects.link(ob)
        mod = ob.modifiers.new("MeshToVolume", "MESH_TO_VOLUME")
        mod.object = src
        mod.resolution_mode = "VOXEL_SIZE"
        mod.voxel_size = 0.05
        # geometry nodes: Mesh to Volume on a mesh object's own cube
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.0, 0, 0))
        gn = bpy.context.object
        gn.name = "NodesVolume"
        ng = bpy.data.node_groups.new("MakeVolume", "GeometryNodeTree")
        ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
        ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        gi, go = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
        m2v = ng.nodes.new("GeometryNodeMeshToVolume")
        m2v.inputs["Voxel Size"].default_value = 0.05
        ng.links.new(gi.outputs[0], m2v.inputs["Mesh"])
        ng.links.new(m2v.outputs[0], go.inputs[0])
        gn.modifiers.new("Nodes", "NODES").node_group = ng
        # a VDB volume whose modifier changes it
        vdb = bpy.data.volumes.new("Displaced")
        vdb.filepath = {str(SCENES / 'small_cloud.vdb')!r}
        dob = bpy.data.objects.new("Displaced", vdb)
        dob.location = (1.3, 0, 0)
        dob.scale = (0.5, 0.5, 0.5)
        scene.collection.objects.link(dob)
        dob.modifiers.new("Displace", "VOLUME_DISPLACE").strength = 0.0
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        cam.location = (0, -6, 0)
        cam.rotation_euler = (1.5708, 0, 0)
        scene.collection.objects.link(cam)
        scene.camera = cam
        sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
        scene.collection.objects.link(sun)
        scene.render.resolution_x, scene.render.resolution_y = 48, 24
        calls = capture_exports()
        scene.render.engine = "NIMBUS"
        scene.nimbus.samples = 4
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.filepath = {str(out)!r}
        bpy.ops.render.render(write_still=True)
        c = calls[0]
        left = [p for _, p, _ in c["volumes"] if os.path.exists(p)]
        # The viewport's exports (another depsgraph mode) keep one stable file per volume.
        from nimbus.export import export_scene
        from nimbus.export.volumes import remove_temp_vdbs
        view = [sorted(v["filepath"] for v in export_scene(bpy.context.evaluated_depsgraph_get(), {{}})[0]["volumes"])
                for _ in range(2)]
        view_existed = all(os.path.exists(p) for p in view[0])
        remove_temp_vdbs()
        result(volumes=c["volumes"], messages=c["messages"], left=left, view=view, view_existed=view_existed,
               view_left=[p for p in view[0] if os.path.exists(p)])
    """))
    vols = {name: (path, existed) for name, path, existed in r["volumes"]}
    assert sorted(vols) == ["Displaced", "FromMesh", "NodesVolume"], r
    for name, (path, existed) in vols.items():
        assert existed and path.endswith(".vdb") and "nimbus_" in path, (name, path)
    assert len({p for p, _ in vols.values()}) == 3
    assert not [m for sev, m in r["messages"] if sev == "ERROR"], r
    assert r["left"] == [], "temporary VDBs are removed after the render"
    assert r["view"][0] == r["view"][1] and len(set(r["view"][0])) == 3 and r["view_existed"], r
    assert not set(r["view"][0]) & {p for p, _ in vols.values()}
    assert r["view_left"] == []
    img = read_exr(out)
    # Three separate volumes in a row: each third of the image differs from the black world.
    for third in np.array_split(img, 3, axis=1):
        assert third.max() > 0.02


def test_frames_share_what_stays_and_free_what_goes(tmp_path):
    """Issue 12, item 2: over an animation, a static VDB is read once (the engine holds the last
    frame's scene until the job ends); a VDB sequence reads one grid per frame and holds at most
    two frames' grids (the previous one is freed once the next is built); both are freed when
    the job completes. Counts from the core's grid cache, in Blender's animation render and in
    the command line's --frames loop."""
    r = run_bpy_json(bpy_script(f"""
        def animate(blend, frames, mode=None):
            bpy.ops.wm.open_mainfile(filepath=blend)
            scene = bpy.context.scene
            scene.render.engine = "NIMBUS"
            scene.nimbus.samples = 1
            scene.render.resolution_x, scene.render.resolution_y = 16, 12
            if mode:
                for v in bpy.data.volumes:
                    v.sequence_mode = mode
            scene.frame_start, scene.frame_end = 1, frames
            scene.render.image_settings.file_format = "OPEN_EXR"
            scene.render.filepath = {str(tmp_path / "f_####.exr")!r}
            alive = []
            post = lambda *a: alive.append(core.native.grid_cache()["grids"])
            bpy.app.handlers.render_post.append(post)
            loads = core.native.grid_cache()["loads"]
            bpy.ops.render.render(animation=True)
            bpy.app.handlers.render_post.remove(post)
            return {{"loads": core.native.grid_cache()["loads"] - loads, "alive": alive,
                     "after": core.native.grid_cache()["grids"]}}
        static = animate({str(SCENES / 'grey_small.blend')!r}, 10)
        sequence = animate({str(SCENES / 'plume_sequence.blend')!r}, 20, "REPEAT")
        result(static=static, sequence=sequence)
    """))
    s, q = r["static"], r["sequence"]
    assert s["loads"] == 1 and s["alive"] == [1] * 10 and s["after"] == 0, s
    # plume_0001..0004 repeated: no frame finds its grid held (only the previous frame's is).
    assert q["loads"] == 20 and max(q["alive"]) <= 2 and q["after"] == 0, q
    # The command line renders one job per frame: it holds the scene across them.
    stats = tmp_path / "s.json"
    render_cli("grey_small", "--frames", "1-4", "--spp", "1", "--out", tmp_path / "c_##.exr", "--stats", stats)
    assert [f["grid_loads"] for f in json.loads(stats.read_text())["frames"]] == [1, 0, 0, 0]
