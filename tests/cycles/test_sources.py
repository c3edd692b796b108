"""Volume sources Cycles reads through Blender, rendered by Nimbus to the same
image: a procedural volume (Mesh to Volume, no file) and a VDB sequence at a
frame other than its first.

Agreement is statistical: each engine renders twice with independent seeds, the
per-pixel variance of the two-seed mean is estimated from the pair's difference,
and every 16x16 block mean and the image mean (per channel) must agree within
4 standard errors of the difference (a 32x32 image, 2 x 512 spp per engine; a
few tenths of a percent of the signal here, so a bias of about 1 % fails)."""
import textwrap

import numpy as np
from conftest import read_exr, render_cli, run_python, summary

SPP = 512
BOUNCES = 4
SEEDS = (1, 2)

PRELUDE = textwrap.dedent("""
    import math, os, bpy
    import numpy as np
    import nimbus
    nimbus.register()
    from nimbus import core

    def principled(name, density, color=(0.8, 0.8, 0.8), anisotropy=0.2):
        mat = bpy.data.materials.new(name)
        tree = mat.node_tree
        tree.nodes.clear()
        out = tree.nodes.new("ShaderNodeOutputMaterial")
        pv = tree.nodes.new("ShaderNodeVolumePrincipled")
        tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
        pv.inputs["Density"].default_value = density
        pv.inputs["Color"].default_value = (*color, 1.0)
        pv.inputs["Anisotropy"].default_value = anisotropy
        return mat

    def camera_sun_sky(scene, distance=4.0, lens=60):
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        cam.location = (0.0, -distance, 0.0)
        cam.rotation_euler = (math.radians(90), 0.0, 0.0)
        cam.data.lens = lens
        scene.collection.objects.link(cam)
        scene.camera = cam
        sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
        sun.data.energy = 3.0
        sun.data.angle = math.radians(2.0)
        sun.rotation_euler = (0.6, 0.2, 0.8)
        scene.collection.objects.link(sun)
        world = bpy.data.worlds.new("Sky")
        bg = world.node_tree.nodes["Background"]
        bg.inputs["Color"].default_value = (0.3, 0.4, 0.6, 1.0)
        bg.inputs["Strength"].default_value = 0.15
        scene.world = world
        scene.render.resolution_x = scene.render.resolution_y = 32
        scene.render.resolution_percentage = 100
        scene.render.engine = "NIMBUS"
""")


def make_blend(tmp_path, body):
    blend = tmp_path / "scene.blend"
    run_python(PRELUDE + "bpy.ops.wm.read_factory_settings(use_empty=True)\nscene = bpy.context.scene\n"
               + textwrap.dedent(body) + f"\nbpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})\n")
    return blend


def render_pair(blend, engine, tmp_path, frames=None, spp=SPP, alpha=False):
    """Two renders with independent seeds: {frame: (mean image, per-pixel variance of the mean)}
    (RGBA with alpha=True)."""
    imgs = {}
    for seed in SEEDS:
        out = tmp_path / f"{engine}_{seed}.exr"
        args = [blend, "--engine", engine, "--spp", spp, "--max-bounces", BOUNCES, "--seed", seed,
                "--threads", 2, "--out", out]
        if frames:
            args += ["--frames", frames]
        s = summary(render_cli(*args))
        assert int(s["spp"]) == spp
        if frames:
            first, _, last = frames.partition("-")
            for f in range(int(first), int(last or first) + 1):
                imgs.setdefault(f, []).append(read_exr(out.with_name(f"{out.stem}_{f:04d}.exr"), alpha))
        else:
            imgs.setdefault(None, []).append(read_exr(out, alpha))
    return {f: ((a + b) / 2, (a - b) ** 2 / 4) for f, (a, b) in imgs.items()}


