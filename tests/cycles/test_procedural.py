"""Procedural density: a Noise Texture (with Mapping and Texture Coordinate) through a Color
Ramp and Math into a Principled Volume in a cube, the classic procedural cloud, and beside
it a second noise on Generated coordinates with a colour from a Gradient Texture. Cycles
evaluates the shader at each point; Nimbus samples the same nodes into a grid with Blender's
Geometry Nodes (export/procedural.py). The same statistical agreement as test_sources."""
from conftest import render_cli, summary
from test_sources import assert_agree, make_blend, render_pair

CLOUD = """
    bpy.ops.mesh.primitive_cube_add(size=1.6, rotation=(0.2, 0.3, 0.1))
    ob = bpy.context.object
    mat = principled("Cloud", 1.0, color=(0.9, 0.85, 0.8), anisotropy=0.3)
    tree = mat.node_tree
    pv = tree.nodes["Principled Volume"]
    coord = tree.nodes.new("ShaderNodeTexCoord")
    mapping = tree.nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (1.0, 1.3, 0.8)
    mapping.inputs["Rotation"].default_value = (0.0, 0.4, 0.2)
    noise = tree.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 2.5
    noise.inputs["Detail"].default_value = 3.0
    ramp = tree.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].position = 0.4
    ramp.color_ramp.elements[1].position = 0.7
    mul = tree.nodes.new("ShaderNodeMath")
    mul.operation = "MULTIPLY"
    mul.inputs[1].default_value = 6.0
    tree.links.new(coord.outputs["Object"], mapping.inputs["Vector"])
    tree.links.new(mapping.outputs["Vector"], noise.inputs["Vector"])
    tree.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    tree.links.new(ramp.outputs["Color"], mul.inputs[0])
    tree.links.new(mul.outputs["Value"], pv.inputs["Density"])
    ob.data.materials.append(mat)
    # Beside it, a second noise in a stretched cube on its Generated coordinates (the Vector
    # left unconnected), through Map Range.
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.9, 0.6, -0.5), scale=(0.5, 0.9, 0.4))
    mat = principled("Puff", 1.0, color=(0.7, 0.8, 0.9), anisotropy=0.0)
    tree = mat.node_tree
    noise = tree.nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 3.0
    noise.inputs["Detail"].default_value = 1.0
    remap = tree.nodes.new("ShaderNodeMapRange")
    remap.inputs["From Min"].default_value = 0.45
    remap.inputs["To Max"].default_value = 5.0
    tree.links.new(noise.outputs["Fac"], remap.inputs["Value"])
    tree.links.new(remap.outputs["Result"], tree.nodes["Principled Volume"].inputs["Density"])
    # Its colour from a Gradient Texture through a Color Ramp (a colour field, read as Cycles
    # reads Color: the scattering colour, and the absorption it leaves).
    grad = tree.nodes.new("ShaderNodeTexGradient")
    tint = tree.nodes.new("ShaderNodeValToRGB")
    tint.color_ramp.elements[0].color = (0.2, 0.4, 0.95, 1.0)
    tint.color_ramp.elements[1].color = (0.95, 0.6, 0.2, 1.0)
    tree.links.new(grad.outputs["Fac"], tint.inputs["Fac"])
    tree.links.new(tint.outputs["Color"], tree.nodes["Principled Volume"].inputs["Color"])
    bpy.context.object.data.materials.append(mat)
    camera_sun_sky(scene)
"""


def test_noise_clouds_match_cycles(tmp_path):
    blend = make_blend(tmp_path, CLOUD)
    cycles = render_pair(blend, "cycles", tmp_path)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "noise clouds")
