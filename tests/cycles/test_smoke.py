"""A Mantaflow smoke domain read from its cache (issue 15, item 3).

This bpy cannot run Mantaflow (its init script fails), so neither it nor Cycles can load a
cache, and there is no Cycles render of a domain to compare with. The test therefore writes a
small cache in Mantaflow's layout (config/config_####.uni, data/fluid_data_####.vdb with the
grids density, flame, temperature (Mantaflow's heat), color_r/g/b premultiplied by density)
and compares Nimbus' render of the domain with Cycles' render of what Cycles' smoke loader
makes of those grids, built here from Blender's source independently of the add-on:

- the grid spread over the domain mesh's texture space, voxel i of n at
  loc - size + 2 size i / n + 1 / n in object space (create_grid in scene/image_vdb.cpp);
- temperature = flame > 0.01 ? ignition + flame (max - ignition) : 0 (the fluid RNA);
- colour = the cache's colour grid (Cycles divides the density-premultiplied RGBA by the
  interpolated density: at the voxels, the grid's value);
- no object density factor (a smoke volume is not in object space).

Cycles renders those as a Volume object in world space. The same statistical agreement as
test_sources. The domain renders scene frame 3 of a Modular cache with Offset 2, whose only
files are frame 1's, so the frame mapping is tested too."""
import gzip
import struct

import numpy as np
import textwrap

from conftest import run_python
from test_sources import PRELUDE, assert_agree, make_blend, render_pair

RES = (24, 19, 14)
IGNITION, MAX_TEMP = 1.3, 2.6
HALF = (0.75, 0.6, 0.45)  # the domain mesh's half extents (object space)


def fields():
    """density, flame, heat and colour (premultiplied) on the cache's cells, [x][y][z]."""
    x, y, z = np.meshgrid(*[(np.arange(n) + 0.5) / n * 2 - 1 for n in RES], indexing="ij")
    density = np.clip(1.2 - np.sqrt((x + 0.15) ** 2 + (1.3 * y) ** 2 + (1.1 * z - 0.1) ** 2) * 0.9, 0, None) * 1.5
    flame = np.clip(0.9 - np.sqrt((x - 0.2) ** 2 + y ** 2 + (z + 0.45) ** 2) * 1.6, 0, None)
    heat = 1.5 * flame - 0.1 * density
    tint = np.stack([0.9 - 0.4 * (x + 1) / 2, 0.5 + 0.3 * (y + 1) / 2, 0.3 + 0.6 * (z + 1) / 2], axis=-1)
    color = tint * density[..., None]
    return [a.astype(np.float32) for a in (density, flame, heat, color)]


def config_bytes(res):
    """config_####.uni as MANTA::writeConfiguration writes it (gzip'd)."""
    p0 = [-h for h in HALF]
    p1 = list(HALF)
    colors = 1 << 2  # (active fields: unused by the reader)
    raw = struct.pack("<i3iff3f3f3f3i3f16f3i3i3i3fi4s", colors, *res, 1.0 / max(res), 0.1, *p0, *p1, *p0,
                      0, 0, 0, 0.0, 0.0, 0.0, *np.eye(4).ravel().tolist(), *res, 0, 0, 0, *res,
                      0.7, 0.7, 0.7, 0, b"C01\0")
    return gzip.compress(raw)


MATERIAL = """
mat = principled("Fire", 4.0, color=(1.0, 1.0, 1.0), anisotropy=0.2)
pv = mat.node_tree.nodes["Principled Volume"]
pv.inputs["Density Attribute"].default_value = "density"
pv.inputs["Color Attribute"].default_value = "color"
pv.inputs["Temperature Attribute"].default_value = "temperature"
pv.inputs["Blackbody Intensity"].default_value = 0.1
pv.inputs["Temperature"].default_value = 1000.0
"""

PLACE = """
ob.location = (0.1, 0.0, -0.1)
ob.rotation_euler = (0.2, 0.1, 0.35)
ob.scale = (1.25, 1.25, 1.25)
"""


