"""Mesh domains: a mesh object with a volume material is a medium inside its surface, as in
Cycles. The same statistical agreement as test_sources (two seeds per engine, every 16x16
block mean and the image mean within 4 standard errors of the difference)."""
import numpy as np
from conftest import read_exr, render_cli, summary
from test_sources import assert_agree, make_blend, render_pair


def test_fog_box_matches_cycles(tmp_path):
    # The most common fog set-up: a cube with a Principled Volume (no surface shader),
    # rotated and scaled unevenly (a mesh's density is per world unit: the object's scale
    # does not rescale it, unlike a Volume object's in Object space).
    blend = make_blend(tmp_path, """
        bpy.ops.mesh.primitive_cube_add(size=1.0, rotation=(0.3, 0.5, 0.7), scale=(1.4, 0.9, 1.1))
        ob = bpy.context.object
        ob.data.materials.append(principled("Fog", 1.5, color=(0.9, 0.7, 0.5), anisotropy=0.3))
        camera_sun_sky(scene)
    """)
    cycles = render_pair(blend, "cycles", tmp_path)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "fog box")


def test_torus_fog_matches_cycles(tmp_path):
    # A non-convex mesh seen through its hole (rays enter and leave it twice), with the
    # camera inside a second, larger fog: a ray starts inside a mesh domain.
    blend = make_blend(tmp_path, """
        bpy.ops.mesh.primitive_torus_add(major_radius=0.8, minor_radius=0.3, rotation=(1.2, 0.0, 0.3),
                                         major_segments=24, minor_segments=12)
        bpy.context.object.data.materials.append(principled("Ring", 3.0, color=(0.8, 0.8, 0.8), anisotropy=0.0))
        bpy.ops.mesh.primitive_ico_sphere_add(radius=6.0, subdivisions=2)
        bpy.context.object.data.materials.append(principled("Haze", 0.05, color=(0.9, 0.9, 0.9), anisotropy=0.0))
        camera_sun_sky(scene)
    """)
    cycles = render_pair(blend, "cycles", tmp_path)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "torus in haze")


def test_point_light_in_a_fog_sphere_matches_cycles(tmp_path):
    # Equiangular sampling (a local light) picks points along the ray's stretch through the
    # mesh's box: those in the box's corners lie outside the sphere and must not scatter. The
    # light sits in such a corner, outside the sphere, where equiangular points crowd.
    blend = make_blend(tmp_path, """
        bpy.ops.mesh.primitive_ico_sphere_add(radius=1.0, subdivisions=3)
        bpy.context.object.data.materials.append(principled("Glow", 0.6, color=(0.9, 0.9, 0.9), anisotropy=0.2))
        camera_sun_sky(scene)
        scene.collection.objects.unlink(bpy.data.objects["Sun"])
        lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
        lamp.data.energy = 30.0
        lamp.data.shadow_soft_size = 0.25
        lamp.location = (0.8, -0.6, 0.7)
        scene.collection.objects.link(lamp)
    """)
    cycles = render_pair(blend, "cycles", tmp_path)[None]
    nimbus = render_pair(blend, "nimbus", tmp_path)[None]
    assert_agree(nimbus, cycles, "point light in a fog sphere")
