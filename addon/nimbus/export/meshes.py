"""Mesh objects with a volume material: mesh domains. The medium fills the inside of the
evaluated mesh (Cycles' volume stack over a closed mesh); the core finds the inside along
each ray with Embree. A mesh has no grids, so every closure fills the mesh (a missing
attribute reads as 1 in Cycles), and the object's scale does not rescale density (Cycles'
object density factor applies to Volume objects only)."""
import subprocess

import numpy as np

from .materials import material_has_volume, volume_shader
from .procedural import Fields, sample_fields

# Object types Blender evaluates to a mesh, as Cycles renders them.
MESH_TYPES = ("MESH", "CURVE", "SURFACE", "META", "FONT")
GRID_KEYS = ("grid", "temperature_grid", "color_grid")


def volume_material(ob):
    """The first material on the object with a volume shader (None: not a mesh domain)."""
    for slot in ob.material_slots:
        if slot.material is not None and material_has_volume(slot.material):
            return slot.material
    return None


class _Mesh:
    """The evaluated object's triangles: vertices (n x 3, world space, float32), triangles
    (m x 3, int32), attribute names, the object-space box and texture space."""

    def __init__(self, co, tris, attributes, texspace, matrix):
        m = np.array([list(r) for r in matrix], np.float64)
        co = co.reshape(-1, 3).astype(np.float64)
        self.vertices = (co @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        self.triangles = tris.reshape(-1, 3)
        self.attributes, self.texspace = attributes, texspace
        self.lo, self.hi = (co.min(axis=0), co.max(axis=0)) if len(co) else (np.zeros(3), np.zeros(3))


def _triangles(ob, matrix):
    """The evaluated object's _Mesh, or None where it has no mesh."""
    try:
        me = ob.to_mesh()
    except RuntimeError:  # an object type or state that gives no mesh
        return None
    try:
        if me is None:
            return None
        me.calc_loop_triangles()
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        tris = np.empty(len(me.loop_triangles) * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tris)
        attributes = {a.name for a in me.attributes}
        texspace = (tuple(me.texspace_location), tuple(me.texspace_size))
    finally:
        ob.to_mesh_clear()
    return _Mesh(co, tris, attributes, texspace, matrix)


# Object > Visibility > Ray Visibility -> the holdout's flags (which rays it ends or blocks).
RAY_VISIBILITY = (("visible_camera", "visible_camera"), ("visible_shadow", "visible_shadow"),
                  ("visible_volume_scatter", "visible_scatter"))


def export_holdout(inst):
    """A surface without a volume material, as a holdout (Nimbus does not shade surfaces: it
    ends rays, blocks light and is transparent where a camera ray sees it), or None. Its ray
    visibility (Object > Visibility) says which rays it ends; one hidden from all is left out."""
    ob = inst.object
    flags = {key: bool(getattr(ob, prop, True)) for prop, key in RAY_VISIBILITY}
    if not any(flags.values()):
        return None
    mesh = _triangles(ob, inst.matrix_world)
    if mesh is None or len(mesh.triangles) == 0:
        return None
    return {"name": inst.object.name, "vertices": mesh.vertices, "triangles": mesh.triangles,
            **{k: v for k, v in flags.items() if not v}}


def export_mesh_volume(inst, warnings):
    """The mesh domain of one object instance, or None (after saying why, where it matters).
    Objects without a volume material are not for this exporter (returns False)."""
    ob = inst.object
    mat = volume_material(ob)
    if mat is None:
        return False
    others = {s.material.name for s in ob.material_slots if s.material is not None and s.material is not mat
              and material_has_volume(s.material)}
    if others:
        warnings.add(f"object '{ob.name}' has several volume materials; Nimbus fills the whole mesh with "
                     f"'{mat.name}' (not {', '.join(sorted(others))})")
    if mat.node_tree is not None:
        from .world import _output_node
        out = _output_node(mat.node_tree, "ShaderNodeOutputMaterial")
        if out is not None and out.inputs["Surface"].is_linked:
            warnings.add(f"material '{mat.name}' on '{ob.name}' also has a surface shader, which Nimbus does not "
                         "render (it renders the volume inside the mesh, as if the surface were transparent)")
    mesh = _triangles(ob, inst.matrix_world)
    if mesh is None or len(mesh.triangles) == 0:
        warnings.add(f"object '{ob.name}' has a volume material but no faces; it renders nothing")
        return None
    fields = Fields(inst.matrix_world, mesh.texspace)
    shader = volume_shader(ob, warnings, mat, fields=fields)
    if shader is None:
        return None
    closures, _requested = shader
    for c in closures:
        for key in GRID_KEYS:
            name = c.get(key)
            if name in fields and (key != "temperature_grid" or c.get("blackbody_intensity", 0.0) > 0.0):
                continue  # (a temperature field is sampled only where blackbody emission reads it)
            if name and name in mesh.attributes:
                warnings.add(f"object '{ob.name}': Nimbus does not read mesh attribute '{name}' in a volume; "
                             "it reads as 1 throughout the mesh")
            if key in c:
                c[key] = ""
    if not closures:
        return None
    desc = {"name": ob.name, "mesh": {"vertices": mesh.vertices, "triangles": mesh.triangles}, "shader": closures}
    used = [g for g in fields if any(c.get(k) == g for c in closures for k in GRID_KEYS)]
    if used and not _add_fields(desc, ob, inst.matrix_world, mesh, {g: fields[g] for g in used}, warnings):
        return None
    return desc


def _add_fields(desc, ob, matrix, mesh, fields, warnings):
    """Sample the procedural inputs over the mesh's box into the desc's arrays (the core bounds
    them by the mesh). False after an error."""
    # Scalars first: the first is the density_array (a colour cannot be), the rest are grids.
    names = sorted(fields, key=lambda g: fields[g]["as"] == "RGBA")
    try:
        got = sample_fields([fields[g] for g in names], mesh.lo, mesh.hi, ob.name)
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        warnings.error(str(e) if isinstance(e, RuntimeError) else
                       f"could not evaluate the procedural shader of '{ob.name}': {e}")
        return False
    h, origin = got["step"], got["origin"]
    to_object = np.diag([h, h, h, 1.0])
    to_object[:3, 3] = origin
    m = np.array([list(r) for r in matrix], np.float64) @ to_object
    arrays = dict(zip(names, got["arrays"]))
    if fields[names[0]]["as"] != "RGBA":
        desc["grid"] = names[0]
        desc["density_array"] = arrays.pop(names[0])
    if arrays:
        desc["grids"] = arrays
    desc["index_to_world"] = m.tolist()
    shape = "x".join(map(str, got["shape"]))
    err = max(got["errors"])
    what = ", ".join(f"'{g}'" for g in names)
    if err > got["target"]:
        warnings.add(f"object '{ob.name}': procedural {what} sampled at the size limit, {shape} points "
                     f"{h:.3g} apart, where linear interpolation still differs from the shader by "
                     f"{err:.1%} of its mean value (target {got['target']:.0%}): the texture's finest "
                     "detail is smoothed; lower its Detail or Scale for an exact match")
    else:
        warnings.add(f"object '{ob.name}': procedural {what} sampled with Blender's nodes at {shape} points "
                     f"{h:.3g} apart (interpolation error {err:.2%} of the mean value)", "INFO")
    return True
