"""Volume emission against Cycles: blackbody from a temperature grid, and a
node graph (Add/Mix Shader, Volume Scatter/Absorption/Emission, Attribute x
Math into Density)."""
import numpy as np
from helpers import compare, make_blend, render

SPP = 1024


def test_blackbody_from_temperature_grid(tmp_path):
    blend = make_blend(tmp_path, """
        dens = blob(32)
        temp = blob(32, radius=0.6, soft=0.15)     # hot core, steep rim (T^4 is far from linear there)
        write_vdb("fire.vdb", {"density": dens, "temperature": temp}, 0.05)
        mat = principled("Fire", Density=3.0, Color=(0.6, 0.6, 0.6), Blackbody_Intensity=1.0,
                         Blackbody_Tint=(1.0, 0.9, 0.8), Temperature=3500.0)
        volume_object("Fire", "//fire.vdb", mat)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=1.8)
        light("SUN", rotation=(0.6, 0.2, 0.8), energy=1.0)
        world((0.1, 0.1, 0.15))
    """)
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, proc = render(blend, "nimbus", SPP, tmp_path)
    assert "not rendered" not in proc.stdout
    # Fire must dominate: the centre is red, unlike the sun- and sky-lit rim.
    c = cyc[12:20, 12:20].mean(axis=(0, 1))
    assert c[0] > 0.2 and c[0] > 2.5 * c[2], c
    compare(nim, cyc)


def test_node_graph_emission_scatter_absorption(tmp_path):
    blend = make_blend(tmp_path, """
        write_vdb("smoke.vdb", {"density": blob(28), "heat": blob(28, radius=0.5)}, 0.06)
        mat, tree, out = material("Graph")
        attr = tree.nodes.new("ShaderNodeAttribute"); attr.attribute_name = "density"
        mul = tree.nodes.new("ShaderNodeMath"); mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = 4.0
        tree.links.new(attr.outputs["Fac"], mul.inputs[0])
        sca = tree.nodes.new("ShaderNodeVolumeScatter")
        sca.inputs["Color"].default_value = (0.9, 0.7, 0.5, 1)
        sca.inputs["Anisotropy"].default_value = 0.4
        tree.links.new(mul.outputs[0], sca.inputs["Density"])
        ab = tree.nodes.new("ShaderNodeVolumeAbsorption")
        ab.inputs["Color"].default_value = (0.5, 0.8, 0.9, 1)
        tree.links.new(attr.outputs["Fac"], ab.inputs["Density"])
        add = tree.nodes.new("ShaderNodeAddShader")
        tree.links.new(sca.outputs[0], add.inputs[0]); tree.links.new(ab.outputs[0], add.inputs[1])
        em = tree.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (0.2, 0.5, 1.0, 1); em.inputs["Strength"].default_value = 0.6
        mix = tree.nodes.new("ShaderNodeMixShader"); mix.inputs[0].default_value = 0.3
        tree.links.new(add.outputs[0], mix.inputs[1]); tree.links.new(em.outputs[0], mix.inputs[2])
        tree.links.new(mix.outputs[0], out.inputs["Volume"])
        ob = volume_object("Smoke", "//smoke.vdb", mat)
        ob.scale = (1.2, 0.8, 1.0)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=2.2)
        light("SUN", rotation=(0.7, -0.3, 0.5), energy=2.0)
        world((0.05, 0.05, 0.05))
    """)
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, proc = render(blend, "nimbus", SPP, tmp_path)
    assert "does not evaluate" not in proc.stdout and "not a volume shader" not in proc.stdout, proc.stdout
    # The emission fills the volume's box (Cycles' domain), not only the density.
    corner = cyc[3:5, 3:5].mean(axis=(0, 1))
    assert corner[2] > 0.02, corner
    compare(nim, cyc)


def test_color_attribute_matches_cycles(tmp_path):
    # Principled Volume's Color Attribute from a vector grid: the albedo varies across the blob.
    blend = make_blend(tmp_path, """
        n = 32
        x = np.linspace(-1, 1, n)
        X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
        col = np.stack([0.5 + 0.5 * X, 0.6 + 0.3 * Z, 1.0 - 0.6 * np.abs(X)], axis=-1).clip(0, 1).astype(np.float32)
        write_vdb("col.vdb", {"density": blob(n), "color": col}, 0.05)
        mat = principled("Coloured", Density=5.0, Color=(0.95, 0.9, 0.85), Absorption_Color=(0.2, 0.1, 0.05),
                         Color_Attribute="color")
        volume_object("Blob", "//col.vdb", mat)
        camera(location=(0, -4, 0), type="ORTHO", ortho_scale=1.8)
        light("SUN", rotation=(0.6, 0.2, 0.8), energy=3.0)
        world((0.3, 0.35, 0.4))
    """)
    cyc, _ = render(blend, "cycles", SPP, tmp_path)
    nim, proc = render(blend, "nimbus", SPP, tmp_path)
    assert "Color Attribute" not in proc.stdout, proc.stdout
    # The colour grid shows: left (X < 0) and right halves have different hues.
    left, right = cyc[:, :14].mean(axis=(0, 1)), cyc[:, 18:].mean(axis=(0, 1))
    assert abs(left[0] / left[2] - right[0] / right[2]) > 0.05, (left, right)
    compare(nim, cyc)
