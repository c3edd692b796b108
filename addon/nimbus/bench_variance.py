"""The benchmark's Variance section (issue 11, item 0): where Nimbus' samples are noisier
than Cycles' and where they are not. Per scene, the variance of one sample of each renderer
(the pixels' variance over independently seeded renders, times their samples) is measured
with the scene's lights split (only the sun and the lamps, only the world) and its
scattering cut at 0 and 1 bounces and at the scene's own; and Nimbus' auto with the
estimator switches that change it most (ray-marched shadows, unbiased or telescoping, and
reservoir scatter vertices), each with its time per sample. No reference image is needed:
the variance is the renders' own spread about their mean."""
import numpy as np

# spp per render and renders (seeds) per row; the pixels' variance over the seeds is taken.
PROFILES = {"full": {"spp": 32, "seeds": 8}, "quick": {"spp": 4, "seeds": 3}}
# The scenes whose samples were noisier than Cycles' in the full run of 2026-12-24.
SCENES = ["cloud", "cloud_hdri", "noise_cloud"]
VARIANTS = [("auto, unbiased ray-marching shadows", {"shadow": "unbiased-ray-marching"}),
            ("auto, telescoping shadows", {"shadow": "telescoping"}),
            ("auto, reservoir scatter vertices", {"scatter": "reservoir"})]


def per_sample_variance(images, spp):
    """Mean over pixels and channels of the variance of one sample: the renders' variance
    (images: renders x pixels x 3, each the mean of `spp` samples) times spp."""
    a = np.asarray(images, np.float64)
    if a.shape[0] < 2:
        raise ValueError("per-sample variance needs at least two renders")
    return float(a.var(axis=0, ddof=1).mean()) * spp


def _lights(s, keep):
    """Leaves the scene's lights as `keep` says: 'all', 'lamps' (the world's strength 0) or
    'world' (every light object's energy 0). True if the scene has both kinds to split."""
    lamps = [o for o in s.objects if o.type == "LIGHT"]
    bg = s.world.node_tree.nodes.get("Background") if s.world and s.world.use_nodes else None
    if keep == "lamps" and bg is not None:
        bg.inputs["Strength"].default_value = 0.0
    if keep == "world":
        for o in lamps:
            o.data.energy = 0.0
    return bool(lamps) and bg is not None and bg.inputs["Strength"].default_value > 0.0


def _pixels(img):
    """A render as pixels x 3 (RGB)."""
    return np.asarray(img, np.float64)[..., :3].reshape(-1, 3)


def variance_section(b, profile, scenes, scene_bounces, log):
    p = PROFILES[profile]
    spp, seeds = p["spp"], p["seeds"]
    out = {"spp": spp, "seeds": seeds, "scenes": {}, "pixels": {}}
    for scene in scenes:
        nb = scene_bounces(scene)
        split = []
        descs = {"all": b.export(scene, lambda s: split.append(_lights(s, "all")))}
        # (lights, bounces): the whole scene at 0, 1 and its own bounces; split by light at its own.
        rows = [("all", 0), ("all", 1), ("all", nb)] + ([("lamps", nb), ("world", nb)] if split[0] else [])
        res = []
        for lights, bounces in rows:
            log(f"variance: {scene}, lights {lights}, {bounces} bounces")
            if lights not in descs:
                descs[lights] = b.export(scene, lambda s: _lights(s, lights))
            desc = descs[lights]
            variants = [("auto", {})] + (VARIANTS if (lights, bounces) == ("all", nb) else [])
            row = {"lights": lights, "bounces": bounces, "nimbus": {}}
            for name, extra in variants:
                imgs, secs = [], []
                for k in range(seeds):
                    s = {"method": "auto", "spp": spp, "seed": 100 + k, "max_bounces": bounces}
                    s.update(extra)
                    img, st, _, _, _ = b.nimbus(desc, s)
                    imgs.append(_pixels(img))
                    secs.append(st["render_seconds"])
                row["nimbus"][name] = {"variance": per_sample_variance(imgs, spp),
                                       "seconds_per_sample": float(np.median(secs)) / spp,
                                       "mean": float(np.mean(imgs))}
            cyc = [_pixels(b.cycles(scene, spp=spp, seed=100 + k, max_bounces=bounces,
                                    edit=lambda s: _lights(s, lights))[0]) for k in range(seeds)]
            out["pixels"][scene] = int(cyc[0].shape[0])
            row["cycles"] = {"variance": per_sample_variance(cyc, spp), "mean": float(np.mean(cyc))}
            res.append(row)
        out["scenes"][scene] = res
    return out


def _f(v, spec=".3g"):
    return "–" if v is None or not np.isfinite(v) else format(v, spec)


def variance_report(v, cmd):
    L = ["## Where the variance comes from", "", f"Command: `{cmd}`", "",
         f"The variance of one sample (pixels' variance over {v['seeds']} renders of {v['spp']} spp each, with "
         "seeds of their own, times the samples; mean over pixels and channels, no reference needed) of "
         "Nimbus' `auto` and of Cycles at fair settings, with the scene's lights split (`lamps`: the sun and "
         "the lamps only, the world's strength 0; `world`: the world only) and scattering cut at a number "
         "of bounces (0: single scattering). Nimbus' variants at the scene's own bounces add their time per "
         "sample against `auto`'s and their efficiency (1 / (variance x time)) against `auto`'s.", ""]
    for scene, rows in v["scenes"].items():
        L += [f"**{scene}**", "", "| lights | bounces | row | variance per sample | against Cycles | time per sample "
              "against auto | efficiency against auto |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            c = r["cycles"]["variance"]
            a = r["nimbus"]["auto"]
            for name, n in r["nimbus"].items():
                t = n["seconds_per_sample"] / a["seconds_per_sample"] if a["seconds_per_sample"] > 0 else None
                e = (a["variance"] * a["seconds_per_sample"]) / (n["variance"] * n["seconds_per_sample"]) \
                    if n["variance"] > 0 and n["seconds_per_sample"] > 0 else None
                L.append(f"| {r['lights']} | {r['bounces']} | Nimbus {name} | {_f(n['variance'])} | "
                         f"{_f(n['variance'] / c if c > 0 else None, '.2f')} | {_f(t, '.2f')} | {_f(e, '.2f')} |")
            L.append(f"| {r['lights']} | {r['bounces']} | Cycles | {_f(c)} | 1 | | |")
        L.append("")
    return L
