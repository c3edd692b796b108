"""Builds the shipped scenes: procedural VDB clouds (written with Nimbus' own
OpenVDB writer) and the .blend files that use them, in blender_scenes/generated/.

    .venv/bin/python blender_scenes/make_scenes.py [--if-stale]

Scenes:
  cloud            the default scene: a cumulus cloud under a sun and a blue sky
  grey_small       a small grey cloud (Cycles comparison tests), shifted perspective camera
  chromatic_small  the same cloud with non-grey Color and Absorption Color, orthographic camera
  chromatic_cloud  the default cloud with a chromatic material (benchmark)
  fog              sparse fog around a dense core (benchmark)
  fog_box          a mesh-derived fog: constant density inside a rounded box, as Mesh to Volume
                   makes it (a two-voxel falloff at the surface; the interior stored as tiles)
  fog_cube         the fog most Blender users make: a cube mesh with a Principled Volume (a mesh
                   domain, no VDB), lit as fog_box (benchmark)
  noise_cloud      a procedural cloud: Noise Texture -> Color Ramp -> Density in that cube (benchmark)
  cloud_hdri       a dense, bright, forward-scattering cloud lit by an HDRI, 64 bounces (benchmark)
  fog_lamp         a point light inside a thin fog, no sun (benchmark: Cycles' equiangular case)
  fire             an emissive plume: smoke whose blackbody emission comes from a temperature grid
                   (benchmark)
  plume_sequence   animation: a rising plume as a 4-frame VDB sequence (plume_0001.vdb ...) and a
                   keyframed camera, frames 1-4 (try `--frames 1-4`)
"""
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "generated"
sys.path.insert(0, str(HERE.parent / "addon"))
VERSION = "16"  # bump when the scenes change


# ---------------------------------------------------------------- procedural density

def _upsample(lattice, shape, x_range=None):
    """Trilinear upsampling of a coarse lattice to `shape` (separable); with x_range=(a, b),
    only the planes a..b-1 of the first axis (exactly those of the full result)."""
    out = lattice
    for axis, n in enumerate(shape):
        m = out.shape[axis]
        x = np.linspace(0, m - 1, n)
        if axis == 0 and x_range is not None:
            x = x[x_range[0]:x_range[1]]
        i0 = np.clip(np.floor(x).astype(int), 0, m - 2)
        f = (x - i0).reshape([-1 if a == axis else 1 for a in range(3)])
        out = np.take(out, i0, axis=axis) * (1 - f) + np.take(out, i0 + 1, axis=axis) * f
    return out


def _slab_shape(shape, x_range):
    return shape if x_range is None else (x_range[1] - x_range[0],) + tuple(shape[1:])


def fbm(shape, rng, base_cells=4, octaves=4, x_range=None):
    total = np.zeros(_slab_shape(shape, x_range))
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2 ** o
        lattice = rng.random([cells + 2] * 3)
        total += amp * _upsample(lattice, shape, x_range)
        norm += amp
        amp *= 0.5
    return total / norm


def cumulus(shape, seed, blobs, x_range=None):
    """Union of soft ellipsoids (flat-bottomed) eroded by fractal noise; zero at the borders.
    x_range=(a, b): only the planes a..b-1 along x, equal to that slab of the whole cloud
    (blender_scenes/make_production_cloud.py builds a large cloud slab by slab)."""
    rng = np.random.default_rng(seed)
    axes = [np.linspace(-1, 1, n) for n in shape]
    a, b = x_range if x_range is not None else (0, shape[0])
    axes[0] = axes[0][a:b]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    field = np.zeros(X.shape)
    for (cx, cy, cz, r) in blobs:
        d = np.sqrt(((X - cx) / r) ** 2 + ((Y - cy) / r) ** 2 + ((Z - cz) / (0.8 * r)) ** 2)
        field = np.maximum(field, 1.0 - d)
    del X, Y
    field *= np.clip((Z + 0.55) * 6.0, 0, 1)  # flat base
    del Z
    noise = fbm(shape, rng, x_range=x_range)
    dens = np.clip((field - 0.35 * noise) * 4.0, 0.0, 1.0)  # noise erodes the edges: wisps
    del field, noise
    # Inside, density still varies (between 0.6 and 1): real clouds are never flat,
    # and it is where a control (the local minimum) pays off.
    dens *= 0.6 + 0.4 * fbm(shape, rng, base_cells=8, octaves=3, x_range=x_range)
    border = 2
    lo, hi = max(0, border - a), max(0, min(b, shape[0]) - max(a, shape[0] - border))
    dens[:lo] = 0
    if hi:
        dens[-hi:] = 0
    dens[:, :border], dens[:, -border:] = 0, 0
    dens[:, :, :border], dens[:, :, -border:] = 0, 0
    return dens.astype(np.float32)


