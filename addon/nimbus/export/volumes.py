"""Volume objects: the VDB file (the frame's file for sequences, a temporary file for
procedural volumes), the grids the material reads, the instance matrix, and the
material's closures (export/materials.py)."""
import atexit
import math
import os
import re
import tempfile
import zlib

import bpy

from .. import core
from .common import matrix_rows
from .materials import volume_shader


def object_density_scale(volume, matrix):
    """Cycles' object_volume_density: in Object space a volume keeps its look
    when the object is scaled (density / |M (1,1,1)/sqrt 3|)."""
    if getattr(volume.render, "space", "OBJECT") != "OBJECT":
        return 1.0
    s = 1.0 / math.sqrt(3.0)
    v = [sum(matrix[i][j] * s for j in range(3)) for i in range(3)]
    n = math.sqrt(sum(c * c for c in v))
    return 1.0 / n if n > 0 else 1.0


# Blender's VOLUME_FRAME_NONE: grids.frame of a sequence in Clip mode at a scene frame outside its range.
VOLUME_FRAME_NONE = 2 ** 31 - 1


def _sequence_file(filepath, frame):
    """The file Blender looks for at `frame` (BLI_path_sequence_encode: the last run of digits
    in the file name becomes the frame, zero-padded to the same width); for messages only."""
    head, name = os.path.split(filepath)
    m = re.match(r"^(.*?)(\d+)(\D*)$", name)
    if not m:
        return filepath
    return os.path.join(head, f"{m.group(1)}{frame:0{len(m.group(2))}d}{m.group(3)}")


def _sequence_file_path(ob, volume, depsgraph, warnings):
    """The VDB of a sequence at the depsgraph's frame, exactly as Blender resolves it
    (frame_start, frame_duration, frame_offset, sequence_mode): the evaluated volume's
    grids.frame and grids.frame_filepath. None after reporting why."""
    grids = volume.grids
    if not grids.is_loaded:
        grids.load()
    scene_frame = depsgraph.scene.frame_current
    if grids.frame == VOLUME_FRAME_NONE:
        last = volume.frame_start + volume.frame_duration - 1
        warnings.add(f"volume '{ob.name}': frame {scene_frame} is outside its VDB sequence (frames "
                     f"{volume.frame_start}-{last}, mode Clip), so it shows nothing in this frame, as in Blender")
        return None
    if grids.frame_filepath:
        return bpy.path.abspath(grids.frame_filepath, library=volume.library)
    path = bpy.path.abspath(_sequence_file(volume.filepath, grids.frame), library=volume.library)
    warnings.error(f"volume '{ob.name}': VDB file not found: {path} (sequence file {grids.frame} for frame "
                   f"{scene_frame})")
    return None


# Temporary VDBs of procedural volumes. Their names are stable (process, depsgraph mode,
# object name, n-th volume of that name in the export), so a re-export overwrites the same
# file (the viewport compares exports by path) and final renders never touch the viewport's
# files. A final render's files are removed when its frame ends (render_post/render_cancel:
# the native session has read them by then); the viewport's when Python exits.
_RENDER_TEMP_VDBS = set()
_ALL_TEMP_VDBS = set()


def _remove(paths):
    while paths:
        path = paths.pop()
        _ALL_TEMP_VDBS.discard(path)
        try:
            os.remove(path)
        except OSError:
            pass


@bpy.app.handlers.persistent
def _remove_render_temp_vdbs(*_args):
    """Stays registered: removing itself while Blender walks the handler list would skip the next."""
    _remove(_RENDER_TEMP_VDBS)


atexit.register(_remove, _ALL_TEMP_VDBS)


def remove_temp_vdbs():
    """Remove every temporary VDB written so far (for scripts that leave with os._exit)."""
    _remove(_ALL_TEMP_VDBS)
    _RENDER_TEMP_VDBS.clear()


def _watch_render_temp_vdbs():
    for handlers in (bpy.app.handlers.render_post, bpy.app.handlers.render_cancel):
        for h in list(handlers):  # the same handler from before an add-on reload
            if h is not _remove_render_temp_vdbs and getattr(h, "__module__", "") == __name__ and \
                    getattr(h, "__name__", "") == _remove_render_temp_vdbs.__name__:
                handlers.remove(h)
        if _remove_render_temp_vdbs not in handlers:
            handlers.append(_remove_render_temp_vdbs)


def _temp_vdb_path(ob, volume, depsgraph, warnings):
    """(path, whether this export wrote it already): instances of one evaluated volume share
    a file. The bookkeeping lives on this export's Warnings (a fresh one per export_scene)."""
    saved = warnings.temp_vdbs
    key = volume.as_pointer()
    if key in saved:
        return saved[key][1], True
    same_name = sum(1 for (name, _) in saved.values() if name == ob.name)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", ob.name)[:40]
    tag = f"{zlib.crc32(ob.name.encode()):08x}"
    mode = getattr(depsgraph, "mode", "RENDER").lower()
    path = os.path.join(tempfile.gettempdir(), f"nimbus_{os.getpid()}_{mode}_{safe}_{tag}_{same_name}.vdb")
    saved[key] = (ob.name, path)
    return path, False


def _evaluated_file(ob, volume, depsgraph, warnings):
    """Procedural volume (Mesh to Volume modifier, geometry nodes) or a VDB changed by
    modifiers: write the evaluated grids to a temporary VDB, once per volume and export."""
    grids = volume.grids
    grids.load()  # its result can be stale (Blender 5.0 keeps a missing sequence frame's error): count the grids
    if len(grids) == 0:
        if volume.filepath:
            warnings.error(f"volume '{ob.name}': its modifiers leave no grids")
        else:
            warnings.error(f"volume '{ob.name}' has no VDB file and no grids")
        return None
    tmp, written = _temp_vdb_path(ob, volume, depsgraph, warnings)
    if written:
        return tmp
    _ALL_TEMP_VDBS.add(tmp)
    if getattr(depsgraph, "mode", "RENDER") == "RENDER":
        _RENDER_TEMP_VDBS.add(tmp)
        _watch_render_temp_vdbs()
    if not grids.save(tmp):
        warnings.error(f"volume '{ob.name}': could not write its grids to {tmp}")
        return None
    return tmp


