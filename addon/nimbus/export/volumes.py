"""Volume objects: VDB file (the frame's file for sequences), the density grid
named by the material, the object matrix, and Principled Volume inputs."""
import math
import os
import tempfile

import bpy

from .common import matrix_rows, rgb
from .world import _output_node

# Principled Volume defaults, which is also what Cycles uses for a volume
# object without a material.
DEFAULT_MATERIAL = {"density": 1.0, "color": (0.5, 0.5, 0.5), "absorption_color": (0.0, 0.0, 0.0),
                    "anisotropy": 0.0}
DEFAULT_GRID = "density"

_SOCKETS = {"Density": "density", "Color": "color", "Absorption Color": "absorption_color",
            "Anisotropy": "anisotropy"}
_IGNORED_IF_ZERO = ("Emission Strength", "Blackbody Intensity")


def _material(ob):
    mat = ob.active_material
    if mat is None:
        for slot in ob.material_slots:
            if slot.material is not None:
                return slot.material
    return mat


def material_params(ob, warnings):
    """(material dict, density grid name), or None when the material has no volume shader."""
    mat = _material(ob)
    if mat is None:
        return dict(DEFAULT_MATERIAL), DEFAULT_GRID
    tree = mat.node_tree
    if tree is None:
        warnings.add(f"material '{mat.name}' on '{ob.name}' has no shader nodes; the volume is not rendered")
        return None
    out = _output_node(tree, "ShaderNodeOutputMaterial")
    if out is None or not out.inputs["Volume"].is_linked:
        warnings.add(f"material '{mat.name}' on '{ob.name}' has no volume shader; the volume is not rendered")
        return None
    node = out.inputs["Volume"].links[0].from_node
    if node.bl_idname != "ShaderNodeVolumePrincipled":
        warnings.add(f"material '{mat.name}': node '{node.name}' ({node.bl_label}) is not supported yet; "
                     "rendering it as a default Principled Volume")
        return dict(DEFAULT_MATERIAL), DEFAULT_GRID
    params = {}
    for sock, key in _SOCKETS.items():
        inp = node.inputs[sock]
        if inp.is_linked:
            warnings.add(f"material '{mat.name}': input '{sock}' of '{node.name}' is connected; "
                         "Nimbus uses its unconnected value")
        v = inp.default_value
        params[key] = rgb(v) if key in ("color", "absorption_color") else float(v)
    for sock in _IGNORED_IF_ZERO:
        inp = node.inputs[sock]
        if inp.is_linked or float(inp.default_value) != 0.0:
            warnings.add(f"material '{mat.name}': '{sock}' (emission) is not rendered by Nimbus yet")
    if node.inputs["Color Attribute"].default_value:
        warnings.add(f"material '{mat.name}': 'Color Attribute' is not supported yet and is ignored")
    grid = node.inputs["Density Attribute"].default_value or DEFAULT_GRID
    return params, grid


def object_density_scale(volume, matrix):
    """Cycles' object_volume_density: in Object space a volume keeps its look
    when the object is scaled (density / |M (1,1,1)/sqrt 3|)."""
    if getattr(volume.render, "space", "OBJECT") != "OBJECT":
        return 1.0
    s = 1.0 / math.sqrt(3.0)
    v = [sum(matrix[i][j] * s for j in range(3)) for i in range(3)]
    n = math.sqrt(sum(c * c for c in v))
    return 1.0 / n if n > 0 else 1.0


def _volume_file(ob, volume, warnings):
    """Path of the VDB for the current frame, or None after reporting why."""
    grids = volume.grids
    if volume.filepath:
        # frame_filepath resolves sequences to the current frame; it is empty when that file is missing.
        path = bpy.path.abspath(grids.frame_filepath or volume.filepath, library=volume.library)
        if not os.path.isfile(path):
            detail = f" ({grids.error_message})" if volume.is_sequence and grids.error_message else ""
            warnings.error(f"volume '{ob.name}': VDB file not found: {path}{detail}")
            return None
        return path
    # Procedural volume (Mesh to Volume, geometry nodes): write the evaluated grids out.
    if not grids.load() or len(grids) == 0:
        warnings.error(f"volume '{ob.name}' has no VDB file and no grids")
        return None
    tmp = os.path.join(tempfile.gettempdir(), f"nimbus_{os.getpid()}_{abs(hash(ob.name))}.vdb")
    if not grids.save(tmp):
        warnings.error(f"volume '{ob.name}': could not write its grids to {tmp}")
        return None
    return tmp


def export_volumes(inst, depsgraph, warnings):
    ob = inst.object
    volume = ob.data
    mat = material_params(ob, warnings)
    if mat is None:
        return []
    params, grid = mat
    path = _volume_file(ob, volume, warnings)
    if path is None:
        return []
    grids = volume.grids
    if grids.load():
        names = [g.name for g in grids]
        if grid not in names:
            warnings.error(f"volume '{ob.name}': grid '{grid}' (the material's Density Attribute) is not in "
                           f"{os.path.basename(path)}; grids there: {', '.join(names) or 'none'}")
            return []
        kind = next(g.data_type for g in grids if g.name == grid)
        if kind not in ("FLOAT", "DOUBLE"):
            warnings.error(f"volume '{ob.name}': grid '{grid}' holds {kind.lower()} values; density needs a "
                           "float grid")
            return []
    elif grids.error_message:
        warnings.error(f"volume '{ob.name}': cannot read {path}: {grids.error_message}")
        return []
    return [{
        "name": ob.name,
        "filepath": path,
        "grid": grid,
        "matrix": matrix_rows(inst.matrix_world),
        "density_scale": object_density_scale(volume, inst.matrix_world),
        "material": params,
    }]
