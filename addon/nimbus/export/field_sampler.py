"""Evaluates procedural fields (export/procedural.py) with Blender's own nodes, in a Blender of
its own: `blender -b --factory-startup --python field_sampler.py -- request.json`, or
`python field_sampler.py request.json` with bpy as a module.

The request names each field's node graph (shader node types, their settings, inputs and
links) and the box to cover, in the mesh's object space. Each graph is rebuilt in a Geometry
Nodes tree whose Store Named Attribute nodes evaluate it at the vertices of a point mesh: the
lattice, and the centres of a fixed random subset of its cells. Where trilinear interpolation of the lattice misses
the centres' values by more than the target (mean |error| over mean |value|), the lattice is
refined (the error of trilinear interpolation falls about as the square of the spacing) and
sampled again, up to max_points. Writes field_<i>.npy ([x][y][z] float32, [x][y][z][3] for
a colour) and result.json
beside the request."""
import json
import math
import os
import sys

import bpy
import numpy as np

# Cycles' colour -> float conversion: the luminance of linear Rec.709 (Geometry Nodes' implicit
# conversion weighs the channels differently, so it is spelled out).
LUMINANCE = (0.2126729, 0.7151522, 0.0721750)
CHECKED_CELLS = 1 << 18  # cell centres evaluated to measure the interpolation error


