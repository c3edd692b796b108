"""Scene descriptions for core tests: plain dicts, no Blender."""
import numpy as np

ORTHO_FRAME = [(1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1)]


def camera_looking_along_y(distance=5.0, ortho=True, half=1.0):
    """Camera at y = -distance looking along +y (camera -Z = world +Y, camera Y = world Z)."""
    m = [[1, 0, 0, 0], [0, 0, -1, -distance], [0, 1, 0, 0], [0, 0, 0, 1]]
    frame = [(x * half, y * half, -1) for (x, y, _) in ORTHO_FRAME]
    return {"type": "ORTHO" if ortho else "PERSP", "matrix": m, "frame": frame, "clip_start": 0.01,
            "clip_end": 1000.0}


def grid_volume(density, voxel=0.1, center=(0.0, 0.0, 0.0), material=None, name="vol"):
    """A volume from a numpy array [x][y][z], voxel centres at integer index coordinates."""
    n = np.array(density.shape, float)
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = np.asarray(center) - 0.5 * (n - 1) * voxel
    return {"name": name, "density_array": np.asarray(density, np.float32), "index_to_world": m,
            "material": material or {"density": 1.0, "color": (1, 1, 1), "absorption_color": (0, 0, 0)}}


def scene(volumes, camera=None, res=(16, 16), world=(0, 0, 0), suns=(), **settings):
    s = {"spp": 4, "max_bounces": 8, "seed": 1, "threads": 2, "tile_size": 8}
    s.update(settings)
    return {"resolution": res, "camera": camera or camera_looking_along_y(), "volumes": list(volumes),
            "world": {"color": world}, "suns": list(suns), "settings": s}


def index_to_world(vol):
    return np.asarray(vol["index_to_world"], float)


def trilinear(density, p):
    """Reference trilinear lookup (zero outside), p in index coordinates, vectorised over rows."""
    p = np.atleast_2d(p)
    i0 = np.floor(p).astype(int)
    f = p - i0
    out = np.zeros(len(p))
    n = density.shape
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ii = i0 + [dx, dy, dz]
                ok = np.all((ii >= 0) & (ii < n), axis=1)
                v = np.zeros(len(p))
                v[ok] = density[ii[ok, 0], ii[ok, 1], ii[ok, 2]]
                w = (np.where(dx, f[:, 0], 1 - f[:, 0]) * np.where(dy, f[:, 1], 1 - f[:, 1])
                     * np.where(dz, f[:, 2], 1 - f[:, 2]))
                out += w * v
    return out


def optical_depth(vol, sigma, origin, direction, t0, t1, n=200001):
    """Fine quadrature (Simpson) of sigma * density along a world-space ray."""
    inv = np.linalg.inv(index_to_world(vol))
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    t = np.linspace(t0, t1, n)
    pw = np.asarray(origin, float)[None, :] + t[:, None] * d[None, :]
    pi = (inv[:3, :3] @ pw.T).T + inv[:3, 3]
    vals = np.maximum(trilinear(np.asarray(vol["density_array"], float), pi), 0.0)
    h = (t1 - t0) / (n - 1)
    simpson = h / 3 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum() + 2 * vals[2:-1:2].sum())
    return sigma * simpson
