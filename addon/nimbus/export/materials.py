"""Volume shader node graphs -> closure lists for the core (Cycles' semantics).

Supported: Principled Volume, Volume Scatter, Volume Absorption, Emission,
Add Shader, Mix Shader (constant factor), and for Density an Attribute node,
a Value node or Math Multiply chains of them (the common ways to scale a grid).
In a mesh domain, Density, Temperature and a Principled Volume's Color may also come from a procedural node graph
(Noise Texture and the rest: export/procedural.py), which is sampled into a grid.
Anything else gets a warning naming the node and the nearest supported meaning.
"""
from .common import rgb
from .world import _output_node

# Principled Volume defaults: also what Cycles renders for a volume without a material.
DEFAULT_PRINCIPLED = {"type": "principled", "density": 1.0, "color": (0.5, 0.5, 0.5),
                      "absorption_color": (0.0, 0.0, 0.0), "anisotropy": 0.0, "grid": "density",
                      "temperature_grid": "temperature", "weight": 1.0}


def _material(ob):
    mat = ob.active_material
    if mat is None:
        for slot in ob.material_slots:
            if slot.material is not None:
                return slot.material
    return mat


def _source(link):
    """The node and output socket feeding a link, through reroutes."""
    node, sock = link.from_node, link.from_socket
    while node.bl_idname == "NodeReroute" and node.inputs[0].is_linked:
        link = node.inputs[0].links[0]
        node, sock = link.from_node, link.from_socket
    return node, sock


