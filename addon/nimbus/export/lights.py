"""Lights with Cycles' conventions: emitted power = colour x energy x 2^exposure
(x the blackbody colour when Use Temperature is on; the light's Volume factor
scales only what volumes receive); a sun's strength is irradiance and its angle the angular diameter;
point and spot lights are disks (soft falloff) or spheres of radius
shadow_soft_size; area lights emit from their -Z face."""
import math

from .common import matrix_rows


def _power(light):
    scale = float(light.energy) * 2.0 ** float(getattr(light, "exposure", 0.0))
    color = [float(c) for c in light.color]
    if getattr(light, "use_temperature", False):
        color = [c * float(t) for c, t in zip(color, light.temperature_color)]
    return tuple(c * scale for c in color)


def _column(m, j):
    return tuple(float(m[i][j]) for i in range(3))


def _length(v):
    return math.sqrt(sum(c * c for c in v))


def export_lights(inst, warnings):
    """[(kind, dict)] with kind 'suns' or 'lights' (the scene description's lists)."""
    ob = inst.object
    light = ob.data
    m = inst.matrix_world
    if not getattr(ob, "visible_volume_scatter", True) and not getattr(ob, "visible_camera", False):
        return []  # Cycles' ray visibility: neither volumes nor the camera see it
    common = {"name": ob.name, "normalize": bool(getattr(light, "normalize", True)),
              "visible_camera": bool(getattr(ob, "visible_camera", False)),
              "visible_volume": bool(getattr(ob, "visible_volume_scatter", True)),
              "volume_factor": float(getattr(light, "volume_factor", 1.0))}
    if light.type == "SUN":
        # A sun shines along its local -Z axis; the core wants the direction towards it.
        to_light = _column(m, 2)
        if _length(to_light) == 0.0:
            warnings.add(f"sun '{ob.name}' has a zero-scale matrix and is ignored")
            return []
        return [("suns", dict(common, to_light=to_light, irradiance=_power(light), angle=float(light.angle)))]
    position = _column(m, 3)
    if light.type in ("POINT", "SPOT"):
        d = dict(common, type=light.type, position=position, power=_power(light),
                 radius=float(light.shadow_soft_size), soft_falloff=bool(getattr(light, "use_soft_falloff", True)))
        if light.type == "SPOT":
            if getattr(light, "use_square", False):
                warnings.add(f"spot light '{ob.name}': a square spot is rendered as a round one")
            d.update(matrix=matrix_rows(m), spot_size=float(light.spot_size), spot_blend=float(light.spot_blend))
        return [("lights", d)]
    if light.type == "AREA":
        square = light.shape in ("SQUARE", "DISK")
        su = float(light.size)
        sv = su if square else float(light.size_y)
        u = tuple(c * 0.5 * su for c in _column(m, 0))
        v = tuple(c * 0.5 * sv for c in _column(m, 1))
        normal = tuple(-c for c in _column(m, 2))
        if _length(u) * _length(v) == 0.0 or _length(normal) == 0.0:
            warnings.add(f"area light '{ob.name}' has no area and is ignored")
            return []
        return [("lights", dict(common, type="AREA", position=position, power=_power(light), u=u, v=v,
                                normal=normal, ellipse=light.shape in ("DISK", "ELLIPSE"),
                                spread=float(getattr(light, "spread", math.pi))))]
    warnings.add(f"light '{ob.name}' is a {light.type.lower()} light, which Nimbus does not render; it is ignored")
    return []
