"""Adaptive sampling from the command line on the shipped scenes (issue 14, item 1): the
fog takes fewer samples, and the Sample Count pass shows the sky around the cloud stopping
at a quarter of the cloud's core or less."""
import numpy as np
from conftest import render_cli

from nimbus.farm import layers


def passes(tmp_path, scene, *flags):
    out = tmp_path / f"{scene}.exr"
    proc = render_cli(scene, "--multilayer", "--out", out, *flags)
    assert proc.stdout.strip().splitlines()[-1].startswith("nimbus: engine=nimbus")
    return layers.read_layers(out)[0]


def test_the_shipped_fog_takes_fewer_samples(tmp_path):
    fixed = passes(tmp_path, "fog", "--spp", 128, "--res", "64x36", "--adaptive-threshold", 0)
    adaptive = passes(tmp_path, "fog", "--spp", 128, "--res", "64x36", "--adaptive-threshold", 0.05)
    nf, na = fixed["Sample Count"][0][..., 0], adaptive["Sample Count"][0][..., 0]
    assert (nf == 128).all()
    # Cycles' automatic minimum at 0.05 is 40 samples: no pixel stops before the check at 48.
    assert na.min() >= 48 and na.max() <= 128 and na.sum() < 0.75 * nf.sum(), na.mean()


def test_the_sample_count_pass_shows_the_sky_stopping_early(tmp_path):
    p = passes(tmp_path, "cloud", "--spp", 256, "--res", "64x36", "--adaptive-threshold", 0.01,
               "--adaptive-min-samples", 16)
    n, lookups = p["Sample Count"][0][..., 0], p["Lookups"][0][..., 0]
    sky = lookups == 0  # rays that met no density: the world alone
    core = lookups >= np.quantile(lookups[~sky], 0.9)  # the densest tenth of the cloud
    assert sky.sum() > 20 and core.sum() > 20
    assert n[sky].mean() <= 0.25 * n[core].mean(), (n[sky].mean(), n[core].mean())
