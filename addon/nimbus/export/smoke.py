"""Mantaflow gas domains (Quick Smoke, Quick Fire): the frame's cached grids, read from the
domain's cache folder and handed to the core as arrays, with the attributes Cycles gives a
smoke domain's shader (intern/cycles/blender/volume.cpp and the fluid RNA's grid getters):

- density, flame: the grids (the noise grids where Noise is on);
- heat: the cache's heat grid (named 'temperature' there) times 0.5;
- temperature: flame > 0.01 ? ignition + flame * (max temperature - ignition) : 0;
- color: the colour grids (premultiplied by density in the cache; Cycles divides by the
  interpolated density, which at the voxels gives the grid's values), or the domain's
  active colour where the cache has none.

Cycles stretches the grid over the domain mesh's texture space, voxel i of n at
loc - size + 2 size i / n + 1 / n (object space), and does not scale density by the
object's scale. Attributes the cache lacks read as 0 (the RNA getters give zeros)."""
import gzip
import os
import struct
import zlib

import numpy as np

from .. import core
from .materials import volume_shader
from .meshes import _triangles
from .volumes import _resolve_grids

# The fluid cache's config file (MANTA::writeConfiguration): active fields, res, dx, dt,
# p0, p1, dp0, shift, obj_shift_f, obmat (column-major 4x4), base_res, res_min, res_max,
# active_color, time_total, cache version.
CONFIG = struct.Struct("<i3iff3f3f3f3i3f16f3i3i3i3fi4s")
ATTRIBUTES = ("density", "flame", "heat", "temperature", "color")
SCALARS = ("density", "flame", "heat", "temperature")


def fluid_domain(ob, depsgraph):
    """The gas domain settings of the object's fluid modifier that is on for this depsgraph, or
    None (a liquid domain renders as its surface: a holdout)."""
    render = getattr(depsgraph, "mode", "RENDER") == "RENDER"
    for m in ob.modifiers:
        if m.type != "FLUID" or m.fluid_type != "DOMAIN" or not (m.show_render if render else m.show_viewport):
            continue
        return m.domain_settings if m.domain_settings.domain_type == "GAS" else None
    return None


def _read_config(path):
    with gzip.open(path, "rb") as f:
        raw = f.read(CONFIG.size + 1)
    if len(raw) != CONFIG.size:
        raise ValueError(f"{len(raw)} bytes, not the {CONFIG.size} of a Mantaflow cache configuration")
    v = CONFIG.unpack(raw)
    it = iter(v)

    def take(n):
        return [next(it) for _ in range(n)]
    c = {"active_fields": take(1)[0], "res": take(3), "dx": take(1)[0], "dt": take(1)[0], "p0": take(3),
         "p1": take(3), "dp0": take(3), "shift": take(3), "obj_shift_f": take(3), "obmat": take(16),
         "base_res": take(3), "res_min": take(3), "res_max": take(3), "active_color": take(3),
         "time_total": take(1)[0], "version": take(1)[0]}
    if min(c["res"]) < 1 or min(c["base_res"]) < 1:
        raise ValueError(f"resolution {c['res']} (base {c['base_res']}) is not a grid's")
    return c


def _texture_space(ob, d, config, mesh_texspace):
    """(loc, size) of the evaluated domain mesh's texture space, where Cycles puts the grid:
    an adaptive domain's mesh is the box of the cached cells, moved by how far the object
    moved since the bake (create_smoke_geometry); otherwise the domain mesh itself."""
    if not d.use_adaptive_domain:
        return np.array(mesh_texspace[0], np.float64), np.array(mesh_texspace[1], np.float64)
    p0, p1 = np.array(config["p0"], np.float64), np.array(config["p1"], np.float64)
    cell = (p1 - p0) / np.array(config["base_res"], np.float64)
    lo = p0 + cell * np.array(config["res_min"], np.float64)
    hi = p0 + cell * np.array(config["res_max"], np.float64)
    world = np.array([list(r) for r in ob.matrix_world], np.float64)
    baked_at = np.array(config["obmat"][12:15], np.float64)  # the column-major matrix's translation
    shift = np.linalg.inv(world)[:3, :3] @ (baked_at - world[:3, 3])
    lo, hi = lo + shift, hi + shift
    return (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-6)


