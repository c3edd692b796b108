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


def blob(n=24):
    """A soft ball of density (1 at the centre, 0 beyond radius ~0.86), n^3 voxels."""
    x = np.linspace(-1, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    return np.clip(1.2 - np.sqrt(X ** 2 + Y ** 2 + Z ** 2) * 1.4, 0, 1).astype(np.float32)


def scene(volumes, camera=None, res=(16, 16), world=(0, 0, 0), suns=(), **settings):
    s = {"spp": 4, "max_bounces": 8, "seed": 1, "threads": 2, "tile_size": 8}
    s.update(settings)
    if s.get("method") == "spectral-mis":  # (a test's shorthand: spectral tracking with the MIS scheme)
        s.update(method="spectral", spectral_scheme="mis")
    return {"resolution": res, "camera": camera or camera_looking_along_y(), "volumes": list(volumes),
            "world": {"color": world}, "suns": list(suns), "settings": s}


def seed_means(core, desc_for_seed, seeds=6):
    """Per pixel (rows) and channel, the mean of renders with seeds 0..seeds-1."""
    return np.mean([core.render(desc_for_seed(k))[0][..., :3] for k in range(seeds)], 0).reshape(-1, 3)


def assert_same_means(a, b):
    """Two unbiased estimators' per-pixel means: the mean difference over pixels is within 4
    standard errors per channel."""
    d = a - b
    se = d.std(0, ddof=1) / np.sqrt(len(d))
    assert np.all(np.abs(d.mean(0)) <= 4 * se + 1e-6), (d.mean(0), se)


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


# ---------------------------------------------------------------- test media
# Each medium: a volume along a ray with the exact optical depth per unit
# sigma_t ("tau1(s)": integral of the density from the ray start to s), from a
# closed form where one exists and fine quadrature otherwise.

CHROMATIC = {"density": 0.8, "color": (0.9, 0.5, 0.2), "absorption_color": (0.1, 0.4, 0.8)}
GREY = {"density": 1.5, "color": (0.7, 0.7, 0.7), "absorption_color": (0.0, 0.0, 0.0)}


class Medium:
    def __init__(self, name, volume, origin, direction, length, tau1):
        self.name, self.volume, self.origin, self.length, self.tau1 = name, volume, origin, length, tau1
        d = np.asarray(direction, float)
        self.direction = d / np.linalg.norm(d)


def _slab(n, voxel):
    """Constant voxels 0..n-1 along x: the profile ramps over one voxel at each end."""
    start = 5.0 - 0.5 * (n - 1) * voxel - voxel  # distance from x = -5 to the ramp start

    def tau1(s):
        x = np.clip(np.asarray(s, float) - start, 0, (n + 1) * voxel) / voxel  # in voxels from the ramp start
        up = np.clip(x, 0, 1)
        flat = np.clip(x - 1, 0, n - 1)
        down = np.clip(x - n, 0, 1)
        return voxel * (0.5 * up ** 2 + flat + (down - 0.5 * down ** 2))
    return start, tau1


def homogeneous(material):
    n, voxel = 20, 0.1
    vol = grid_volume(np.ones((n, 6, 6), np.float32), voxel=voxel, material=material)
    _, tau1 = _slab(n, voxel)
    return Medium("homogeneous", vol, (-5.0, 0.0, 0.0), (1, 0, 0), 10.0, tau1)


def layers(material):
    vals = np.array([0.2, 0.2, 3.0, 3.0, 3.0, 0.0, 0.0, 1.5, 1.5, 0.7])
    voxel = 0.2
    dens = np.repeat(vals[:, None, None], 6, axis=1).repeat(6, axis=2).astype(np.float32)
    vol = grid_volume(dens, voxel=voxel, material=material)
    n = len(vals)
    first = 5.0 - 0.5 * (n - 1) * voxel  # distance to voxel 0's centre
    xs = first + voxel * np.arange(-1, n + 1)
    ys = np.r_[0.0, vals, 0.0]
    cum = np.r_[0.0, np.cumsum(0.5 * (ys[1:] + ys[:-1]) * voxel)]

    def tau1(s):  # integral of the piecewise-linear profile through the voxel centres
        s = np.clip(np.asarray(s, float), xs[0], xs[-1])
        i = np.clip(np.searchsorted(xs, s) - 1, 0, len(xs) - 2)
        f = s - xs[i]
        slope = (ys[i + 1] - ys[i]) / voxel
        return cum[i] + ys[i] * f + 0.5 * slope * f ** 2
    return Medium("layers", vol, (-5.0, -0.5 * voxel, -0.5 * voxel), (1, 0, 0), 10.0, tau1)


def _quadrature_medium(name, vol, origin, direction, length):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    ts = np.linspace(0.0, length, 100001)
    inv = np.linalg.inv(index_to_world(vol))
    pw = np.asarray(origin, float)[None, :] + ts[:, None] * d[None, :]
    pi = (inv[:3, :3] @ pw.T).T + inv[:3, 3]
    vals = np.maximum(trilinear(np.asarray(vol["density_array"], float), pi), 0.0)
    cum = np.r_[0.0, np.cumsum(0.5 * (vals[1:] + vals[:-1]) * (ts[1] - ts[0]))]
    return Medium(name, vol, origin, d, length, lambda s: np.interp(s, ts, cum))


def ramp(material):
    n = 24
    dens = (np.linspace(0.0, 2.0, n)[:, None, None] * np.ones((1, n, n))).astype(np.float32)
    vol = grid_volume(dens, voxel=0.1, material=material)
    return _quadrature_medium("ramp", vol, (-2.0, -1.7, -1.1), (1.0, 0.8, 0.5), 6.0)


def smooth_random(shape=(24, 20, 18), seed=4):
    rng = np.random.default_rng(seed)
    a = rng.random(shape)
    for axis in range(3):  # a few box blurs: cloud-like, with large and small values
        a = (np.roll(a, 1, axis) + a + np.roll(a, -1, axis)) / 3
    a = np.clip((a - 0.45) * 6, 0, None)
    a[:2], a[-2:], a[:, :2], a[:, -2:], a[:, :, :2], a[:, :, -2:] = 0, 0, 0, 0, 0, 0
    return a.astype(np.float32)


def vdb_grid(core, tmp_path, material):
    """A real VDB file (written with OpenVDB) with a rotated, scaled transform."""
    dens = smooth_random()
    vol = grid_volume(dens, voxel=0.08, material=material)
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.eye(4)
    rot[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, 1.3, 0.8])
    vol["index_to_world"] = rot @ np.asarray(vol["index_to_world"])
    path = tmp_path / "grid.vdb"
    core.native.write_vdb(str(path), {"density": dens}, vol["index_to_world"])
    med = _quadrature_medium("vdb", vol, (-1.2, -1.0, 0.05), (1.0, 0.9, 0.1), 4.0)
    med.volume = {"name": "vdb", "filepath": str(path), "grid": "density", "matrix": np.eye(4),
                  "material": material}
    return med
