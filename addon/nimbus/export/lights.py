"""Lights: Cycles' conventions (sun strength is irradiance, angle is the
angular diameter; colour x strength x 2^exposure)."""
import math


def _emitted(light):
    scale = float(light.energy) * 2.0 ** float(getattr(light, "exposure", 0.0))
    return tuple(float(c) * scale for c in light.color)


def export_lights(inst, warnings):
    ob = inst.object
    light = ob.data
    if light.type != "SUN":
        warnings.add(f"light '{ob.name}' is a {light.type.lower()} light; Nimbus renders sun lights only, "
                     "so it is ignored")
        return []
    m = inst.matrix_world
    # A sun shines along its local -Z axis; the core wants the direction towards it.
    to_light = (m[0][2], m[1][2], m[2][2])
    if math.sqrt(sum(c * c for c in to_light)) == 0.0:
        warnings.add(f"sun '{ob.name}' has a zero-scale matrix and is ignored")
        return []
    return [{"name": ob.name, "to_light": tuple(float(c) for c in to_light),
             "irradiance": _emitted(light), "angle": float(light.angle)}]