def _placement(loc, size, n, to_world):
    """Index -> world of an n-voxel grid spread over the texture space as Cycles spreads it
    (create_grid in scene/image_vdb.cpp: voxel i at loc - size + 2 size i/n + 1/n)."""
    n = np.array(n, np.float64)
    a = np.eye(4)
    a[:3, :3] = np.diag(2 * size / n)
    a[:3, 3] = loc - size + 1 / n
    return (to_world @ a).tolist()


class _Cache:
    """One frame of a domain's cache: its files and what they hold."""

    def __init__(self, ob, d, frame, warnings):
        import bpy
        self.name = ob.name
        self.dir = bpy.path.abspath(d.cache_directory, library=ob.library)
        self.files = {"data": os.path.join(self.dir, "data", f"fluid_data_{frame:04d}.vdb")}
        if d.use_noise:
            self.files["noise"] = os.path.join(self.dir, "noise", f"fluid_noise_{frame:04d}.vdb")
        self.config_path = os.path.join(self.dir, "config", f"config_{frame:04d}.uni")
        self.frame, self.warnings = frame, warnings
        self.grids = {}
        self._read = {}  # (kind, name) -> (array, index_min): flame feeds both flame and temperature

    def open(self):
        """The config and the grids' listing; False after an error naming the missing or bad file."""
        for path in [self.config_path] + list(self.files.values()):
            if not os.path.isfile(path):
                self.warnings.error(f"smoke domain '{self.name}': its fluid cache has no frame {self.frame}: "
                                    f"{path} not found (bake the simulation, or check the cache folder)")
                return False
        try:
            self.config = _read_config(self.config_path)
        except (OSError, EOFError, ValueError, struct.error, zlib.error) as e:
            self.warnings.error(f"smoke domain '{self.name}': cannot read its cache configuration "
                                f"{self.config_path}: {e}")
            return False
        for kind, path in self.files.items():
            try:
                for g in core.native.list_grids(path):
                    self.grids[(kind, g["name"])] = g
            except RuntimeError as e:
                self.warnings.error(f"smoke domain '{self.name}': {e}")
                return False
        return True

    def read(self, kind, name):
        """(array, index_min) of a grid, or None where the cache does not have it."""
        if (kind, name) not in self.grids:
            return None
        if (kind, name) in self._read:
            return self._read[(kind, name)]
        got = core.native.read_grid(self.files[kind], name)
        if got["nonfinite"]:
            self.warnings.add(f"smoke domain '{self.name}': grid '{name}' of {self.files[kind]} has "
                              f"{got['nonfinite']} NaN or infinite values, read as 0")
        self._read[(kind, name)] = got["array"], got["index_min"]
        return self._read[(kind, name)]


def _attribute(cache, attr, d):
    """(array, index_min, resolution) of one smoke attribute as Cycles' loader sees it; an
    absent grid gives a zero array (the RNA getters' zeros), absent colour grids a constant
    2^3 lattice (index_min None)."""
    res = np.array(cache.config["res"])
    hi_kind, suffix, hi_res = ("noise", "_noise", res * d.noise_scale) if d.use_noise else ("data", "", res)
    if attr == "heat":  # always the base resolution
        got = cache.read("data", "temperature")
        return (got[0] * 0.5, got[1], res) if got else (np.zeros((1, 1, 1), np.float32), (0, 0, 0), res)
    if attr == "color":
        rgb = [cache.read(hi_kind, f"color_{c}{suffix}") for c in "rgb"]
        if all(rgb) and rgb[0][0].shape == rgb[1][0].shape == rgb[2][0].shape and rgb[0][1] == rgb[1][1] == rgb[2][1]:
            return np.stack([c[0] for c in rgb], axis=-1), rgb[0][1], hi_res
        # No colour grids: the domain's active colour everywhere (alpha 1), on a 2^3 lattice
        # whose voxels sit on the grid's outer voxels, so interpolation keeps it constant.
        col = np.broadcast_to(np.array(cache.config["active_color"], np.float32), (2, 2, 2, 3))
        return np.ascontiguousarray(col), None, hi_res  # (index_min None: the constant lattice)
    got = cache.read(hi_kind, ("density" if attr == "density" else "flame") + suffix)
    if got is None:
        return np.zeros((1, 1, 1), np.float32), (0, 0, 0), hi_res
    a, lo = got
    if attr == "temperature":  # Cycles' temperature_grid: 1 = 1000 K, times the shader's Temperature
        a = np.where(a > 0.01, d.flame_ignition + a * (d.flame_max_temp - d.flame_ignition), 0.0)
    return a.astype(np.float32), lo, hi_res


