"""Mesh domains (a mesh object with a volume material): the medium fills the inside of a
triangle mesh, found along each ray with Embree. Every free-path sampler and transmittance
estimator against the exact chord lengths (within 4 standard errors), rays through shared
edges and vertices, non-convex and open meshes, rays that start inside, and the schema."""
import numpy as np
import pytest
from scenes import CHROMATIC, GREY, Medium, camera_looking_along_y, scene
from test_free_paths import METHODS, check_medium
from test_transmittance import ESTIMATORS, sigma_t

N = 20000


def check_mean(values, expected, what):
    """Within 4 standard errors, plus the float resolution of the crossings (Embree's
    distances are float: about 1e-7 of the distance, a few parts in 1e6 of the estimate)."""
    mean = float(np.mean(values))
    se = float(np.std(values, ddof=1)) / np.sqrt(len(values))
    assert abs(mean - expected) <= 4 * se + 1e-5 * expected, f"{what}: {mean:.6f} vs exact {expected:.6f} (se {se:.2e})"


def rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def box_mesh(lo, hi, rot=np.eye(3), flip=False):
    """A closed box (12 triangles, counter-clockwise seen from outside), rotated about the origin."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float) @ rot.T
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    t = np.array([tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])
    return v, (t[:, ::-1] if flip else t)


def merge(*meshes):
    vs, ts, base = [], [], 0
    for v, t in meshes:
        vs.append(v)
        ts.append(t + base)
        base += len(v)
    return np.concatenate(vs), np.concatenate(ts)


def box_chords(o, d, boxes):
    """[(t0, t1)] of the ray inside each (lo, hi, rot) box (slabs in the box's frame)."""
    out = []
    for lo, hi, rot in boxes:
        ol, dl = rot.T @ np.asarray(o, float), rot.T @ np.asarray(d, float)
        with np.errstate(divide="ignore"):
            a, b = (np.asarray(lo) - ol) / dl, (np.asarray(hi) - ol) / dl
        t0, t1 = np.max(np.minimum(a, b)), np.min(np.maximum(a, b))
        if t1 > t0:
            out.append((t0, t1))
    return out


def chord_medium(name, mesh, material, origin, direction, length, boxes):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    chords = box_chords(origin, d, boxes)

    def tau1(s):  # density 1 inside: the length of the chords before s
        s = np.asarray(s, float)
        return sum(np.clip(s, max(a, 0.0), max(b, 0.0)) - max(a, 0.0) for a, b in chords) + 0.0 * s
    v, t = mesh
    vol = {"name": name, "mesh": {"vertices": v, "triangles": t}, "material": material}
    return Medium(name, vol, origin, d, length, tau1)


R = rotation(0.3, 0.5, 0.7)
TWO = [((-2.0, -0.5, -0.5), (-1.0, 0.5, 0.5), np.eye(3)), ((0.5, -0.4, -0.6), (2.0, 0.6, 0.4), np.eye(3))]


def media(material):
    return [
        chord_medium("rotated cube", box_mesh((-1, -1, -1), (1, 1, 1), R), material, (-5.0, 0.13, -0.07),
                     (1, 0.1, 0.05), 10.0, [((-1, -1, -1), (1, 1, 1), R)]),
        chord_medium("two boxes in one mesh", merge(*(box_mesh(lo, hi) for lo, hi, _ in TWO)), material,
                     (-5.0, 0.05, -0.1), (1, 0, 0), 10.0, TWO),
        # Starts inside (a camera in fog): the winding number at the origin is counted.
        chord_medium("from inside", box_mesh((-1, -1, -1), (1, 1, 1), R), material, (0.1, -0.2, 0.3),
                     (0.3, 1, -0.2), 5.0, [((-1, -1, -1), (1, 1, 1), R)]),
    ]


def sampled_medium(name, origin, direction, length):
    """A rotated cube holding sampled fields (procedural density): density 1 + 0.4 x on a
    lattice that reaches past the mesh on every side. Trilinear interpolation of a linear
    field is exact, so the optical depth is the integral over the chords inside the mesh;
    the lattice outside the mesh (up to 1.7 there) must not count."""
    h, lo, n = 0.1, -1.8, 37
    x = lo + h * np.arange(n)
    dens = np.broadcast_to((1.0 + 0.4 * x)[:, None, None], (n, n, n)).astype(np.float32).copy()
    m = np.diag([h, h, h, 1.0])
    m[:3, 3] = lo
    v, t = box_mesh((-1, -1, -1), (1, 1, 1), R)
    vol = {"name": name, "mesh": {"vertices": v, "triangles": t}, "density_array": dens, "index_to_world": m.tolist(),
           "material": CHROMATIC}
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    chords = box_chords(origin, d, [((-1, -1, -1), (1, 1, 1), R)])

    def tau1(s):
        s = np.asarray(s, float)
        out = 0.0 * s
        for a, b in chords:
            a0, b0 = max(a, 0.0), np.clip(s, max(a, 0.0), max(b, 0.0))
            out = out + (b0 - a0) + 0.4 * (origin[0] * (b0 - a0) + d[0] * (b0 ** 2 - a0 ** 2) / 2)
        return out
    return Medium(name, vol, origin, d, length, tau1)


SAMPLED = [("sampled, through", (-5.0, 0.13, -0.07), (1, 0.1, 0.05), 10.0),
           ("sampled, from inside", (0.1, -0.2, 0.3), (0.3, 1, -0.2), 5.0)]


@pytest.mark.parametrize("method, extra", METHODS, ids=[m + "".join(f"-{v}" for v in e.values()) for m, e in METHODS])
def test_sampled_fields_inside_a_mesh(core, method, extra):
    for k, args in enumerate(SAMPLED):
        r = check_medium(core, sampled_medium(*args), CHROMATIC, method, extra, seed=500 + k)
        assert r["stats"]["mesh_casts"] > 0, r["stats"]


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_sampled_fields_transmittance(core, estimator):
    sig = sigma_t(core, CHROMATIC)
    for k, args in enumerate(SAMPLED):
        med = sampled_medium(*args)
        exact = np.exp(-sig * med.tau1(med.length))
        v = core.native.estimate(scene([med.volume]), med.origin, med.direction, 0.0, med.length, estimator, -1,
                                 N, 60 + k)
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"{med.name} {estimator} ch{ch}")


