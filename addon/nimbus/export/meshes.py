"""Mesh objects with a volume material: mesh domains. The medium fills the inside of the
evaluated mesh (Cycles' volume stack over a closed mesh); the core finds the inside along
each ray with Embree. A mesh has no grids, so every closure fills the mesh (a missing
attribute reads as 1 in Cycles), and the object's scale does not rescale density (Cycles'
object density factor applies to Volume objects only)."""
import numpy as np

from .materials import material_has_volume, volume_shader

# Object types Blender evaluates to a mesh, as Cycles renders them.
MESH_TYPES = ("MESH", "CURVE", "SURFACE", "META", "FONT")
GRID_KEYS = ("grid", "temperature_grid", "color_grid")


def volume_material(ob):
    """The first material on the object with a volume shader (None: not a mesh domain)."""
    for slot in ob.material_slots:
        if slot.material is not None and material_has_volume(slot.material):
            return slot.material
    return None


def _triangles(ob, matrix):
    """(vertices n x 3 in world space, triangles m x 3, the mesh's attribute names), float32 /
    int32, of the evaluated object; Nones where it has no mesh."""
    try:
        me = ob.to_mesh()
    except RuntimeError:  # an object type or state that gives no mesh
        return None, None, None
    try:
        if me is None:
            return None, None, None
        me.calc_loop_triangles()
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        tris = np.empty(len(me.loop_triangles) * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tris)
        attributes = {a.name for a in me.attributes}
    finally:
        ob.to_mesh_clear()
    m = np.array([list(r) for r in matrix], np.float64)
    world = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return world.astype(np.float32), tris.reshape(-1, 3), attributes


def export_holdout(inst):
    """A surface without a volume material, as a holdout (Nimbus does not shade surfaces: it
    ends rays, blocks light and is transparent where a camera ray sees it), or None. An object
    hidden from camera, shadow and volume rays alike (Object > Visibility) is left out."""
    ob = inst.object
    if not any(getattr(ob, k, True) for k in ("visible_camera", "visible_shadow", "visible_volume_scatter")):
        return None
    verts, tris, _ = _triangles(ob, inst.matrix_world)
    if verts is None or len(tris) == 0:
        return None
    return {"name": inst.object.name, "vertices": verts, "triangles": tris}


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
    shader = volume_shader(ob, warnings, mat)
    if shader is None:
        return None
    closures, _requested = shader
    got = _triangles(ob, inst.matrix_world)
    if got[0] is None or len(got[1]) == 0:
        warnings.add(f"object '{ob.name}' has a volume material but no faces; it renders nothing")
        return None
    verts, tris, attributes = got
    for c in closures:
        for key in GRID_KEYS:
            name = c.get(key)
            if name and name in attributes:
                warnings.add(f"object '{ob.name}': Nimbus does not read mesh attribute '{name}' in a volume; "
                             "it reads as 1 throughout the mesh")
            if key in c:
                c[key] = ""
    if not closures:
        return None
    return {"name": ob.name, "mesh": {"vertices": verts, "triangles": tris}, "shader": closures}
