"""Stress media and the record of every method on them (used by
test_stability.py and by the benchmark's stability chart)."""
import numpy as np
from scenes import grid_volume, homogeneous, scene

FREE_PATH_METHODS = [
    ("delta", {}), ("decomposition", {}),
    ("spectral-max", {"method": "spectral", "spectral_scheme": "max"}),
    ("spectral-average", {"method": "spectral", "spectral_scheme": "average"}),
    ("spectral-history", {"method": "spectral", "spectral_scheme": "history"}),
    ("spectral-decomposition", {}), ("weighted-delta", {}),
]
SHADOW_ESTIMATORS = ["track-length", "ratio", "residual-ratio"]


def _settings(name, extra):
    s = {"method": name}
    s.update(extra)
    return s


def stress_media():
    """name -> (medium along a ray, majorant scale)."""
    out = {}
    # sigma_t = Color where Absorption Color is 1: channels 1 : 10 : 100.
    out["extinction ratio 1:100"] = (homogeneous({"density": 2.0, "color": (0.01, 0.1, 1.0),
                                                  "absorption_color": (1, 1, 1)}), 1.0)
    out["majorant 0.5x"] = (homogeneous({"density": 1.0, "color": (0.8, 0.6, 0.4),
                                         "absorption_color": (0.2, 0.2, 0.2)}), 0.5)
    # Zero control: alternating 0/1 voxels, so every node's minimum is 0.
    chk = (np.indices((20, 8, 8)).sum(axis=0) % 2 == 0).astype(np.float32)
    med = homogeneous({"density": 2.0, "color": (0.9, 0.7, 0.5), "absorption_color": (0, 0, 0)})
    med.volume = grid_volume(chk, voxel=0.1, material=med.volume["material"])
    med.name, med.tau1 = "zero control", None
    med.origin = (-5.0, 0.1 * (2 - 3.5), 0.1 * (2 - 3.5))  # through voxel centres
    out["zero control"] = (med, 1.0)
    out["optical depth 1e4"] = (homogeneous({"density": 5000.0, "color": (0.9, 0.7, 0.5),
                                             "absorption_color": (0, 0, 0)}), 1.0)
    out["near vacuum"] = (homogeneous({"density": 1e-6, "color": (0.9, 0.7, 0.5),
                                       "absorption_color": (0.3, 0.3, 0.3)}), 1.0)
    return out


def exact_transmittance(core, med):
    m = med.volume["material"]
    sig = np.array(core.native.principled_coefficients(m["density"], m["color"], m.get("absorption_color", (0, 0, 0)))
                   ["sigma_t"])
    if med.tau1 is not None:
        return np.exp(-sig * med.tau1(med.length))
    # Checkerboard along the axis: the ray through voxel centres sees the
    # trilinear profile between alternating 0/1 voxels: mean 1/2 per voxel.
    line = np.r_[0.0, np.asarray(med.volume["density_array"], float)[:, 2, 2], 0.0]
    tau = 0.1 * np.sum(0.5 * (line[1:] + line[:-1]))
    return np.exp(-sig * tau)


def record(core, n=20000, seed=0):
    """Mean, standard error, largest |weight|, NaN/Inf and divergence counts per method and stress medium."""
    rows = []
    for mname, (med, scale) in stress_media().items():
        exact = exact_transmittance(core, med)
        origin = med.origin
        for name, extra in FREE_PATH_METHODS:
            st = _settings(extra.get("method", name), {k: v for k, v in extra.items() if k != "method"})
            st["majorant_scale"] = scale
            r = core.native.sample_free_paths(scene([med.volume], **st), origin, med.direction, 0.0,
                                              med.length, n, seed)
            est = r["weight"] * (r["event"] == 0)[:, None]  # transmittance estimator per channel
            rows.append({"medium": mname, "kind": "free-path", "method": name, "exact": exact.tolist(),
                         "mean": est.mean(axis=0).tolist(),
                         "se": (est.std(axis=0, ddof=1) / np.sqrt(n)).tolist(),
                         "variance": est.var(axis=0, ddof=1).tolist(),
                         "max_weight": float(np.abs(r["weight"]).max()),
                         "nonfinite": int((~np.isfinite(r["weight"])).sum()),
                         "diverged": int(r["stats"]["diverged"]), "lookups": int(r["stats"]["lookups"])})
        for est_name in SHADOW_ESTIMATORS:
            v, stats = core.native.estimate(scene([med.volume], majorant_scale=scale), origin, med.direction, 0.0,
                                            med.length, est_name, -1, n, seed, with_stats=True)
            rows.append({"medium": mname, "kind": "transmittance", "method": est_name, "exact": exact.tolist(),
                         "mean": v.mean(axis=0).tolist(), "se": (v.std(axis=0, ddof=1) / np.sqrt(n)).tolist(),
                         "variance": v.var(axis=0, ddof=1).tolist(), "max_weight": float(np.abs(v).max()),
                         "nonfinite": int((~np.isfinite(v)).sum()), "diverged": int(stats["diverged"]),
                         "lookups": int(stats["lookups"])})
    return rows