def fog_with_core(shape, seed):
    """Sparse fog (low, noisy density everywhere) around a dense core."""
    rng = np.random.default_rng(seed)
    axes = [np.linspace(-1, 1, n) for n in shape]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    fog = 0.04 + 0.06 * fbm(shape, rng, base_cells=3, octaves=3)
    r = np.sqrt((X * 1.5) ** 2 + (Y * 1.0) ** 2 + ((Z + 0.2) * 1.2) ** 2)
    core = np.clip((0.45 - r) * 8.0, 0.0, 1.0) * (0.7 + 0.3 * fbm(shape, rng, base_cells=6, octaves=2))
    dens = np.maximum(fog, core)
    dens[:1], dens[-1:], dens[:, :1], dens[:, -1:], dens[:, :, :1], dens[:, :, -1:] = 0, 0, 0, 0, 0, 0
    return dens.astype(np.float32)


def thin_fog(shape, seed):
    """A thin, gently varying fog filling its box (a room's haze), zero at the borders."""
    rng = np.random.default_rng(seed)
    dens = 0.5 + 0.5 * fbm(shape, rng, base_cells=3, octaves=3)
    dens[:1], dens[-1:], dens[:, :1], dens[:, -1:], dens[:, :, :1], dens[:, :, -1:] = 0, 0, 0, 0, 0, 0
    return dens.astype(np.float32)


def sky_hdri(w=128, h=64):
    """An equirectangular sky: a blue gradient over a dark ground and a small, bright sun
    (rows bottom first, as Blender stores images)."""
    el = ((np.arange(h) + 0.5) / h - 0.5) * np.pi  # elevation of each row
    az = ((np.arange(w) + 0.5) / w) * 2 * np.pi
    E, A = np.meshgrid(el, az, indexing="ij")
    up = np.clip(np.sin(E), 0, 1)[..., None]
    sky = (1 - up) * np.array([0.9, 0.85, 0.8]) + up * np.array([0.25, 0.4, 0.9])
    img = np.where(E[..., None] > 0, sky, np.array([0.08, 0.07, 0.06]))
    # The sun: about 4 degrees across at 35 degrees elevation.
    s_el, s_az = np.radians(35.0), np.radians(60.0)
    cosd = np.sin(E) * np.sin(s_el) + np.cos(E) * np.cos(s_el) * np.cos(A - s_az)
    img = img + (cosd > np.cos(np.radians(2.0)))[..., None] * np.array([400.0, 380.0, 340.0])
    return img.astype(np.float32)


def fog_box(shape, half, radius, falloff=2.0):
    """Constant-density fog inside a rounded box, as Blender's Mesh to Volume makes it from a
    mesh: density 1 inside, a linear falloff over `falloff` voxels across the surface, zero
    outside. `half` (the box's half sizes) and `radius` (its rounded edges) are in voxels,
    the box centred in the grid. The interior is exactly 1, so the writer stores it as tiles."""
    axes = [np.arange(n) - 0.5 * (n - 1) for n in shape]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    q = [np.abs(c) - (h - radius) for c, h in zip((X, Y, Z), half)]
    outside = np.sqrt(sum(np.maximum(c, 0.0) ** 2 for c in q))
    inside = np.minimum(np.maximum(np.maximum(q[0], q[1]), q[2]), 0.0)
    sd = outside + inside - radius  # signed distance to the surface, voxels
    return np.clip(0.5 - sd / falloff, 0.0, 1.0).astype(np.float32)


def write_vdb(path, dens, voxel, **more_grids):
    from nimbus import core
    n = np.array(dens.shape, float)
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = -0.5 * (n - 1) * voxel  # centred on the object origin
    core.native.write_vdb(str(path), {"density": dens, **more_grids}, m.tolist())