def block_sums(x, b):
    h, w = (x.shape[0] // b) * b, (x.shape[1] // b) * b
    return x[:h, :w].reshape(h // b, b, w // b, b, 3).sum(axis=(1, 3))


def z_scores(a, b, block=16):
    """[(difference, standard error, mean of b)] of the 16x16 block means and of the image
    mean, per channel."""
    (ma, va), (mb, vb) = a, b
    out = []
    for n, sums in ((block * block, lambda x: block_sums(x, block)),
                    (ma.shape[0] * ma.shape[1], lambda x: x.sum(axis=(0, 1)))):
        out.append(((sums(ma) - sums(mb)) / n, np.sqrt(sums(va) + sums(vb)) / n, sums(mb) / n))
    return out


def assert_agree(nimbus, cycles, what):
    mc = cycles[0]
    assert np.isfinite(nimbus[0]).all() and nimbus[0].shape == mc.shape
    # The scene is meant to test something: the volume fills a good part of the frame.
    assert (np.abs(mc - mc[0, 0]).max(axis=2) > 0.02).mean() > 0.2, what
    for diff, sigma, mean in z_scores(nimbus, cycles):
        # Tight enough to mean something: 4 sigma is at most 2 % of the signal.
        assert (4 * sigma <= 0.02 * mean).all(), (what, sigma, mean)
        bad = np.abs(diff) > 4 * sigma + 1e-5
        assert not bad.any(), f"{what}: differences {diff[bad]} exceed 4 sigma ({sigma[bad]}, means {mean[bad]})"


def test_procedural_mesh_to_volume_matches_cycles(tmp_path):
    # A rotated cube through a Mesh to Volume modifier (interior density 1) with a
    # Principled Volume of density 2: Nimbus renders it from a temporary VDB of the
    # evaluated grids, Cycles from the same grids in memory.
    blend = make_blend(tmp_path, """
        bpy.ops.mesh.primitive_cube_add(size=1.2, rotation=(0.3, 0.5, 0.7))
        src = bpy.context.object
        src.name = "Source"
        src.hide_render = True
        vol = bpy.data.volumes.new("Procedural")
        ob = bpy.data.objects.new("Procedural", vol)
        scene.collection.objects.link(ob)
        mod = ob.modifiers.new("MeshToVolume", "MESH_TO_VOLUME")
        mod.object = src
        mod.density = 1.0
        mod.resolution_mode = "VOXEL_SIZE"
        mod.voxel_size = 0.05
        vol.materials.append(principled("Smoke", 2.0))
        camera_sun_sky(scene)
    """)
    cycles = render_pair(blend, "cycles", tmp_path)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "Mesh to Volume")


def test_sequence_frame_matches_cycles(tmp_path):
    # A two-file VDB sequence whose second file differs (the blob moves and thins out);
    # both engines render scene frame 2, and Nimbus' frame 1 must differ beyond noise.
    blend = make_blend(tmp_path, f"""
        n = 24
        X, Y, Z = np.meshgrid(*[np.linspace(-1, 1, n)] * 3, indexing="ij")
        for frame, (cx, cz, r, d) in ((1, (-0.3, -0.2, 0.6, 1.0)), (2, (0.3, 0.2, 0.65, 0.7))):
            dens = d * np.clip((r - np.sqrt((X - cx) ** 2 + Y ** 2 + (Z - cz) ** 2)) * 6, 0, 1)
            m = np.eye(4)
            m[:3, :3] *= 0.05
            m[:3, 3] = -0.5 * (n - 1) * 0.05
            core.native.write_vdb(os.path.join({str(tmp_path)!r}, f"blob_{{frame:04d}}.vdb"),
                                  {{"density": dens.astype(np.float32)}}, m.tolist())
        vol = bpy.data.volumes.new("Blob")
        vol.filepath = os.path.join({str(tmp_path)!r}, "blob_0001.vdb")
        vol.is_sequence = True
        vol.frame_start = 1
        vol.frame_duration = 2
        vol.sequence_mode = "CLIP"
        ob = bpy.data.objects.new("Blob", vol)
        ob.scale = (2.0, 2.0, 2.0)
        scene.collection.objects.link(ob)
        vol.materials.append(principled("Smoke", 6.0, anisotropy=0.0))
        camera_sun_sky(scene)
        scene.frame_start, scene.frame_end = 1, 2
        scene.frame_set(1)
    """)
    cycles = render_pair(blend, "cycles", tmp_path, frames="2")[2]
    nimbus = render_pair(blend, "nimbus", tmp_path, frames="1-2")
    assert_agree(nimbus[2], cycles, "sequence frame 2")
    (diff, sigma, _), _ = z_scores(nimbus[1], nimbus[2])
    assert (np.abs(diff) > 10 * sigma + 1e-3).sum() >= 2, "frame 1 must render the other file"
