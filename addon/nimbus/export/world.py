"""World: a constant background (Background node colour x strength), or an
equirectangular Environment Texture feeding the Background colour; and the World's
Volume output, a homogeneous medium filling all space."""
import numpy as np

from .common import rgb


def _output_node(tree, kind):
    outputs = [n for n in tree.nodes if n.bl_idname == kind]
    for n in outputs:
        if getattr(n, "is_active_output", False) and getattr(n, "target", "ALL") in ("ALL", "CYCLES"):
            return n
    return outputs[0] if outputs else None


def export_world(scene, warnings):
    out = _background(scene, warnings)
    volume = _world_volume(scene.world, warnings)
    if volume:
        out["volume"] = volume
    return out


def _world_volume(world, warnings):
    """The closures of the World Output's Volume input, without grids (Cycles reads no volume
    attributes in the world), or None."""
    if world is None or world.node_tree is None:
        return None
    out = _output_node(world.node_tree, "ShaderNodeOutputWorld")
    if out is None or "Volume" not in out.inputs or not out.inputs["Volume"].is_linked:
        return None
    from .materials import _Graph, _source  # (materials imports this module)
    graph = _Graph(world, None, warnings, label="world")
    closures = graph.closures(_source(out.inputs["Volume"].links[0])[0], 1.0)
    for c in closures:
        for key in ("grid", "temperature_grid", "color_grid"):
            if key in c:
                c[key] = ""
    return closures or None


def _background(scene, warnings):
    world = scene.world
    if world is None:
        return {"color": (0.0, 0.0, 0.0)}
    tree = world.node_tree
    if tree is None:
        return {"color": rgb(world.color)}
    out = _output_node(tree, "ShaderNodeOutputWorld")
    if out is None or not out.inputs["Surface"].is_linked:
        return {"color": (0.0, 0.0, 0.0)}
    node = out.inputs["Surface"].links[0].from_node
    if node.bl_idname != "ShaderNodeBackground":
        warnings.add(f"world '{world.name}': node '{node.name}' ({node.bl_label}) is not supported; "
                     "the world is rendered black")
        return {"color": (0.0, 0.0, 0.0)}
    strength = float(node.inputs["Strength"].default_value)
    if node.inputs["Strength"].is_linked:
        warnings.add(f"world '{world.name}': input 'Strength' of '{node.name}' is connected; "
                      "Nimbus uses its unconnected value")
    color_in = node.inputs["Color"]
    if color_in.is_linked:
        src = color_in.links[0].from_node
        if src.bl_idname == "ShaderNodeTexEnvironment":
            env = _environment(world, src, warnings)
            if env is not None:
                return {"color": (0.0, 0.0, 0.0), "environment": env, "strength": strength}
            return {"color": (0.0, 0.0, 0.0)}
        warnings.add(f"world '{world.name}': the Background colour comes from '{src.name}' ({src.bl_label}), "
                     "which Nimbus does not evaluate; it uses the unconnected colour")
    color = rgb(color_in.default_value)
    return {"color": tuple(c * strength for c in color)}


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _environment(world, node, warnings):
    """The image as a height x width x 3 float array, bottom row first (Blender's order), in
    scene linear; None (with a warning) when it cannot be used."""
    image = node.image
    name = f"world '{world.name}': Environment Texture '{node.name}'"
    if image is None:
        warnings.add(f"{name} has no image; the world is rendered black")
        return None
    if node.projection != "EQUIRECTANGULAR":
        warnings.add(f"{name} uses {node.projection.lower().replace('_', ' ')} projection; Nimbus reads it as "
                     "equirectangular")
    if node.inputs["Vector"].is_linked:
        warnings.add(f"{name}: its Vector input is connected (a mapping); Nimbus uses the view direction")
    w, h = image.size
    if w == 0 or h == 0 or not image.has_data and not image.pixels:
        warnings.error(f"{name}: image '{image.name}' cannot be read ({image.filepath or 'no file'})")
        return None
    px = np.empty(w * h * image.channels, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(h, w, image.channels)
    rgb_px = px[..., :3] if image.channels >= 3 else np.repeat(px[..., :1], 3, axis=2)
    space = image.colorspace_settings.name
    if not image.is_float and space == "sRGB":
        rgb_px = _srgb_to_linear(rgb_px)  # byte images are stored display-encoded
    elif space not in ("Linear Rec.709", "Non-Color", "sRGB", "Linear", "Raw"):
        warnings.add(f"{name}: image colour space '{space}' is read as linear Rec.709")
    return np.ascontiguousarray(rgb_px, dtype=np.float32)