def test_smoke_domain_cache_matches_cycles(tmp_path):
    density, flame, heat, color = fields()
    cache = tmp_path / "cache"
    domain = tmp_path / "domain.blend"
    body = f"""
        bpy.ops.mesh.primitive_cube_add(size=2.0)
        ob = bpy.context.object
        ob.name = "Smoke Domain"
        ob.data.transform(__import__("mathutils").Matrix.Diagonal(({HALF[0]}, {HALF[1]}, {HALF[2]}, 1.0)))
        {textwrap.indent(PLACE, ' ' * 8).strip()}
        mod = ob.modifiers.new("Fluid", "FLUID")
        mod.fluid_type = "DOMAIN"
        d = mod.domain_settings
        d.domain_type = "GAS"
        d.resolution_max = {max(RES)}  # (Blender's own res for this box is RES: no reallocation on load)
        d.cache_directory = {str(cache)!r}
        d.cache_type = "MODULAR"
        d.cache_frame_offset = 2
        d.flame_ignition = {IGNITION}
        d.flame_max_temp = {MAX_TEMP}
        {textwrap.indent(MATERIAL, ' ' * 8).strip()}
        ob.data.materials.append(mat)
        camera_sun_sky(scene, distance=3.2)
        scene.frame_set(3)
        bpy.ops.wm.save_as_mainfile(filepath={str(domain)!r})
    """
    # This bpy's Mantaflow aborts when it is torn down, after the file is saved.
    proc = run_python(PRELUDE + "bpy.ops.wm.read_factory_settings(use_empty=True)\nscene = bpy.context.scene\n"
                      + textwrap.dedent(body), check=False)
    assert domain.is_file(), proc.stderr[-3000:]
    (cache / "data").mkdir(parents=True, exist_ok=True)
    (cache / "config").mkdir(exist_ok=True)
    # The cache, written after the domain is set up: Blender deletes a domain's cache files
    # when its settings change. (Mantaflow's own VDB transform, which the reader does not use.)
    from nimbus import core
    m = np.eye(4)
    m[:3, :3] *= 1.0 / max(RES)
    core.native.write_vdb(str(cache / "data" / "fluid_data_0001.vdb"),
                          {"density": density, "flame": flame, "temperature": heat, "color_r": color[..., 0],
                           "color_g": color[..., 1], "color_b": color[..., 2]}, m.tolist())
    (cache / "config" / "config_0001.uni").write_bytes(config_bytes(RES))

    # What Cycles' smoke loader makes of the cache, as a Volume object in world space.
    temperature = np.where(flame > 0.01, IGNITION + flame * (MAX_TEMP - IGNITION), 0.0).astype(np.float32)
    to_object = np.eye(4)
    for a, (n, s) in enumerate(zip(RES, HALF)):
        to_object[a, a] = 2 * s / n
        to_object[a, 3] = -s + 1.0 / n
    path = tmp_path / "reference.vdb"
    core.native.write_vdb(str(path), {"density": density, "flame": flame, "temperature": temperature,
                                      "color": color}, to_object.tolist())
    reference = make_blend(tmp_path, f"""
        path = {str(path)!r}
        vol = bpy.data.volumes.new("Smoke Domain")
        vol.filepath = path
        vol.render.space = "WORLD"
        vol.render.clipping = 1e-6
        vol.render.precision = "FULL"
        ob = bpy.data.objects.new("Smoke Domain", vol)
        scene.collection.objects.link(ob)
        {textwrap.indent(PLACE, ' ' * 8).strip()}
        {textwrap.indent(MATERIAL, ' ' * 8).strip()}
        vol.materials.append(mat)
        camera_sun_sky(scene, distance=3.2)
        scene.frame_set(3)
    """)
    cycles = render_pair(reference, "cycles", tmp_path)[None]
    nimbus = render_pair(domain, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "smoke domain")
