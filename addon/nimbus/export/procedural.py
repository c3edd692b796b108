"""Procedural density, temperature and colour in a mesh domain (Noise Texture and friends into
a Principled Volume's inputs): Blender's own nodes evaluate them into a grid.

Cycles evaluates such a shader at every point it reads. Nimbus reads grids, so the add-on
describes the node graph that feeds the input (a "field") and hands it to
`field_sampler.py`, which runs in a separate Blender (a render thread may not add data
blocks): the same node types in a Geometry Nodes tree, evaluated at the points of a
lattice over the mesh's box. Geometry Nodes shares the texture nodes' code with the shader
nodes, so the values are Blender's. The lattice is refined until trilinear interpolation
between its points is within `TARGET_ERROR` of the field at the cells' centres (measured,
not assumed), and the resolution and the error are reported.

Supported in a field: Texture Coordinate (Generated, Object, also of another object),
Geometry (Position), Mapping, Noise, Voronoi, Wave, Gradient and Magic Texture, Math,
Vector Math, Map Range, Clamp, Color Ramp, Mix, Float Curve, Separate/Combine XYZ,
Separate/Combine Color, Vector Rotate, Value and RGB. Anything else leaves the input at its
unconnected value, with a warning naming the node (as before this existed).
"""
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

from .materials import _source

# The trilinear interpolation error the lattice is refined to: the mean |interpolated - true|
# at the lattice cells' centres, over the mean |value| (1 %: far below what the agreement
# tests resolve in a block mean, where errors of both signs average out).
TARGET_ERROR = 0.01
MAX_POINTS = 1 << 23  # lattice points per mesh (2^23: 32 MB per scalar field, about 200^3)

# Node types evaluated as they are in Geometry Nodes (the same idname exists there).
SAME_NODE = {
    "ShaderNodeTexNoise", "ShaderNodeTexVoronoi", "ShaderNodeTexWave", "ShaderNodeTexGradient",
    "ShaderNodeTexMagic", "ShaderNodeMath", "ShaderNodeVectorMath", "ShaderNodeMapRange", "ShaderNodeClamp",
    "ShaderNodeValToRGB", "ShaderNodeValue", "ShaderNodeMix", "ShaderNodeSeparateXYZ", "ShaderNodeCombineXYZ",
    "ShaderNodeFloatCurve", "ShaderNodeVectorRotate",
}
# Rewritten by the sampler (no node of that idname in Geometry Nodes).
REWRITTEN = {"ShaderNodeMapping", "ShaderNodeRGB", "ShaderNodeSeparateColor", "ShaderNodeCombineColor"}
TEXTURES = {"ShaderNodeTexNoise", "ShaderNodeTexVoronoi", "ShaderNodeTexWave", "ShaderNodeTexGradient",
            "ShaderNodeTexMagic"}
_BASE_PROPS = None


def _value(v):
    try:
        return [float(x) for x in v]
    except TypeError:
        return float(v)


def _identity_mapping(node):
    """Whether a texture node's own Texture/Color Mapping (sidebar) leaves it as it is."""
    t, c = node.texture_mapping, node.color_mapping
    return (tuple(t.translation) == (0, 0, 0) and tuple(t.rotation) == (0, 0, 0) and tuple(t.scale) == (1, 1, 1)
            and not t.use_min and not t.use_max and t.mapping_x == "X" and t.mapping_y == "Y"
            and t.mapping_z == "Z" and not c.use_color_ramp and c.brightness == 1 and c.contrast == 1
            and c.saturation == 1 and c.blend_factor == 0)


def _props(node):
    global _BASE_PROPS
    import bpy
    if _BASE_PROPS is None:
        _BASE_PROPS = {p.identifier for p in bpy.types.ShaderNode.bl_rna.properties}
    out = {}
    for p in node.bl_rna.properties:
        if p.identifier in _BASE_PROPS or p.is_readonly or p.type not in ("ENUM", "BOOLEAN", "INT", "FLOAT"):
            continue
        if getattr(p, "is_array", False) or (p.type == "ENUM" and p.is_enum_flag):
            continue
        out[p.identifier] = getattr(node, p.identifier)
    return out


def _ramp(node):
    r = node.color_ramp
    return {"interpolation": r.interpolation, "color_mode": r.color_mode, "hue_interpolation": r.hue_interpolation,
            "elements": [[float(e.position), [float(x) for x in e.color]] for e in r.elements]}


def _curves(node):
    m = node.mapping
    return {"extend": m.extend, "use_clip": m.use_clip,
            "clip": [m.clip_min_x, m.clip_min_y, m.clip_max_x, m.clip_max_y],
            "curves": [[[float(p.location[0]), float(p.location[1]), p.handle_type] for p in c.points]
                       for c in m.curves]}