def export_smoke(inst, depsgraph, d, warnings):
    """The volume description of a gas domain instance at the depsgraph's frame, or None
    (after saying why: no cache for this frame, a cache format Nimbus does not read, ...)."""
    ob = inst.object
    frame = depsgraph.scene.frame_current
    if not d.cache_frame_start <= frame <= d.cache_frame_end:
        warnings.add(f"smoke domain '{ob.name}': frame {frame} is outside its cache's frames "
                     f"{d.cache_frame_start}-{d.cache_frame_end}, so it renders nothing, as in Cycles", "INFO")
        return None
    if d.cache_data_format != "OPENVDB":
        warnings.error(f"smoke domain '{ob.name}': its cache is in the {d.cache_data_format} format; Nimbus "
                       "reads OpenVDB caches (Physics > Fluid > Cache > Format Volumes: OpenVDB, then bake "
                       "again)")
        return None
    # Replay reads the scene frame's files; Modular and All shift by the cache's Offset.
    data_frame = frame if d.cache_type == "REPLAY" else frame - d.cache_frame_offset
    cache = _Cache(ob, d, data_frame, warnings)
    if not cache.open():
        return None
    shader = volume_shader(ob, warnings)
    if shader is None:
        return None
    closures, requested = shader
    types = {a: ("vec3s" if a == "color" else "float") for a in ATTRIBUTES}
    domain = _resolve_grids(ob, closures, requested, types, cache.files["data"], warnings)
    if not domain or not closures:
        return None
    to_world = np.array([list(r) for r in inst.matrix_world], np.float64)
    mesh = None if d.use_adaptive_domain else _triangles(ob, inst.matrix_world)
    if not d.use_adaptive_domain and mesh is None:
        warnings.error(f"smoke domain '{ob.name}' has no mesh to place its grids in")
        return None
    loc, size = _texture_space(ob, d, cache.config, mesh.texspace if mesh else None)
    used = [a for a in ATTRIBUTES if a in domain or any(a in (c.get("grid"), c.get("temperature_grid"),
                                                              c.get("color_grid")) for c in closures)]
    try:
        fields = {a: _attribute(cache, a, d) for a in used}
    except RuntimeError as e:
        warnings.error(f"smoke domain '{ob.name}': {e}")
        return None
    clip = float(d.clipping)
    grids = {}
    for a, (arr, lo, res) in fields.items():
        if lo is None:
            place = _placement(loc, size, res, to_world)  # the constant lattice spans the first to the last voxel
            m = np.array(place) @ np.diag([float(res[0] - 1), float(res[1] - 1), float(res[2] - 1), 1.0])
            grids[a] = {"array": arr, "index_min": [0, 0, 0], "index_to_world": m.tolist()}
            continue
        # Cycles' dense-to-sparse copy drops values within the clipping of 0.
        small = np.abs(arr).max(axis=-1) <= clip if arr.ndim == 4 else np.abs(arr) <= clip
        arr = np.where(small[..., None] if arr.ndim == 4 else small, 0.0, arr).astype(np.float32)
        grids[a] = {"array": arr, "index_min": [int(v) for v in lo],
                    "index_to_world": _placement(loc, size, res, to_world)}
    first = next((a for a in used if a in SCALARS), None)
    if first is None:
        warnings.error(f"smoke domain '{ob.name}': its material reads only its colour, which has no density to "
                       "shade; the volume renders nothing")
        return None
    main = grids.pop(first)
    res = fields[first][2]
    desc = {"name": ob.name, "grid": first, "density_array": main["array"], "index_min": main["index_min"],
            "index_to_world": main["index_to_world"], "domain_grids": [g for g in domain if g in fields],
            "clipping": clip, "shader": closures}
    if grids:
        desc["grids"] = grids
    what = "noise" if d.use_noise else "base"
    warnings.add(f"smoke domain '{ob.name}': frame {data_frame} of its fluid cache ({what} resolution "
                 f"{'x'.join(str(int(v)) for v in res)}) from {cache.dir}", "INFO")
    return desc