class _Graph:
    def __init__(self, mat, ob, warnings, label="material", fields=None):
        self.mat, self.ob, self.warnings, self.label = mat, ob, warnings, label
        self.requested = []  # grid names the shader requests (Cycles loads those, they make the domain)
        # A mesh domain's procedural inputs: {grid name: field description} to sample
        # (export/procedural.py), with the space its coordinates need; None elsewhere.
        self.fields = fields

    def warn(self, msg):
        self.warnings.add(f"{self.label} '{self.mat.name}': {msg}")

    def request(self, name):
        if name and name not in self.requested:
            self.requested.append(name)

    # -------------------------------------------------------- scalar inputs
    def scalar(self, node, name, field=False):
        """(constant, grid or None) for a float input: constant x grid value. With field=True,
        in a mesh domain, a procedural graph becomes a field to sample (its name as the grid)."""
        inp = node.inputs[name]
        if not inp.is_linked:
            return float(inp.default_value), None
        src, sock = _source(inp.links[0])
        got = self._scalar_node(src, sock)
        if got is None and field and self.fields is not None:
            grid = self._field(node, name)
            return (1.0, grid) if grid else (float(inp.default_value), None)
        if got is None:
            self.warn(f"input '{name}' of '{node.name}' is connected to '{src.name}' ({src.bl_label}), which "
                      "Nimbus does not evaluate; Nimbus uses its unconnected value")
            return float(inp.default_value), None
        return got

    def _field(self, node, name):
        """The grid name of a linked input's procedural field (registered to be sampled), or
        None after a warning naming what cannot be evaluated."""
        from .procedural import field_of
        desc, why = field_of(node.inputs[name], *self.fields.space)
        if desc is not None:
            grid = f"{node.name}.{name}"
            self.fields[grid] = desc
            return grid
        bad, reason = why
        self.warn(f"input '{name}' of '{node.name}' depends on '{bad.name}' ({bad.bl_label})"
                  + (f", {reason}," if reason else ",") + " which Nimbus cannot evaluate in a procedural "
                  "volume; Nimbus uses the input's unconnected value")
        return None

    def colour_field(self, node, name):
        """(colour, colour grid or None): in a mesh domain, a procedural Color becomes a colour
        field (read as Cycles' Color Attribute, with the Color itself white)."""
        inp = node.inputs[name]
        if inp.is_linked and self.fields is not None:
            grid = self._field(node, name)
            return ((1.0, 1.0, 1.0), grid) if grid else (rgb(inp.default_value), None)
        return self.color(node, name), None

    def is_field(self, grid):
        return bool(grid) and self.fields is not None and grid in self.fields

    def _scalar_node(self, node, sock):
        kind = node.bl_idname
        if kind == "ShaderNodeValue":
            return float(node.outputs[0].default_value), None
        if kind == "ShaderNodeAttribute" and node.attribute_type == "GEOMETRY" and node.attribute_name:
            if sock.name not in ("Fac", "Factor", "Color"):
                return None
            self.request(node.attribute_name)
            return 1.0, node.attribute_name
        if kind == "ShaderNodeMath" and node.operation == "MULTIPLY" and not node.use_clamp:
            value, grid = 1.0, None
            for inp in list(node.inputs)[:2]:
                if inp.is_linked:
                    got = self._scalar_node(*_source(inp.links[0]))
                    if got is None or (got[1] and grid):
                        return None  # a product of two grids is not a scaled grid
                    value *= got[0]
                    grid = grid or got[1]
                else:
                    value *= float(inp.default_value)
            return value, grid
        return None

    def color(self, node, name):
        inp = node.inputs[name]
        if inp.is_linked:
            src, _ = _source(inp.links[0])
            self.warn(f"input '{name}' of '{node.name}' is connected to '{src.name}' ({src.bl_label}); "
                      "Nimbus uses its unconnected value")
        return rgb(inp.default_value)

    # -------------------------------------------------------- closures
    def closures(self, node, weight):
        kind = node.bl_idname
        if weight <= 0.0:
            return []
        if kind == "ShaderNodeAddShader":
            return self._inputs(node, [(0, weight), (1, weight)])
        if kind == "ShaderNodeMixShader":
            fac, grid = self.scalar(node, node.inputs[0].name)
            if grid:
                self.warn(f"Mix Shader '{node.name}' has a varying factor; Nimbus uses {fac:g} everywhere")
            f = min(max(fac, 0.0), 1.0)
            return self._inputs(node, [(1, weight * (1.0 - f)), (2, weight * f)])
        if kind == "ShaderNodeVolumePrincipled":
            return [self.principled(node, weight)]
        if kind == "ShaderNodeVolumeScatter":
            phase = getattr(node, "phase", "HENYEY_GREENSTEIN")
            if phase != "HENYEY_GREENSTEIN":
                self.warn(f"'{node.name}' uses the {phase.replace('_', ' ').title()} phase function; Nimbus "
                          "renders it as Henyey-Greenstein with its Anisotropy")
            density, grid = self.scalar(node, "Density", field=True)
            g, g_grid = self.scalar(node, "Anisotropy")
            return [{"type": "scatter", "color": self.color(node, "Color"), "density": density, "grid": grid or "",
                     "anisotropy": g, "weight": weight}]
        if kind == "ShaderNodeVolumeAbsorption":
            density, grid = self.scalar(node, "Density", field=True)
            return [{"type": "absorption", "color": self.color(node, "Color"), "density": density,
                     "grid": grid or "", "weight": weight}]
        if kind == "ShaderNodeEmission":
            strength, grid = self.scalar(node, "Strength")
            if grid:
                self.warn(f"'{node.name}': emission strength from grid '{grid}' is not supported; Nimbus "
                          f"emits {strength:g} everywhere in the volume")
            return [{"type": "emission", "color": self.color(node, "Color"), "strength": strength,
                     "weight": weight}]
        self.warn(f"node '{node.name}' ({node.bl_label}) is not a volume shader Nimbus supports; rendering it as a "
                  "default Principled Volume")
        self.request("density")
        return [dict(DEFAULT_PRINCIPLED, weight=weight)]

    def _inputs(self, node, pairs):
        out = []
        for index, w in pairs:
            inp = node.inputs[index]
            if inp.is_linked:
                out += self.closures(_source(inp.links[0])[0], w)
        return out

    def principled(self, node, weight):
        density, d_grid = self.scalar(node, "Density", field=True)
        attr = node.inputs["Density Attribute"].default_value
        self.request(attr)
        grid = attr
        if self.is_field(d_grid):
            grid = d_grid  # (a mesh has no grids: its Density Attribute reads as 1)
        elif d_grid:
            if attr and attr != d_grid:
                self.warn(f"'{node.name}': Density from grid '{d_grid}' times Density Attribute '{attr}' is a "
                          f"product of two grids; Nimbus uses '{d_grid}' only")
            elif attr == d_grid:
                self.warn(f"'{node.name}': Density comes from grid '{d_grid}' and is multiplied again by the same "
                          "Density Attribute (density squared in Cycles); Nimbus uses the grid once. Clear the "
                          "Density Attribute to avoid this")
            grid = d_grid
        color_attr = node.inputs["Color Attribute"].default_value
        self.request(color_attr)
        color, c_grid = self.colour_field(node, "Color")
        if c_grid:
            color_attr = c_grid  # (a mesh has no Color Attribute to multiply it by)
        strength, s_grid = self.scalar(node, "Emission Strength")
        if s_grid:
            self.warn(f"'{node.name}': Emission Strength from grid '{s_grid}' is not supported; Nimbus uses "
                      f"{strength:g} everywhere in the volume")
        temperature, t_grid = self.scalar(node, "Temperature", field=True)
        t_attr = node.inputs["Temperature Attribute"].default_value
        self.request(t_attr)
        blackbody, _ = self.scalar(node, "Blackbody Intensity")
        g, _ = self.scalar(node, "Anisotropy")
        if self.is_field(t_grid):
            t_attr = t_grid
        elif t_grid:
            self.warn(f"'{node.name}': Temperature from grid '{t_grid}' is used as the temperature grid")
            t_attr = t_grid
        return {"type": "principled", "weight": weight, "density": density, "grid": grid or "",
                "color": color, "absorption_color": self.color(node, "Absorption Color"),
                "anisotropy": g, "emission_strength": strength, "emission_color": self.color(node, "Emission Color"),
                "blackbody_intensity": blackbody, "blackbody_tint": self.color(node, "Blackbody Tint"),
                "temperature": temperature, "temperature_grid": t_attr or "", "color_grid": color_attr or ""}


def material_has_volume(mat):
    """Whether the material's output has a volume shader linked (what makes a mesh a volume in Cycles)."""
    if mat.node_tree is None:
        return False
    out = _output_node(mat.node_tree, "ShaderNodeOutputMaterial")
    return out is not None and out.inputs["Volume"].is_linked


def volume_shader(ob, warnings, mat=None, fields=None):
    """(closures, requested grid names) for a volume object (or `mat` of a mesh domain), or None
    when it renders nothing. A mesh domain passes `fields` (a procedural.Fields), which gets
    the procedural inputs its closures name as grids."""
    mat = mat or _material(ob)
    if mat is None:
        return [dict(DEFAULT_PRINCIPLED)], ["density", "temperature"]
    tree = mat.node_tree
    if tree is None:
        warnings.add(f"material '{mat.name}' on '{ob.name}' has no shader nodes; the volume is not rendered")
        return None
    out = _output_node(tree, "ShaderNodeOutputMaterial")
    if out is None or not out.inputs["Volume"].is_linked:
        warnings.add(f"material '{mat.name}' on '{ob.name}' has no volume shader; the volume is not rendered")
        return None
    graph = _Graph(mat, ob, warnings, fields=fields)
    closures = graph.closures(_source(out.inputs["Volume"].links[0])[0], 1.0)
    return closures, graph.requested
