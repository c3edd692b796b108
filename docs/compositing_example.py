"""Makes docs/compositing.png: a Nimbus volume layer over a Cycles surface layer (README).

    .venv/bin/python docs/compositing_example.py

One .blend (a fog sphere over a ground plane, a box in front, sun and sky) is
rendered twice through the CLI: by Nimbus with Film > Transparent (the meshes are holdouts
for Nimbus, so its layer holds the volume only, alpha = 1 - transmittance), and by Cycles with
the cloud hidden from the camera (it still casts its shadow). The layers are merged with the
"over" operator of premultiplied colour, as the compositor's Alpha Over node does:
out = nimbus + (1 - nimbus.alpha) x cycles. The picture shows the two layers and the result.
"""
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
SCENE = r'''
import math, bpy, sys
import nimbus
nimbus.register()
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
cam.location, cam.rotation_euler = (0.0, -5.6, 1.0), (math.radians(84), 0.0, 0.0)
cam.data.lens = 40
scene.collection.objects.link(cam)
scene.camera = cam
sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
sun.data.energy, sun.data.angle = 4.0, math.radians(3.0)
sun.rotation_euler = (0.7, 0.3, 0.9)
scene.collection.objects.link(sun)
world = bpy.data.worlds.new("Sky")
world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.35, 0.5, 0.8, 1.0)
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
scene.world = world

def material(name, volume=False, color=(0.8, 0.8, 0.8)):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    out = next(n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    bsdf = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
    if volume:
        tree.nodes.remove(bsdf)
        pv = tree.nodes.new("ShaderNodeVolumePrincipled")
        pv.inputs["Density"].default_value = 3.0
        pv.inputs["Color"].default_value = (0.95, 0.95, 0.95, 1.0)
        pv.inputs["Anisotropy"].default_value = 0.4
        tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    else:
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    return mat

bpy.ops.mesh.primitive_ico_sphere_add(radius=1.0, subdivisions=4, location=(0.3, 0.9, 1.05))
cloud = bpy.context.object
cloud.name = "Cloud"
cloud.data.materials.append(material("Cloud", volume=True))
bpy.ops.mesh.primitive_plane_add(size=20.0, location=(0.0, 0.0, -0.2))
bpy.context.object.data.materials.append(material("Ground", color=(0.5, 0.45, 0.35)))
bpy.ops.mesh.primitive_cube_add(size=0.9, location=(-0.9, -0.6, 0.25), rotation=(0.0, 0.0, 0.6))
bpy.context.object.data.materials.append(material("Box", color=(0.7, 0.15, 0.1)))
scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 320, 180, 100
scene.render.film_transparent = True
scene.cycles.volume_bounces = scene.cycles.max_bounces = scene.nimbus.max_bounces = 8
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-2])
cloud.visible_camera = False  # the Cycles layer: surfaces, and the cloud's shadow on them
scene.render.film_transparent = False
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[-1])
'''


def read_rgba(path):
    import OpenEXR
    with OpenEXR.File(str(path)) as f:
        return np.array(f.parts[0].channels["RGBA"].pixels, dtype=np.float64)


def to_srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def main():
    tmp = Path(tempfile.mkdtemp(prefix="nimbus_compositing_"))
    env = dict(os.environ, PYTHONPATH=str(ROOT / "addon"))
    volume_blend, surface_blend = tmp / "volume.blend", tmp / "surface.blend"
    subprocess.run([PY, "-c", SCENE, str(volume_blend), str(surface_blend)], check=True, env=env)
    layers = {}
    for engine, blend in (("nimbus", volume_blend), ("cycles", surface_blend)):
        out = tmp / f"{engine}.exr"
        subprocess.run([PY, "-m", "nimbus.cli", "render", str(blend), "--engine", engine, "--spp", "256",
                        "--out", str(out)], check=True, env=env)
        layers[engine] = read_rgba(out)
    vol, surf = layers["nimbus"], layers["cycles"]
    comp = vol[..., :3] + (1.0 - vol[..., 3:4]) * surf[..., :3]
    # The volume layer over a checkerboard (its transparency), the surface layer, the result.
    h, w = vol.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    checker = np.where(((yy // 12 + xx // 12) % 2) == 0, 0.25, 0.12)[..., None]
    vol_shown = vol[..., :3] + (1.0 - vol[..., 3:4]) * checker
    gap = np.ones((h, 6, 3))
    strip = np.concatenate([vol_shown, gap, surf[..., :3], gap, comp], axis=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.imsave(ROOT / "docs" / "compositing.png", to_srgb(strip))
    print("wrote", ROOT / "docs" / "compositing.png")


if __name__ == "__main__":
    main()
