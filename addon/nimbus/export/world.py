"""World: a constant background (Background node colour x strength)."""
from .common import rgb


def _output_node(tree, kind):
    outputs = [n for n in tree.nodes if n.bl_idname == kind]
    for n in outputs:
        if getattr(n, "is_active_output", False) and getattr(n, "target", "ALL") in ("ALL", "CYCLES"):
            return n
    return outputs[0] if outputs else None


def export_world(scene, warnings):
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
    for sock in ("Color", "Strength"):
        if node.inputs[sock].is_linked:
            warnings.add(f"world '{world.name}': input '{sock}' of '{node.name}' is connected; "
                         "Nimbus uses its unconnected value")
    color = rgb(node.inputs["Color"].default_value)
    strength = float(node.inputs["Strength"].default_value)
    return {"color": tuple(c * strength for c in color)}