class FieldGraph:
    """The node graph feeding one input, as plain data for the sampler, or why it cannot be."""

    def __init__(self, ob_matrix, texspace):
        # Object space of the mesh (the lattice's space) to the coordinates nodes ask for.
        self.ob_matrix = ob_matrix  # mathutils.Matrix: object -> world
        self.texspace = texspace    # (location, size) of the mesh's texture space
        self.nodes, self.unsupported = {}, None

    def _coord(self, name, matrix):
        """A synthetic node: the lattice's object-space position mapped by an affine matrix."""
        key = f"__coord_{name}"
        self.nodes[key] = {"type": "COORD", "matrix": [list(map(float, row)) for row in matrix]}
        return [key, "Vector"]

    def _generated(self):
        # Cycles' generated coordinates inside a mesh: the texture space mapped to [0, 1]^3.
        loc, size = self.texspace
        m = [[0.0] * 4 for _ in range(4)]
        for a in range(3):
            s = 2.0 * size[a] if abs(size[a]) > 1e-12 else 1.0
            m[a][a] = 1.0 / s
            m[a][3] = (size[a] - loc[a]) / s
        m[3][3] = 1.0
        return self._coord("generated", m)

    def add(self, node, sock):
        """[node key, output identifier] for the socket, after adding what it needs; None when
        something in the graph is not supported (self.unsupported names it)."""
        kind = node.bl_idname
        if kind == "ShaderNodeTexCoord":
            if sock.identifier == "Generated":
                return self._generated()
            if sock.identifier == "Object" and node.from_instancer:
                self.unsupported = (node, "its From Instancer option")
                return None
            if sock.identifier == "Object" and node.object is None:
                return self._coord("object", [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)])
            if sock.identifier == "Object":
                return self._coord(f"object_{node.object.name}", node.object.matrix_world.inverted() @ self.ob_matrix)
            self.unsupported = (node, f"its {sock.name} output")
            return None
        if kind == "ShaderNodeNewGeometry":
            if sock.identifier == "Position":
                return self._coord("world", self.ob_matrix)
            self.unsupported = (node, f"its {sock.name} output")
            return None
        if kind not in SAME_NODE | REWRITTEN:
            self.unsupported = (node, None)
            return None
        if kind in TEXTURES and not _identity_mapping(node):
            self.unsupported = (node, "its Texture Mapping or Color Mapping (node sidebar)")
            return None
        key = node.name
        if key in self.nodes:
            return [key, sock.identifier]
        d = {"type": kind, "props": _props(node), "inputs": {}, "links": {},
             "out_types": {s.identifier: s.type for s in node.outputs}}
        self.nodes[key] = d
        if kind == "ShaderNodeValToRGB":
            d["ramp"] = _ramp(node)
        if kind == "ShaderNodeFloatCurve":
            d["curves"] = _curves(node)
        if kind == "ShaderNodeRGB":
            d["value"] = [float(x) for x in node.outputs[0].default_value]
        if kind == "ShaderNodeValue":
            d["value"] = float(node.outputs[0].default_value)
        for inp in node.inputs:
            if not inp.enabled:
                continue
            if inp.is_linked:
                src, ssock = _source(inp.links[0])
                got = self.add(src, ssock)
                if got is None:
                    return None
                d["links"][inp.identifier] = got + [ssock.type, inp.type]
            elif kind in TEXTURES and inp.identifier == "Vector":
                d["links"][inp.identifier] = self._generated() + ["VECTOR", "VECTOR"]
            elif hasattr(inp, "default_value"):
                d["inputs"][inp.identifier] = _value(inp.default_value)
        return [key, sock.identifier]


class Fields(dict):
    """A mesh domain's procedural inputs, {grid name: field description}, and the space their
    coordinates are taken in: (object -> world matrix, the mesh's texture space)."""

    def __init__(self, ob_matrix, texspace):
        super().__init__()
        self.space = (ob_matrix, texspace)


def field_of(inp, ob_matrix, texspace):
    """(field description, None) for a linked input a sampler can evaluate, else (None, (node,
    reason)) naming what is not supported."""
    src, sock = _source(inp.links[0])
    g = FieldGraph(ob_matrix, texspace)
    out = g.add(src, sock)
    if out is None:
        return None, g.unsupported
    return {"nodes": g.nodes, "output": out + [sock.type], "as": inp.type}, None


# ---------------------------------------------------------------- sampling

