"""The World's Volume output: a homogeneous medium filling all space, as Cycles renders it
(the same statistical agreement as test_sources). In Cycles a ray that meets nothing is
tracked through the world volume to infinity, so the background and the sun are hidden
wherever the medium has extinction: the local lights light the haze."""
from test_sources import assert_agree, make_blend, render_pair


def test_world_volume_with_a_sun_and_a_spot_matches_cycles(tmp_path):
    # Haze in the world, a sun (which it hides, as in Cycles), a point light and a spot light
    # in the haze, and a fog cube inside it (the two media add where they overlap).
    blend = make_blend(tmp_path, """
        camera_sun_sky(scene)
        world = scene.world
        pv = world.node_tree.nodes.new("ShaderNodeVolumePrincipled")
        pv.inputs["Density"].default_value = 0.15
        pv.inputs["Color"].default_value = (0.8, 0.85, 0.9, 1.0)
        pv.inputs["Anisotropy"].default_value = 0.4
        out = world.node_tree.nodes["World Output"]
        world.node_tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
        spot = bpy.data.objects.new("Spot", bpy.data.lights.new("Spot", "SPOT"))
        spot.data.energy = 1500.0
        spot.data.spot_size = 0.9
        spot.data.shadow_soft_size = 0.2
        spot.location = (1.5, 1.0, 2.5)
        from mathutils import Vector
        spot.rotation_euler = (Vector((0.0, 0.0, 0.0)) - spot.location).to_track_quat("-Z", "Y").to_euler()
        scene.collection.objects.link(spot)
        lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
        lamp.data.energy = 150.0
        lamp.data.shadow_soft_size = 0.4
        lamp.location = (-1.2, -1.5, 0.8)
        scene.collection.objects.link(lamp)
        bpy.ops.mesh.primitive_cube_add(size=0.8, location=(0.3, 0.5, -0.2), rotation=(0.2, 0.4, 0.1))
        bpy.context.object.data.materials.append(principled("Fog", 1.0, color=(0.9, 0.6, 0.4), anisotropy=0.0))
    """)
    # (Twice the usual samples: three lights in a haze are noisy in both engines.)
    cycles = render_pair(blend, "cycles", tmp_path, spp=1024)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path, spp=1024)[None]
    assert_agree(nimbus, cycles, "world volume")
