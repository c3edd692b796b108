"""Denoising with Intel Open Image Denoise, the library Blender itself ships (bpy's lib/ or
Blender's own), through its C API: no extra dependency, and the same denoiser as Cycles'
OIDN setting. denoise(color, albedo, normal) runs OIDN's ray-tracing filter on HDR colour
with the Denoising Albedo and Denoising Normal features (either may be None)."""
import ctypes
import ctypes.util
import glob
import os
import sys

import numpy as np

OIDN_DEVICE_TYPE_CPU = 1
OIDN_FORMAT_FLOAT3 = 3
_LIB = None


class DenoiseError(RuntimeError):
    """OIDN missing or failing (a message for the user)."""


def _candidates():
    """Where Blender keeps OIDN: next to the bpy module, or in Blender's own lib folder."""
    out = []
    bpy_mod = sys.modules.get("bpy")
    roots = [os.path.dirname(bpy_mod.__file__)] if bpy_mod is not None and getattr(bpy_mod, "__file__", None) else []
    try:
        import importlib.util
        spec = importlib.util.find_spec("bpy")
        if spec is not None and spec.origin:
            roots.append(os.path.dirname(spec.origin))
    except (ImportError, ValueError):
        pass
    roots.append(os.path.dirname(sys.executable))
    for root in dict.fromkeys(roots):
        for pattern in ("lib/libOpenImageDenoise.so.*", "../lib/libOpenImageDenoise.so.*",
                        "../../lib/libOpenImageDenoise.so.*"):
            out += sorted(glob.glob(os.path.join(root, pattern)))
    found = ctypes.util.find_library("OpenImageDenoise")
    if found:
        out.append(found)
    return [p for p in out if not p.split(".so.")[-1].count(".")]  # the API library, not its parts


def library():
    global _LIB
    if _LIB is not None:
        return _LIB
    errors = []
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            break
        except OSError as e:
            errors.append(str(e))
    else:
        raise DenoiseError("Open Image Denoise was not found (Blender ships it in its lib folder; "
                           + ("; ".join(errors) or "no libOpenImageDenoise.so") + ")")
    vp, cp, sz = ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t
    lib.oidnNewDevice.restype, lib.oidnNewDevice.argtypes = vp, [ctypes.c_int]
    lib.oidnCommitDevice.argtypes = [vp]
    lib.oidnGetDeviceError.restype, lib.oidnGetDeviceError.argtypes = ctypes.c_int, [vp, ctypes.POINTER(cp)]
    lib.oidnNewFilter.restype, lib.oidnNewFilter.argtypes = vp, [vp, cp]
    lib.oidnSetSharedFilterImage.argtypes = [vp, cp, vp, ctypes.c_int, sz, sz, sz, sz, sz]
    lib.oidnSetFilterBool.argtypes = [vp, cp, ctypes.c_bool]
    lib.oidnCommitFilter.argtypes = [vp]
    lib.oidnExecuteFilter.argtypes = [vp]
    lib.oidnReleaseFilter.argtypes = [vp]
    lib.oidnReleaseDevice.argtypes = [vp]
    _LIB = lib
    return lib


def _check(lib, device, what):
    msg = ctypes.c_char_p()
    if lib.oidnGetDeviceError(device, ctypes.byref(msg)) != 0:
        raise DenoiseError(f"Open Image Denoise failed to {what}: {(msg.value or b'').decode(errors='replace')}")


def _run(lib, device, images, hdr=None, clean_aux=False):
    """One RT filter over {name: H x W x 3 float32} (one of them "output"); returns output."""
    filt = lib.oidnNewFilter(device, b"RT")
    _check(lib, device, "create its filter")
    try:
        for name, a in images.items():
            h, w = a.shape[:2]
            lib.oidnSetSharedFilterImage(filt, name.encode(), a.ctypes.data, OIDN_FORMAT_FLOAT3, w, h, 0, 0, 0)
        if hdr is not None:
            lib.oidnSetFilterBool(filt, b"hdr", hdr)
        if clean_aux:
            lib.oidnSetFilterBool(filt, b"cleanAux", True)
        lib.oidnCommitFilter(filt)
        _check(lib, device, "set up its filter")
        lib.oidnExecuteFilter(filt)
        _check(lib, device, "denoise")
    finally:
        lib.oidnReleaseFilter(filt)
    return images["output"]


def denoise(color, albedo=None, normal=None, prefilter=True):
    """The denoised H x W x 3 image (float32) of HDR `color`; `albedo` and `normal` (H x W x 3)
    guide it. With `prefilter` (Cycles' Accurate prefilter) the features, noisy in a volume
    as in Cycles, are denoised first and then trusted as clean. Non-finite input is refused
    (the render drops non-finite samples already)."""
    lib = library()
    color = np.ascontiguousarray(color[..., :3], np.float32)
    if not np.isfinite(color).all():
        raise DenoiseError("the image to denoise has non-finite pixels")
    f32 = lambda a: np.ascontiguousarray(np.nan_to_num(a[..., :3]), np.float32)  # noqa: E731
    device = lib.oidnNewDevice(OIDN_DEVICE_TYPE_CPU)
    if not device:
        raise DenoiseError("Open Image Denoise could not create a CPU device")
    try:
        lib.oidnCommitDevice(device)
        _check(lib, device, "start")
        images = {"color": color}
        if albedo is not None:
            images["albedo"] = f32(albedo)
            if prefilter:
                images["albedo"] = _run(lib, device, {"albedo": images["albedo"],
                                                      "output": np.empty_like(images["albedo"])})
            if normal is not None:  # (OIDN takes a normal only beside an albedo)
                images["normal"] = f32(normal)
                if prefilter:
                    images["normal"] = _run(lib, device, {"normal": images["normal"],
                                                          "output": np.empty_like(images["normal"])})
        images["output"] = np.empty_like(color)
        return _run(lib, device, images, hdr=True, clean_aux=prefilter and albedo is not None)
    finally:
        lib.oidnReleaseDevice(device)


def denoise_image(image, albedo=None, normal=None, prefilter=True):
    """A copy of H x W x 3/4 `image` (float32) with its RGB denoised and anything else kept."""
    out = np.array(image, np.float32)
    out[..., :3] = denoise(image, albedo, normal, prefilter)
    return out