class Builder:
    def __init__(self, tree, position):
        self.tree, self.position = tree, position
        self.built = {}

    def node(self, kind, **props):
        n = self.tree.nodes.new(kind)
        for k, v in props.items():
            setattr(n, k, v)
        return n

    def link(self, out, inp):
        self.tree.links.new(out, inp)

    def vmath(self, op, a=None, b=None, scale=None):
        n = self.node("ShaderNodeVectorMath", operation=op)
        for i, v in enumerate((a, b)):
            if v is None:
                continue
            if isinstance(v, bpy.types.NodeSocket):
                self.link(v, n.inputs[i])
            else:
                n.inputs[i].default_value = v
        if scale is not None:
            self.link(scale, n.inputs["Scale"]) if isinstance(scale, bpy.types.NodeSocket) else \
                setattr(n.inputs["Scale"], "default_value", scale)
        return n.outputs["Value"] if op in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else n.outputs["Vector"]

    def affine(self, m):
        """The lattice position mapped by a 4x4 affine matrix (rows)."""
        sep = self.node("ShaderNodeSeparateXYZ")
        self.link(self.position, sep.inputs[0])
        acc = tuple(m[a][3] for a in range(3))
        out = None
        for j in range(3):
            col = self.vmath("SCALE", tuple(m[a][j] for a in range(3)), scale=sep.outputs[j])
            out = self.vmath("ADD", col, acc if out is None else out)
        return out

    def convert(self, out, from_type, to_type):
        if from_type == "RGBA" and to_type == "VALUE":
            return self.vmath("DOT_PRODUCT", out, LUMINANCE)
        return out  # the other implicit conversions agree with Cycles'

    def build(self, nodes, key):
        if key in self.built:
            return self.built[key]
        d = nodes[key]
        kind = d["type"]
        if kind == "COORD":
            out = {"Vector": self.affine(d["matrix"])}
            self.built[key] = out
            return out

        def src(identifier):
            """The socket feeding an input of the original node, or its constant."""
            if identifier in d["links"]:
                k, o, from_type, to_type = d["links"][identifier]
                return self.convert(self.build(nodes, k)[o], from_type, to_type)
            return d["inputs"].get(identifier)

        def feed(inp, v):
            if isinstance(v, bpy.types.NodeSocket):
                self.link(v, inp)
            elif v is not None:
                inp.default_value = v

        if kind == "ShaderNodeMapping":
            out = {"Vector": self.mapping(d["props"].get("vector_type", "POINT"), src)}
        elif kind == "ShaderNodeRGB":
            n = self.node("FunctionNodeInputColor")
            n.value = d["value"]
            out = {"Color": n.outputs[0]}
        elif kind in ("ShaderNodeSeparateColor", "ShaderNodeCombineColor"):
            n = self.node(kind.replace("ShaderNode", "FunctionNode"), mode=d["props"]["mode"])
            for inp in n.inputs:
                feed(inp, src(inp.identifier))
            out = {s.identifier: s for s in n.outputs}
        else:
            n = self.node(kind)
            for k, v in d["props"].items():
                try:
                    setattr(n, k, v)
                except (AttributeError, TypeError) as e:
                    raise SystemExit(f"field sampler: {kind}.{k}: {e}")
            if kind == "ShaderNodeValue":
                n.outputs[0].default_value = d["value"]
            if "ramp" in d:
                self.ramp(n.color_ramp, d["ramp"])
            if "curves" in d:
                self.curves(n.mapping, d["curves"])
            for inp in n.inputs:
                if inp.identifier in d["links"] or inp.identifier in d["inputs"]:
                    feed(inp, src(inp.identifier))
            out = {s.identifier: s for s in n.outputs}
        self.built[key] = out
        return out

    def mapping(self, kind, src):
        """Cycles' Mapping node: Point = T + R (S v); Texture = its inverse; Vector = R (S v);
        Normal = normalize(R (v / S))."""
        v, loc, rot, scale = (src(k) for k in ("Vector", "Location", "Rotation", "Scale"))
        v = v if v is not None else (0.0, 0.0, 0.0)
        rot = rot if rot is not None else (0.0, 0.0, 0.0)

        def rotate(x, invert=False):
            n = self.node("ShaderNodeVectorRotate", rotation_type="EULER_XYZ", invert=invert)
            for inp, val in ((n.inputs["Vector"], x), (n.inputs["Rotation"], rot)):
                self.link(val, inp) if isinstance(val, bpy.types.NodeSocket) else setattr(inp, "default_value", val)
            n.inputs["Center"].default_value = (0.0, 0.0, 0.0)
            return n.outputs[0]

        if kind == "TEXTURE":
            x = self.vmath("SUBTRACT", v, loc if loc is not None else (0.0, 0.0, 0.0))
            return self.vmath("DIVIDE", rotate(x, invert=True), scale if scale is not None else (1.0, 1.0, 1.0))
        if kind == "NORMAL":
            x = self.vmath("DIVIDE", v, scale if scale is not None else (1.0, 1.0, 1.0))
            return self.vmath("NORMALIZE", rotate(x))
        x = rotate(self.vmath("MULTIPLY", v, scale if scale is not None else (1.0, 1.0, 1.0)))
        if kind == "VECTOR":
            return x
        return self.vmath("ADD", x, loc if loc is not None else (0.0, 0.0, 0.0))

    @staticmethod
    def ramp(r, d):
        r.interpolation, r.color_mode, r.hue_interpolation = d["interpolation"], d["color_mode"], d["hue_interpolation"]
        while len(r.elements) > len(d["elements"]):
            r.elements.remove(r.elements[-1])
        while len(r.elements) < len(d["elements"]):
            r.elements.new(0.5)
        # Positions first in order (elements keep themselves sorted), then colours.
        for e, (pos, _) in zip(r.elements, sorted(d["elements"], key=lambda x: x[0])):
            e.position = pos
        for e, (_, col) in zip(r.elements, sorted(d["elements"], key=lambda x: x[0])):
            e.color = col

    @staticmethod
    def curves(m, d):
        m.extend, m.use_clip = d["extend"], d["use_clip"]
        m.clip_min_x, m.clip_min_y, m.clip_max_x, m.clip_max_y = d["clip"]
        for c, pts in zip(m.curves, d["curves"]):
            while len(c.points) > len(pts):
                c.points.remove(c.points[-1])
            while len(c.points) < len(pts):
                c.points.new(0.5, 0.5)
            for p, (x, y, handle) in zip(c.points, pts):
                p.location = (x, y)
                p.handle_type = handle
        m.update()


def build_tree(fields):
    tree = bpy.data.node_groups.new("nimbus_fields", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin, gout = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    b = Builder(tree, tree.nodes.new("GeometryNodeInputPosition").outputs[0])
    geometry = gin.outputs[0]
    for i, f in enumerate(fields):
        key, ident, from_type = f["output"]
        value = b.convert(b.build(f["nodes"], key)[ident], from_type, f["as"])
        store = b.node("GeometryNodeStoreNamedAttribute", data_type="FLOAT" if f["as"] == "VALUE" else "FLOAT_VECTOR",
                       domain="POINT")
        store.inputs["Name"].default_value = f"field_{i}"
        b.link(geometry, store.inputs["Geometry"])
        b.link(value, store.inputs["Value"])
        geometry = store.outputs[0]
    b.link(geometry, gout.inputs[0])
    return tree


def lattice(lo, hi, n_long):
    """Isotropic lattice over [lo, hi] with n_long cells along the longest side, one point
    beyond the box on every side (so interpolation inside never meets the background)."""
    ext = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 1e-9)
    h = float(ext.max()) / n_long
    n = np.ceil(ext / h).astype(int) + 3
    origin = (np.asarray(lo, float) + np.asarray(hi, float)) / 2 - (n - 1) / 2 * h
    return origin, h, n


