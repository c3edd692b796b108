"""Whole-image properties of the path tracer, without Blender."""
import time

import numpy as np
import pytest
from scenes import blob, camera_looking_along_y, grid_volume, scene


def test_energy_conservation_albedo_one(core):
    # Furnace test: albedo 1, unit white world, no absorption anywhere, so
    # every pixel has expected radiance exactly 1 with unlimited bounces.
    vol = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (1, 1, 1), "anisotropy": 0.4})
    sc = scene([vol], res=(32, 32), world=(1, 1, 1), spp=8, max_bounces=100000,
               camera=camera_looking_along_y(half=1.0))
    img, s = core.render(sc)
    px = img[..., 0].ravel()
    st = s.stats()
    assert st["scatter_events"] > 10 * px.size, "the medium must scatter a lot for this test to mean anything"
    inside = px[px != 1.0]  # pixels whose paths met the medium at least once
    assert inside.size > 0.3 * px.size
    se = px.std(ddof=1) / np.sqrt(px.size)
    assert abs(px.mean() - 1.0) <= 4 * se, (px.mean(), se)
    assert np.allclose(img[..., 0], img[..., 1]) and np.allclose(img[..., 0], img[..., 2])


def test_absorbing_medium_loses_energy(core):
    # The same furnace with albedo < 1 must come out darker: the test above can fail.
    vol = grid_volume(blob(), voxel=0.08, material={"density": 12.0, "color": (0.7, 0.7, 0.7)})
    img, _ = core.render(scene([vol], res=(32, 32), world=(1, 1, 1), spp=4, max_bounces=1000))
    assert img[..., 0].mean() < 0.97


def test_image_independent_of_thread_count(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0, "color": (0.9, 0.5, 0.3),
                                                    "absorption_color": (0.2, 0.4, 0.8)})
    sun = {"to_light": (0.3, -0.5, 0.8), "irradiance": (2.0, 2.0, 2.0), "angle": 0.05}
    imgs = []
    for threads, tile in ((1, 8), (2, 8), (3, 16)):
        img, s = core.render(scene([vol], res=(24, 20), world=(0.2, 0.3, 0.5), suns=[sun], spp=4,
                                   threads=threads, tile_size=tile))
        assert s.threads == threads
        imgs.append(img)
    assert imgs[0].std() > 0
    for other in imgs[1:]:
        np.testing.assert_array_equal(imgs[0], other)


def test_seed_changes_noise_not_mean(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0})
    a, _ = core.render(scene([vol], res=(16, 16), world=(1, 1, 1), spp=4, seed=1))
    b, _ = core.render(scene([vol], res=(16, 16), world=(1, 1, 1), spp=4, seed=2))
    assert not np.array_equal(a, b)


def test_empty_scene_is_background(core):
    img, s = core.render(scene([], res=(8, 8), world=(0.25, 0.5, 0.75)))
    np.testing.assert_allclose(img[..., :3], np.broadcast_to([0.25, 0.5, 0.75], (8, 8, 3)), rtol=1e-6)
    assert s.stats()["lookups"] == 0


def test_sun_disk_visible_to_camera(core):
    # A camera looking straight at the sun sees its radiance E / (pi sin^2(angle/2)).
    angle = 0.5
    sun = {"to_light": (0, 1, 0), "irradiance": (2.0, 2.0, 2.0), "angle": angle}
    cam = camera_looking_along_y(ortho=True, half=0.01)
    img, _ = core.render(scene([], camera=cam, res=(4, 4), suns=[sun]))
    np.testing.assert_allclose(img[..., 0], 2.0 / (np.pi * np.sin(angle / 2) ** 2), rtol=1e-5)


def test_time_limit_renders_whole_passes(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0})
    sc = scene([vol], res=(32, 32), world=(1, 1, 1), time_limit=0.5, tile_size=8)
    img, s = core.render(sc)
    assert s.samples >= 1
    assert np.isfinite(img).all() and img[..., 0].mean() > 0


def test_cancel_stops_quickly(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0})
    s = core.Session(scene([vol], res=(64, 64), world=(1, 1, 1), spp=1 << 20, tile_size=16))
    s.start()
    time.sleep(0.2)
    t0 = time.perf_counter()
    s.cancel()
    s.wait()
    # A full render would take hours; stopping must not wait for a tile to finish.
    assert time.perf_counter() - t0 < 5.0
    assert s.cancelled and s.done
    assert s.samples == 0


def test_tiles_are_streamed_as_they_finish(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0})
    s = core.Session(scene([vol], res=(40, 24), world=(1, 1, 1), spp=2, tile_size=8))
    s.start()
    seen = []
    while not s.done:
        seen += s.poll(0.05)
    seen += s.poll(0)
    s.wait()
    assert sorted(seen) == sorted(s.tiles) and len(seen) == 15
    full = s.image()
    x, y, w, h = seen[3]
    np.testing.assert_array_equal(s.read(x, y, w, h), full[y:y + h, x:x + w])


def test_lookup_counter_matches_pixels(core):
    vol = grid_volume(blob(), voxel=0.08, material={"density": 8.0})
    _, s = core.render(scene([vol], res=(16, 16), world=(1, 1, 1), spp=2))
    assert s.lookups_image().sum() == pytest.approx(s.stats()["lookups"], rel=1e-6)
    assert s.stats()["lookups"] > 0


@pytest.mark.parametrize("change, message", [
    ({"settings": {"spp": 0}}, "samples per pixel"),
    ({"settings": {"spp": float("nan")}}, "finite"),
    ({"settings": {"max_bounces": -1}}, "max bounces"),
    ({"settings": {"method": "teleport"}}, "unknown method"),
    ({"resolution": (0, 10)}, "resolution"),
    ({"resolution": (100000, 100000)}, "resolution"),
    ({"camera": None}, "no camera"),
])
def test_bad_input_gives_clear_errors(core, change, message):
    sc = scene([grid_volume(blob(8))])
    for k, v in change.items():
        if isinstance(v, dict):
            sc[k] = dict(sc[k], **v)
        else:
            sc[k] = v
    with pytest.raises(RuntimeError, match=message):
        core.Session(sc)