@pytest.mark.parametrize("estimator", ["ratio", "residual-ratio"])
def test_a_sampled_colour_inside_a_mesh(core, estimator):
    # A colour field ([x][y][z][3] in 'grids') read as Principled Volume's Color Attribute with
    # a white Color: the extinction of CHROMATIC's colour, on the linear density's chords.
    med = sampled_medium(*SAMPLED[0])
    dens = med.volume["density_array"]
    colour = np.broadcast_to(np.array(CHROMATIC["color"], np.float32), dens.shape + (3,)).copy()
    vol = dict(med.volume, grids={"tint": colour})
    del vol["material"]
    vol["shader"] = [{"type": "principled", "grid": "density", "color_grid": "tint", "color": (1, 1, 1),
                      "density": CHROMATIC["density"], "absorption_color": CHROMATIC["absorption_color"]}]
    exact = np.exp(-sigma_t(core, CHROMATIC) * med.tau1(med.length))
    v = core.native.estimate(scene([vol]), med.origin, med.direction, 0.0, med.length, estimator, -1, N, 70)
    for ch in range(3):
        check_mean(v[:, ch], exact[ch], f"sampled colour {estimator} ch{ch}")


@pytest.mark.parametrize("method, extra", METHODS, ids=[m + "".join(f"-{v}" for v in e.values()) for m, e in METHODS])
def test_free_paths(core, method, extra):
    for k, med in enumerate(media(CHROMATIC)):
        r = check_medium(core, med, CHROMATIC, method, extra, seed=300 + k)
        # A homogeneous inside is exact: no method reads anything.
        assert r["stats"]["lookups"] == 0, (med.name, r["stats"])


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_transmittance(core, estimator):
    sig = sigma_t(core, CHROMATIC)
    for k, med in enumerate(media(CHROMATIC)):
        exact = np.exp(-sig * med.tau1(med.length))
        assert np.all((exact > 0.02) & (exact < 0.98)), (med.name, exact)
        v, st = core.native.estimate(scene([med.volume]), med.origin, med.direction, 0.0, med.length, estimator, -1,
                                     N, 40 + k, with_stats=True)
        for ch in range(3):
            check_mean(v[:, ch], exact[ch], f"{med.name} {estimator} ch{ch}")
        assert st["lookups"] == 0 and st["mesh_casts"] > 0, st


def test_rays_through_edges_and_vertices(core):
    # Corner to corner and along a face diagonal of an axis-aligned cube: each crossing lies
    # on faces' shared edges or vertices, where Embree reports several triangles.
    thin = dict(GREY, density=0.3)  # transmittances above Russian roulette's threshold
    sig = sigma_t(core, thin)[0]
    cube = box_mesh((-1, -1, -1), (1, 1, 1))
    vol = {"name": "cube", "mesh": {"vertices": cube[0], "triangles": cube[1]}, "material": thin}
    for o, d, length in [((-3, -3, -3), (1, 1, 1), 2 * np.sqrt(3)), ((-3, -3, 0.25), (1, 1, 0), 2 * np.sqrt(2)),
                         ((-3, 1, 0), (1, 0, 0), 2.0), ((-3, 0, 0), (1, 0, 0), 2.0)]:
        d = np.asarray(d, float) / np.linalg.norm(d)
        v = core.native.estimate(scene([vol]), o, d, 0.0, 20.0, "residual-ratio", 0, 64, 1)
        # The control is the whole medium: the estimate is exp(-sigma L) on every sample.
        np.testing.assert_allclose(v[:, 0], np.exp(-sig * length), rtol=2e-5, err_msg=str((o, d)))