def evaluate(tree, points, count):
    me = bpy.data.meshes.new("nimbus_points")
    me.vertices.add(len(points))
    me.vertices.foreach_set("co", points.astype(np.float32).ravel())
    ob = bpy.data.objects.new("nimbus_points", me)
    bpy.context.scene.collection.objects.link(ob)
    mod = ob.modifiers.new("fields", "NODES")
    mod.node_group = tree
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    out = []
    for i in range(count):
        attr = ev.attributes[f"field_{i}"]
        vector = attr.data_type == "FLOAT_VECTOR"
        a = np.empty(len(points) * (3 if vector else 1), np.float32)
        attr.data.foreach_get("vector" if vector else "value", a)
        out.append(a.reshape(len(points), 3) if vector else a)
    bpy.data.objects.remove(ob)
    bpy.data.meshes.remove(me)
    return out


def sample(tree, fields, lo, hi, n_long):
    origin, h, n = lattice(lo, hi, n_long)
    axes = [origin[a] + h * np.arange(n[a]) for a in range(3)]
    centres = [x[:-1] + h / 2 for x in axes]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # The error is a mean: a fixed random subset of the cells' centres measures it well enough.
    cells = np.random.default_rng(1).choice(int(np.prod(n - 1)), size=min(CHECKED_CELLS, int(np.prod(n - 1))),
                                            replace=False)
    ci = np.stack(np.unravel_index(cells, tuple(n - 1)), -1)
    mid = origin + (ci + 0.5) * h
    values = evaluate(tree, np.concatenate([grid, mid]), len(fields))
    arrays, errors = [], []
    for f, v in zip(fields, values):
        if f["as"] == "VALUE":
            v = np.maximum(v, 0.0)  # a density or temperature: Cycles clamps the evaluated value at 0
        a = v[:len(grid)].reshape(tuple(n) + v.shape[1:])  # (a colour: [x][y][z][3])
        # Trilinear interpolation at a cell's centre: the mean of its eight corners.
        pred = sum(a[ci[:, 0] + i, ci[:, 1] + j, ci[:, 2] + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)) / 8
        scale = max(float(np.abs(a).mean()), 1e-12)
        errors.append(float(np.abs(pred - v[len(grid):]).mean()) / scale)
        arrays.append(np.ascontiguousarray(a, np.float32))
    return arrays, errors, origin, h, n


def main():
    path = sys.argv[sys.argv.index("--") + 1] if "--" in sys.argv else sys.argv[-1]
    with open(path) as f:
        req = json.load(f)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    tree = build_tree(req["fields"])
    lo, hi, target, cap = req["lo"], req["hi"], req["target"], req["max_points"]

    def points(n_long):
        return int(np.prod(lattice(lo, hi, n_long)[2]))

    n_long = 32
    arrays, errors, origin, h, n = sample(tree, req["fields"], lo, hi, n_long)
    while max(errors) > target:
        # Second order: the error falls as the spacing squared (a little more, to land under).
        want = int(math.ceil(n_long * min(4.0, max(1.25, 1.1 * math.sqrt(max(errors) / target)))))
        while want > n_long and points(want) > cap:
            want = int(want * 0.9)
        if want <= n_long:
            break  # at the cap: the caller reports the error
        n_long = want
        arrays, errors, origin, h, n = sample(tree, req["fields"], lo, hi, n_long)
    out_dir = os.path.dirname(path)
    for i, a in enumerate(arrays):
        np.save(os.path.join(out_dir, f"field_{i}.npy"), a)
    with open(os.path.join(out_dir, "result.json"), "w") as f:
        json.dump({"origin": [float(x) for x in origin], "step": h, "shape": [int(x) for x in n],
                   "errors": errors, "target": target}, f)


if __name__ == "__main__":
    main()