def fire(shape, seed):
    """Density and temperature of a fire plume: the last frame of the smoke plume,
    hot (temperature near 1) in its core and low down, cooling as it rises."""
    dens = plume(shape, 3, 4, seed)
    Z = np.linspace(0, 1, shape[2])[None, None, :]
    core = np.clip((dens - 0.3) / 0.7, 0, 1)
    temp = np.clip(core * (1.15 - 0.9 * Z), 0, 1).astype(np.float32)
    return dens, temp


def write_cloud_vdb(path, shape, voxel, seed, blobs):
    from nimbus import core
    dens = cumulus(shape, seed, blobs)
    n = np.array(shape, float)
    # Centre the grid on the object origin.
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = -0.5 * (n - 1) * voxel
    core.native.write_vdb(str(path), {"density": dens}, m.tolist())
    return dens


def plume(shape, frame, frames, seed):
    """A smoke plume rising out of the bottom of the box, `frame` in 0..frames-1:
    its head climbs and its noise scrolls up with it, so every frame differs."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = shape
    rise = 4  # voxels the noise moves up per frame
    tall = fbm((nx, ny, nz + rise * (frames - 1)), rng, base_cells=3, octaves=3)
    s = rise * (frames - 1 - frame)
    noise = tall[:, :, s:s + nz]
    X, Y, Z = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    radius = 0.25 + 0.35 * (Z + 1) / 2  # widens as it rises
    sway = 0.15 * np.sin(2.5 * Z + 0.8 * frame)
    column = np.clip((radius - np.sqrt((X - sway) ** 2 + Y ** 2)) / radius * 3, 0, 1)
    top = -0.35 + 0.4 * frame
    column *= np.clip((top - Z) * 3 + 1, 0, 1)  # the head, rounded by the noise
    dens = np.clip((column - 0.35 * noise) * 2.5, 0, 1)
    dens[:1], dens[-1:], dens[:, :1], dens[:, -1:], dens[:, :, -1:] = 0, 0, 0, 0, 0
    return dens.astype(np.float32)


def build_plume_sequence(frames=4):
    """A VDB sequence (plume_0001.vdb ...) and a .blend that plays it, frames 1..frames,
    with a keyframed camera moving sideways."""
    import bpy
    for k in range(frames):
        write_vdb(OUT / f"plume_{k + 1:04d}.vdb", plume((32, 32, 32), k, frames, seed=5), 0.05)
    path = OUT / "plume_sequence.blend"
    build_blend(path, "plume_0001.vdb",
                {"density": 10.0, "color": (0.85, 0.85, 0.85), "absorption_color": (0.0, 0.0, 0.0),
                 "anisotropy": 0.3},
                {"location": (-0.3, -3.2, 0.0), "rotation": (np.radians(90), 0, 0), "data": {"lens": 50}},
                (48, 36), SUN, SKY, samples=32, bounces=4)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    vol = bpy.data.volumes["Cloud"]
    vol.is_sequence = True  # set by the file browser in the UI, not when filepath is assigned
    vol.frame_start = 1
    vol.frame_duration = frames
    vol.frame_offset = 0
    vol.sequence_mode = "CLIP"
    scene.frame_start, scene.frame_end = 1, frames
    scene.frame_current = 1
    cam = scene.camera
    cam.keyframe_insert("location", frame=1)
    cam.location.x = 0.3
    cam.keyframe_insert("location", frame=frames)
    from bpy_extras import anim_utils
    for fc in anim_utils.action_get_channelbag_for_slot(cam.animation_data.action,
                                                         cam.animation_data.action_slot).fcurves:
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"  # the same step every frame
    scene.frame_set(1)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), relative_remap=True, compress=True)


# ---------------------------------------------------------------- .blend files

def build_blend(path, vdb_name, material, camera, res, sun, world, samples, bounces, lights=(), denoise=False,
                cube=None):
    """A scene with one Volume object reading `vdb_name`, or with cube={"scale", "rotation"} a
    cube mesh with the volume material instead (a mesh domain, as Blender users make fog)."""
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    if cube is None:
        vol = bpy.data.volumes.new("Cloud")
        vol.filepath = "//" + vdb_name
        ob = bpy.data.objects.new("Cloud", vol)
        scene.collection.objects.link(ob)
    else:
        bpy.ops.mesh.primitive_cube_add(size=2.0, rotation=cube["rotation"], scale=cube["scale"])
        ob = bpy.context.object
        ob.name = "Fog"
        vol = ob.data
    mat = bpy.data.materials.new("CloudMaterial")
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    pv = tree.nodes.new("ShaderNodeVolumePrincipled")
    tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    pv.inputs["Density"].default_value = material["density"]
    pv.inputs["Color"].default_value = (*material["color"], 1.0)
    pv.inputs["Absorption Color"].default_value = (*material["absorption_color"], 1.0)
    pv.inputs["Anisotropy"].default_value = material["anisotropy"]
    for sock, value in material.get("inputs", {}).items():  # any other Principled Volume input
        pv.inputs[sock].default_value = value
    if "noise" in material:
        # The classic procedural cloud: Noise Texture on Object coordinates through a Color
        # Ramp into Density (scaled by Math), which Nimbus samples with Blender's nodes.
        nz = material["noise"]
        coord = tree.nodes.new("ShaderNodeTexCoord")
        noise = tree.nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = nz["scale"]
        noise.inputs["Detail"].default_value = nz["detail"]
        ramp = tree.nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].position, ramp.color_ramp.elements[1].position = nz["ramp"]
        mul = tree.nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = material["density"]
        tree.links.new(coord.outputs["Object"], noise.inputs["Vector"])
        tree.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        tree.links.new(ramp.outputs["Color"], mul.inputs[0])
        tree.links.new(mul.outputs["Value"], pv.inputs["Density"])
    vol.materials.append(mat)

    cam_data = bpy.data.cameras.new("Camera")
    for k, v in camera.get("data", {}).items():
        setattr(cam_data, k, v)
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = camera["location"]
    cam.rotation_euler = camera["rotation"]
    scene.collection.objects.link(cam)
    scene.camera = cam

    if sun is not None:
        sun_data = bpy.data.lights.new("Sun", "SUN")
        sun_data.energy = sun["strength"]
        sun_data.color = sun["color"]
        sun_data.angle = sun["angle"]
        sun_ob = bpy.data.objects.new("Sun", sun_data)
        sun_ob.rotation_euler = sun["rotation"]
        scene.collection.objects.link(sun_ob)
    for i, light in enumerate(lights):  # point lights: location, energy (W), colour, radius
        data = bpy.data.lights.new(f"Lamp{i}", "POINT")
        data.energy = light["energy"]
        data.color = light["color"]
        data.shadow_soft_size = light["radius"]
        lob = bpy.data.objects.new(f"Lamp{i}", data)
        lob.location = light["location"]
        scene.collection.objects.link(lob)

    w = bpy.data.worlds.new("Sky")
    bg = w.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (*world["color"], 1.0)
    bg.inputs["Strength"].default_value = world["strength"]
    if "image" in world:  # an equirectangular HDRI (rows bottom first), packed into the .blend
        px = world["image"]
        h, wd = px.shape[:2]
        img = bpy.data.images.new("SkyHDRI", wd, h, float_buffer=True)
        img.pixels.foreach_set(np.concatenate([px, np.ones((h, wd, 1), np.float32)], 2).ravel())
        img.pack()
        env = w.node_tree.nodes.new("ShaderNodeTexEnvironment")
        env.image = img
        w.node_tree.links.new(env.outputs["Color"], bg.inputs["Color"])
    scene.world = w

    scene.render.resolution_x, scene.render.resolution_y = res
    scene.render.resolution_percentage = 100
    scene.cycles.samples = samples
    scene.cycles.volume_bounces = bounces
    scene.cycles.max_bounces = bounces
    import nimbus
    nimbus.register()
    scene.render.engine = "NIMBUS"
    scene.nimbus.samples = samples
    scene.nimbus.max_bounces = bounces
    scene.nimbus.use_denoising = denoise
    bpy.ops.wm.save_as_mainfile(filepath=str(path), relative_remap=True, compress=True)


SMALL_BLOBS = [(0.0, 0.0, -0.1, 0.75), (0.35, 0.2, 0.15, 0.45), (-0.35, -0.1, 0.1, 0.5)]
CLOUD_BLOBS = [(0.0, 0.0, -0.15, 0.6), (0.45, 0.15, 0.05, 0.45), (-0.45, -0.1, 0.0, 0.5),
               (0.15, -0.25, 0.25, 0.4), (-0.2, 0.3, 0.2, 0.35)]
SUN = {"strength": 3.0, "color": (1.0, 0.95, 0.85), "angle": np.radians(2.0), "rotation": (0.75, 0.2, 0.9)}
SKY = {"color": (0.35, 0.5, 0.8), "strength": 0.6}


def build_all():
    OUT.mkdir(parents=True, exist_ok=True)
    write_cloud_vdb(OUT / "cloud.vdb", (120, 90, 80), 0.025, seed=7, blobs=CLOUD_BLOBS)
    write_cloud_vdb(OUT / "small_cloud.vdb", (40, 40, 36), 0.05, seed=3, blobs=SMALL_BLOBS)

    build_blend(OUT / "cloud.blend", "cloud.vdb",
                {"density": 18.0, "color": (0.98, 0.98, 0.98), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.5},
                {"location": (0.0, -6.5, 0.6), "rotation": (np.radians(86), 0, 0), "data": {"lens": 50}},
                (320, 180), SUN, SKY, samples=64, bounces=8, denoise=True)  # the first render a user sees
    build_blend(OUT / "grey_small.blend", "small_cloud.vdb",
                {"density": 6.0, "color": (0.8, 0.8, 0.8), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.3},
                {"location": (0.3, -4.0, 0.3), "rotation": (np.radians(88), 0, np.radians(3)),
                 "data": {"lens": 60, "shift_x": 0.05, "sensor_fit": "VERTICAL", "sensor_height": 20.0}},
                (48, 36), SUN, SKY, samples=64, bounces=4)
    build_blend(OUT / "chromatic_small.blend", "small_cloud.vdb",
                {"density": 5.0, "color": (0.9, 0.55, 0.3), "absorption_color": (0.2, 0.5, 0.8), "anisotropy": 0.0},
                {"location": (0.0, -4.0, 0.0), "rotation": (np.radians(90), 0, 0),
                 "data": {"type": "ORTHO", "ortho_scale": 1.5}},
                (40, 40), SUN, SKY, samples=64, bounces=4)
    # Benchmark scenes (python3 build.py bench): the cloud again, chromatic, and a fog.
    build_blend(OUT / "chromatic_cloud.blend", "cloud.vdb",
                {"density": 18.0, "color": (0.95, 0.75, 0.5), "absorption_color": (0.1, 0.3, 0.6),
                 "anisotropy": 0.5},
                {"location": (0.0, -6.5, 0.6), "rotation": (np.radians(86), 0, 0), "data": {"lens": 50}},
                (320, 180), SUN, SKY, samples=64, bounces=8)
    write_vdb(OUT / "fog.vdb", fog_with_core((96, 64, 48), seed=11), 0.06)
    build_blend(OUT / "fog.blend", "fog.vdb",
                {"density": 4.0, "color": (0.9, 0.9, 0.9), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.2},
                {"location": (0.0, -7.0, 0.3), "rotation": (np.radians(88), 0, 0), "data": {"lens": 40}},
                (320, 180), SUN, SKY, samples=64, bounces=8)
    # A mesh-derived fog (Mesh to Volume of a rounded box): constant interior, a two-voxel
    # falloff at the surface; the interior is where a control (decomposition) must pay off.
    write_vdb(OUT / "fog_box.vdb", fog_box((96, 72, 64), half=(38, 28, 24), radius=6), 0.04)
    build_blend(OUT / "fog_box.blend", "fog_box.vdb",
                {"density": 2.0, "color": (0.9, 0.9, 0.9), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.3},
                {"location": (4.2, -7.4, 2.4), "rotation": (np.radians(74.3), 0, np.radians(29.6)), "data": {"lens": 45}},
                (320, 180), SUN, SKY, samples=64, bounces=8)
    # The same fog as a cube mesh with the material (a mesh domain: Embree finds the inside).
    build_blend(OUT / "fog_cube.blend", None,
                {"density": 2.0, "color": (0.9, 0.9, 0.9), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.3},
                {"location": (4.2, -7.4, 2.4), "rotation": (np.radians(74.3), 0, np.radians(29.6)), "data": {"lens": 45}},
                (320, 180), SUN, SKY, samples=64, bounces=8,
                cube={"scale": (1.52, 1.12, 0.96), "rotation": (0.0, 0.0, 0.3)})
    # A procedural cloud in a cube: a Noise Texture into Density (sampled with Blender's nodes).
    build_blend(OUT / "noise_cloud.blend", None,
                {"density": 12.0, "color": (0.95, 0.95, 0.95), "absorption_color": (0.0, 0.0, 0.0),
                 "anisotropy": 0.4, "noise": {"scale": 1.2, "detail": 3.0, "ramp": (0.45, 0.7)}},
                {"location": (4.2, -7.4, 2.4), "rotation": (np.radians(74.3), 0, np.radians(29.6)), "data": {"lens": 45}},
                (320, 180), SUN, SKY, samples=64, bounces=8,
                cube={"scale": (1.52, 1.12, 0.96), "rotation": (0.0, 0.0, 0.3)})
    # A dense, bright, strongly forward-scattering cloud lit by an HDRI only, 64 bounces:
    # long multiple-scattering paths, where guiding and splitting pay.
    build_blend(OUT / "cloud_hdri.blend", "cloud.vdb",
                {"density": 30.0, "color": (0.99, 0.99, 0.99), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.85},
                {"location": (0.0, -6.5, 0.6), "rotation": (np.radians(86), 0, 0), "data": {"lens": 50}},
                (320, 180), None, {"color": (1.0, 1.0, 1.0), "strength": 1.0, "image": sky_hdri()},
                samples=64, bounces=64)
    # A point light inside a thin fog (Cycles' equiangular case): no sun, a dark sky.
    write_vdb(OUT / "fog_lamp.vdb", thin_fog((80, 64, 48), seed=5), 0.06)
    build_blend(OUT / "fog_lamp.blend", "fog_lamp.vdb",
                {"density": 0.25, "color": (0.9, 0.9, 0.9), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.3},
                {"location": (0.0, -7.0, 0.2), "rotation": (np.radians(88), 0, 0), "data": {"lens": 35}},
                (320, 180), None, {"color": (0.3, 0.4, 0.6), "strength": 0.05}, samples=64, bounces=8,
                lights=[{"location": (0.4, 0.2, 0.1), "energy": 300.0, "color": (1.0, 0.8, 0.6), "radius": 0.1}])
    dens, temp = fire((48, 48, 72), seed=9)
    write_vdb(OUT / "fire.vdb", dens, 0.04, temperature=temp)
    build_blend(OUT / "fire.blend", "fire.vdb",
                {"density": 8.0, "color": (0.5, 0.5, 0.5), "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.3,
                 "inputs": {"Blackbody Intensity": 1.0, "Temperature": 3200.0}},
                {"location": (0.0, -4.6, 0.0), "rotation": (np.radians(90), 0, 0), "data": {"lens": 50}},
                (180, 240), {"strength": 0.5, "color": (0.8, 0.85, 1.0), "angle": np.radians(2.0),
                             "rotation": (0.9, 0.3, 0.7)},
                {"color": (0.05, 0.07, 0.12), "strength": 1.0}, samples=64, bounces=8)
    build_plume_sequence()
    (OUT / "VERSION").write_text(VERSION)


def is_stale():
    stamp = OUT / "VERSION"
    if not stamp.is_file() or stamp.read_text() != VERSION:
        return True
    newest = Path(__file__).stat().st_mtime
    return any(not (OUT / f).is_file() or (OUT / f).stat().st_mtime < newest
               for f in ("cloud.blend", "grey_small.blend", "chromatic_small.blend", "chromatic_cloud.blend",
                         "fog.blend", "fog_box.blend", "fog_box.vdb", "fog_cube.blend", "noise_cloud.blend", "fog_lamp.blend", "fog_lamp.vdb", "cloud_hdri.blend", "cloud.vdb", "small_cloud.vdb", "fog.vdb", "plume_sequence.blend", "fire.blend", "fire.vdb",
                         "plume_0001.vdb"))


if __name__ == "__main__":
    if "--if-stale" in sys.argv and not is_stale():
        sys.exit(0)
    print("[build] generating scenes in blender_scenes/generated", flush=True)
    build_all()
