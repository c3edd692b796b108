"""Active camera: world matrix plus Blender's own view frame, so framing
(sensor fit, shift, aspect, orthographic scale) matches Blender exactly."""
from .common import ExportError, matrix_rows


def render_resolution(scene):
    r = scene.render
    pct = r.resolution_percentage / 100.0
    return max(1, int(r.resolution_x * pct)), max(1, int(r.resolution_y * pct))


def export_camera(scene, depsgraph):
    cam_ob = scene.camera
    if cam_ob is None:
        raise ExportError("the scene has no active camera; add one and set it in Scene properties")
    cam_ob = cam_ob.evaluated_get(depsgraph)
    if cam_ob.type != "CAMERA":
        raise ExportError(f"the active camera '{cam_ob.name}' is not a camera object")
    cam = cam_ob.data
    if cam.type not in ("PERSP", "ORTHO"):
        raise ExportError(f"camera '{cam_ob.name}' is {cam.type.lower()}; Nimbus supports perspective "
                          "and orthographic cameras")
    frame = [tuple(float(c) for c in v) for v in cam.view_frame(scene=scene)]
    desc = {
        "type": cam.type,
        "matrix": matrix_rows(cam_ob.matrix_world),
        "frame": frame,  # top-right, bottom-right, bottom-left, top-left (camera space)
        "clip_start": float(cam.clip_start),
        "clip_end": float(cam.clip_end),
    }
    desc.update(depth_of_field(cam_ob, cam))
    return desc


def depth_of_field(cam_ob, cam):
    """Cycles' thin lens: radius = focal length / (2 f-stop) (1 / (2 f-stop) for orthographic
    cameras), focus distance along the view axis (to the focus object if one is set)."""
    dof = cam.dof
    if not dof.use_dof:
        return {}
    fstop = max(float(dof.aperture_fstop), 1e-5)
    radius = (1.0 if cam.type == "ORTHO" else float(cam.lens) * 1e-3) / (2.0 * fstop)
    focus = float(dof.focus_distance)
    if dof.focus_object is not None:
        m = cam_ob.matrix_world
        axis = m.col[2].xyz.normalized()
        focus = abs(axis.dot(m.translation - dof.focus_object.matrix_world.translation))
    blades = int(dof.aperture_blades)
    return {"aperture": radius, "focus_distance": max(focus, 1e-5), "blades": blades if blades >= 3 else 0,
            "rotation": float(dof.aperture_rotation), "ratio": float(dof.aperture_ratio)}