_CACHE = {}  # request digest -> result (the viewport re-exports on every edit; fields rarely change)
# Results on disk too, for the next process that asks the same (each render of a farm's sample
# ranges, each frame of an animation, the next CLI render): keyed by the request, Blender's
# version and the sampler's source, so a change to either samples again.
# One folder per user (0700), used only when it is the user's own.
DISK_CACHE = os.path.join(tempfile.gettempdir(), f"nimbus_fields_{os.getuid()}" if hasattr(os, "getuid")
                          else "nimbus_fields")
DISK_CACHE_ENTRIES = 16


def _disk_cache_ok():
    try:
        os.makedirs(DISK_CACHE, mode=0o700, exist_ok=True)
        st = os.stat(DISK_CACHE)
        return not hasattr(os, "getuid") or (st.st_uid == os.getuid() and not st.st_mode & 0o022)
    except OSError:
        return False


def _disk_key(text):
    import bpy
    with open(os.path.join(os.path.dirname(__file__), "field_sampler.py"), "rb") as f:
        sampler = f.read()
    h = hashlib.sha1(text.encode())
    h.update(bpy.app.version_string.encode())
    h.update(sampler)
    return h.hexdigest()


def _disk_load(key, n):
    folder = os.path.join(DISK_CACHE, key)
    if not _disk_cache_ok():
        return None
    try:
        with open(os.path.join(folder, "result.json")) as f:
            result = json.load(f)
        result["arrays"] = [np.load(os.path.join(folder, f"field_{i}.npy")) for i in range(n)]
        os.utime(folder)  # (recently used: pruned last)
        return result
    except (OSError, ValueError):
        return None


def _disk_store(key, tmp):
    """Move a finished sampling folder into the cache (another process may have stored the same
    key first: then its copy stays), keeping the most recently used entries."""
    if not _disk_cache_ok():
        return
    try:
        staged = tempfile.mkdtemp(prefix=".staging_", dir=DISK_CACHE)
        for name in os.listdir(tmp):
            if name != "request.json":
                shutil.move(os.path.join(tmp, name), os.path.join(staged, name))
        try:
            os.rename(staged, os.path.join(DISK_CACHE, key))
        except OSError:
            shutil.rmtree(staged, ignore_errors=True)
        entries = sorted((e for e in os.scandir(DISK_CACHE) if e.is_dir() and not e.name.startswith(".")),
                         key=lambda e: e.stat().st_mtime, reverse=True)
        for e in entries[DISK_CACHE_ENTRIES:]:
            shutil.rmtree(e.path, ignore_errors=True)
    except OSError:
        pass  # a cache that cannot be written only costs the next process a resampling


def _command(script, request):
    import bpy
    exe = getattr(bpy.app, "binary_path", "")
    if exe and os.path.basename(exe).lower().startswith("blender"):
        return [exe, "--background", "--factory-startup", "--python-exit-code", "1", "--python", script, "--",
                request]
    return [sys.executable, script, request]  # bpy as a Python module


def sample_fields(fields, lo, hi, name):
    """Evaluate the fields on one lattice over the box [lo, hi] (object space). Returns
    {"arrays": [n x m x k float32 per field], "origin", "step", "errors", "points"}; raises
    RuntimeError with the sampler's message."""
    request = {"fields": fields, "lo": [float(x) for x in lo], "hi": [float(x) for x in hi],
               "target": TARGET_ERROR, "max_points": MAX_POINTS}
    text = json.dumps(request, sort_keys=True)
    digest = hashlib.sha1(text.encode()).hexdigest()
    if digest in _CACHE:
        return _CACHE[digest]
    key = _disk_key(text)
    result = _disk_load(key, len(fields))
    if result is not None:
        _CACHE[digest] = result
        return result
    with tempfile.TemporaryDirectory(prefix="nimbus_field_") as tmp:
        req = os.path.join(tmp, "request.json")
        with open(req, "w") as f:
            f.write(text)
        script = os.path.join(os.path.dirname(__file__), "field_sampler.py")
        proc = subprocess.run(_command(script, req), capture_output=True, text=True, timeout=1800)
        result_path = os.path.join(tmp, "result.json")
        if proc.returncode != 0 or not os.path.isfile(result_path):
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            raise RuntimeError(f"could not evaluate the procedural shader of '{name}' with Blender's nodes: "
                               + (" / ".join(tail) or f"exit status {proc.returncode}"))
        with open(result_path) as f:
            result = json.load(f)
        result["arrays"] = [np.load(os.path.join(tmp, f"field_{i}.npy")) for i in range(len(fields))]
        _disk_store(key, tmp)
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[digest] = result
    return result