def _volume_file(ob, volume, depsgraph, warnings):
    """Path of the VDB for the depsgraph's frame, or None after reporting why (a Clip
    sequence outside its frame range is a warning: Blender shows nothing there either)."""
    if not volume.filepath:
        return _evaluated_file(ob, volume, depsgraph, warnings)
    if volume.is_sequence:
        path = _sequence_file_path(ob, volume, depsgraph, warnings)
    else:
        path = bpy.path.abspath(volume.grids.frame_filepath or volume.filepath, library=volume.library)
        if os.path.isdir(path):
            warnings.error(f"volume '{ob.name}': its VDB file {path} is a directory, not a file")
            path = None
        elif not os.path.isfile(path):
            warnings.error(f"volume '{ob.name}': VDB file not found: {path}")
            path = None
    render = getattr(depsgraph, "mode", "RENDER") == "RENDER"
    if path is not None and any(m.show_render if render else m.show_viewport for m in ob.modifiers):
        # Volume Displace, geometry nodes...: the evaluated grids render, not the file's.
        return _evaluated_file(ob, volume, depsgraph, warnings)
    return path


# OpenVDB value types: the core reads density and temperature from scalar grids (integer and
# boolean grids too, as Cycles does), colour also from vectors.
SCALAR_TYPES = ("float", "double", "int32", "int64", "bool", "mask")
VECTOR_TYPES = ("vec3s", "vec3d", "vec3i")


def _used_grids(closures):
    """{grid: what it is read as} for the grids the closures read with their settings:
    temperature only where blackbody emission is on (Cycles still shades the box of every
    requested grid, but messages name only the grids that change the image)."""
    used = {}
    for c in closures:
        if c.get("grid"):
            used.setdefault(c["grid"], "density")
        if c.get("temperature_grid") and c.get("blackbody_intensity", 0.0) > 0.0:
            used.setdefault(c["temperature_grid"], "temperature")
        if c.get("color_grid"):
            used.setdefault(c["color_grid"], "colour")
    return used


def _resolve_grids(ob, closures, requested, types, path, warnings):
    """Point the closures at grids that exist (Cycles: a missing attribute reads as 1, a constant
    over the volume's box); returns the requested grids that exist, which make that box, or None
    (after one error) when a grid the material reads has a type the core cannot read."""
    name = os.path.basename(path)
    listing = ", ".join(f"{g} ({t})" for g, t in sorted(types.items())) or "none"
    used = _used_grids(closures)
    for g, what in used.items():
        ok = SCALAR_TYPES + VECTOR_TYPES if what == "colour" else SCALAR_TYPES
        if g in types and types[g] not in ok:
            need = "a scalar or vector grid" if what == "colour" else "a scalar grid (float, double, int, bool)"
            warnings.error(f"volume '{ob.name}': the material reads grid '{g}' as {what}, but in {name} it "
                           f"holds {types[g]} values ({what} needs {need}); the volume is not rendered")
            return None
    # Every requested grid the core can read makes the box (a vector grid by its components').
    domain = [g for g in requested if types.get(g) in SCALAR_TYPES + VECTOR_TYPES]
    for c in closures:
        if c.get("color_grid") and c["color_grid"] not in types:
            c["color_grid"] = ""  # Cycles: a missing colour attribute leaves the colour as it is
        for key in ("grid", "temperature_grid"):
            g = c.get(key)
            if not g or g in types:
                continue
            if domain and used.get(g) in ("density", "temperature"):
                warnings.add(f"volume '{ob.name}': {used[g]} grid '{g}' is not in {name} (grids there: "
                             f"{listing}); as in Cycles, it reads as 1 throughout the volume's box")
            c[key] = ""
    if not domain:
        # Cycles loads only the grids a shader requests and shades only where they are: nothing.
        asked = ", ".join(f"'{g}'" for g in (used or requested)) or "none"
        warnings.error(f"volume '{ob.name}': the material reads grid(s) {asked}, which are not in {name} "
                       f"(grids there: {listing}); the volume renders nothing, as in Cycles")
        return None
    return domain


def export_volumes(inst, depsgraph, warnings):
    ob = inst.object
    volume = ob.data
    shader = volume_shader(ob, warnings)
    if shader is None:
        return []
    closures, requested = shader
    path = _volume_file(ob, volume, depsgraph, warnings)
    if path is None:
        return []
    try:  # the file's own listing: Blender's grids need not be loaded, and it names the value types
        types = {g["name"]: g["type"] for g in core.native.list_grids(path)}
    except RuntimeError as e:
        warnings.error(f"volume '{ob.name}': {e}")
        return []
    domain = _resolve_grids(ob, closures, requested, types, path, warnings)
    if not domain or not closures:
        return []
    return [{
        "name": ob.name,
        "filepath": path,
        "grid": next((g for g in domain if types[g] in SCALAR_TYPES), domain[0]),
        "domain_grids": domain,
        "matrix": matrix_rows(inst.matrix_world),
        "density_scale": object_density_scale(volume, inst.matrix_world),
        "clipping": float(getattr(volume.render, "clipping", 0.001)),
        # Volume > Render > Precision: Cycles holds scalar grids as float (Full) or 16-bit (Half).
        "precision": volume.render.precision.lower(),
        "shader": closures,
    }]