def test_inward_faces_and_open_meshes(core):
    GREY_THIN = dict(GREY, density=0.3)  # transmittances above Russian roulette's threshold
    sig = sigma_t(core, GREY_THIN)[0]
    o, d = (-5.0, 0.1, 0.2), (1.0, 0.0, 0.0)
    for flip in (False, True):  # faces turned inwards still enclose the same inside
        v, t = box_mesh((-1, -1, -1), (1, 1, 1), flip=flip)
        desc = scene([{"name": "c", "mesh": {"vertices": v, "triangles": t}, "material": GREY_THIN}])
        sess = core.Session(desc)
        assert not sess.warnings, sess.warnings
        est = core.native.estimate(desc, o, d, 0.0, 10.0, "residual-ratio", 0, 16, 1)
        np.testing.assert_allclose(est[:, 0], np.exp(-2 * sig), rtol=2e-5)
    v, t = box_mesh((-1, -1, -1), (1, 1, 1))
    sess = core.Session(scene([{"name": "lid off", "mesh": {"vertices": v, "triangles": t[2:]}, "material": GREY}]))
    assert any("lid off" in w and "not closed" in w for w in sess.warnings), sess.warnings


def test_furnace_without_lookups(core):
    # Albedo 1 inside a rotated cube under a unit white world, unlimited bounces: every pixel's
    # expected value is exactly 1 (energy is conserved through the mesh's faces), and the
    # homogeneous inside is never read.
    v, t = box_mesh((-1, -1, -1), (1, 1, 1), R)
    vol = {"name": "fog", "mesh": {"vertices": v, "triangles": t},
           "material": {"density": 3.0, "color": (1, 1, 1), "anisotropy": 0.3}}
    img, s = core.render(scene([vol], res=(32, 32), world=(1, 1, 1), spp=8, max_bounces=100000,
                               camera=camera_looking_along_y(half=1.5)))
    px = img[..., 0].ravel()
    st = s.stats()
    assert st["scatter_events"] > 10 * px.size, st
    assert (px != 1.0).mean() > 0.3
    se = px.std(ddof=1) / np.sqrt(px.size)
    assert abs(px.mean() - 1.0) <= 4 * se, (px.mean(), se)
    assert st["lookups"] == 0 and st["mesh_casts"] > 0, st


@pytest.mark.parametrize("change, message", [
    (lambda vol: vol.update(filepath="/tmp/x.vdb"), "mesh domain, which reads no VDB"),
    (lambda vol: vol.update(shader=[{"type": "principled", "grid": "density"}]),
     "a mesh domain without sampled fields"),
    (lambda vol: vol.update(grid="t"), "without sampled fields"),
    (lambda vol: vol.update(density_array=np.ones((2, 2, 2, 3))), "must be a scalar 3D array"),
    (lambda vol: vol["mesh"].update(triangles=[[0, 1, 8]]), "not a vertex index"),
    (lambda vol: vol["mesh"].update(triangles=[[0, 1, 2.5]]), "not a vertex index"),
    (lambda vol: vol["mesh"].update(vertices=[[0, 0, float("nan")]]), "not finite"),
    (lambda vol: vol["mesh"].update(vertices=np.zeros((4, 2))), "n x 3 array"),
    (lambda vol: vol["mesh"].pop("triangles"), "triangles"),
    (lambda vol: vol["mesh"].update(trianlges=[[0, 1, 2]]), "did you mean 'triangles'"),
])
def test_bad_meshes_are_refused(core, change, message):
    v, t = box_mesh((-1, -1, -1), (1, 1, 1))
    vol = {"name": "fog", "mesh": {"vertices": v.tolist(), "triangles": t.tolist()}}
    change(vol)
    with pytest.raises(RuntimeError, match=message):
        core.Session(scene([vol]))


def test_flat_mesh_is_an_error_of_its_volume(core):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    sess = core.Session(scene([{"name": "sheet", "mesh": {"vertices": v, "triangles": [[0, 1, 2]]}}]))
    assert any("sheet" in e and "flat" in e for e in sess.errors), sess.errors


def test_vdb_writes_keep_denormal_voxels_after_a_mesh_domain(core, tmp_path):
    # Embree's BVH builds leave flush-to-zero / denormals-are-zero on TBB's workers: a VDB
    # written afterwards in the same process must still hold its denormal voxels.
    cube = box_mesh((-1, -1, -1), (1, 1, 1))
    core.Session(scene([{"name": "cube", "mesh": {"vertices": cube[0], "triangles": cube[1]}}]))
    a = np.zeros((8, 8, 8), np.float32)
    a[2:6, 2:6, 2:6] = np.float32(1e-44)  # denormal
    p = tmp_path / "d.vdb"
    core.native.write_vdb(str(p), {"density": a}, np.eye(4))
    assert core.native.list_grids(str(p))[0]["active_voxels"] == 64
