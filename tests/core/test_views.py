"""A built scene seen through other views (issue 12, item 1): Scene.with_view changes the
camera, the image size and the sampling settings without reading a grid or building a
structure, and renders exactly what a scene built for that view renders."""
import gc

import numpy as np
import pytest
from scenes import camera_looking_along_y, scene, vdb_grid

MATERIAL = {"density": 3.0, "color": (0.8, 0.7, 0.6), "absorption_color": (0.1, 0.1, 0.1)}


def built(core, desc):
    loader = core.native.SceneLoader(desc)
    assert loader.wait(60)
    return loader.scene()


def file_scene(core, tmp_path, **settings):
    med = vdb_grid(core, tmp_path, MATERIAL)
    return scene([med.volume], res=(12, 10), suns=[{"to_light": (0.3, -1, 0.5), "irradiance": (2, 2, 2)}],
                 **settings)


def counts(core):
    return core.native.grid_cache()["loads"], core.native.majorant_builds()


def test_a_view_renders_what_a_scene_built_for_it_renders(core, tmp_path):
    desc = file_scene(core, tmp_path, method="auto")
    base = built(core, desc)
    cam = camera_looking_along_y(distance=4.0, ortho=False, half=0.6)
    settings = dict(desc["settings"], spp=3, seed=7, max_bounces=3)
    view = base.with_view({"camera": cam, "resolution": (9, 7), "settings": settings})
    fresh = dict(desc, camera=cam, resolution=(9, 7), settings=settings)
    a, sa = core.render(view)
    b, sb = core.render(fresh)
    assert a.shape == (7, 9, 4)
    np.testing.assert_array_equal(a, b)
    timing = ("load_seconds", "build_seconds")
    assert {k: v for k, v in sa.plan.items() if k not in timing} == {k: v for k, v in sb.plan.items() if k not in timing}
    assert sa.plan["load_seconds"] == 0 and sa.plan["build_seconds"] == 0  # the view read and built nothing
    assert a[..., :3].max() > 0  # the volume is in view


def test_a_view_reads_no_grid_and_builds_no_structure(core, tmp_path):
    desc = file_scene(core, tmp_path)
    base = built(core, desc)
    before = counts(core)
    for k in range(5):  # an orbit and a resize, as a viewport makes them
        cam = camera_looking_along_y(distance=5.0 + k, ortho=False)
        v = base.with_view({"camera": cam, "resolution": (8 + k, 6)})
        img, _ = core.render(v)
        assert img.shape == (6, 8 + k, 4)
    assert counts(core) == before
    # Dropping the first scene keeps what a view shares alive (the grids are referenced).
    view = base.with_view({"resolution": (5, 5)})
    del base
    img, _ = core.render(view)
    assert img[..., :3].max() > 0


def test_sampling_settings_change_and_replan(core, tmp_path):
    desc = file_scene(core, tmp_path, method="delta")
    base = built(core, desc)
    v = base.with_view({"settings": dict(desc["settings"], method="spectral", spp=2)})
    assert v.plan["method"] == "spectral" and base.plan["method"] == "delta"
    # The structures were built without a control: decomposition needs a new build.
    with pytest.raises(RuntimeError, match=r"view.settings.method: .*built for method 'delta', not 'decomposition'"):
        base.with_view({"settings": dict(desc["settings"], method="decomposition")})
    with pytest.raises(RuntimeError, match=r"view.settings.octree_depth"):
        base.with_view({"settings": dict(desc["settings"], octree_depth=3)})


def test_a_view_takes_only_view_keys(core, tmp_path):
    base = built(core, file_scene(core, tmp_path))
    with pytest.raises(RuntimeError, match=r"view: unknown key 'volumes'"):
        base.with_view({"volumes": []})
    with pytest.raises(RuntimeError, match=r"view.settings: unknown key 'sppp'"):
        base.with_view({"settings": {"sppp": 4}})
    with pytest.raises(RuntimeError, match=r"view.resolution"):
        base.with_view({"resolution": (0, 4)})


def test_a_view_that_sees_nothing_keeps_the_volumes_for_the_next(core, tmp_path):
    desc = file_scene(core, tmp_path)
    blind = dict(camera_looking_along_y(), frame=[(0.0, 0.0, -1.0)] * 4)
    world = (0.25, 0.5, 0.75)
    desc["world"] = {"color": world}
    base = built(core, dict(desc, camera=blind))
    img, s = core.render(base)
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(world, img[..., :3].shape), rtol=1e-6)
    assert any("view frame has zero area" in w for w in s.warnings)
    seeing = base.with_view({"camera": desc["camera"]})
    a, sa = core.render(seeing)
    b, _ = core.render(desc)
    np.testing.assert_array_equal(a, b)
    assert not any("view frame has zero area" in w for w in sa.warnings)
    back = seeing.with_view({"camera": blind})
    c, _ = core.render(back)
    np.testing.assert_allclose(c[..., :3], np.broadcast_to(world, c[..., :3].shape), rtol=1e-6)


def test_a_progressive_render_stops_at_its_sample_cap(core, tmp_path):
    """The viewport's cap (issue 12, item 3): progressive passes end at sample_cap by
    themselves, every pixel with exactly that many samples: the image of a fixed-sample
    render, whatever the timing."""
    desc = file_scene(core, tmp_path, spp=5, seed=3)
    fixed, _ = core.render(desc)
    capped = dict(desc, settings=dict(desc["settings"], time_limit=3600.0, sample_cap=5))
    img, s = core.render(capped)  # wait() returns: the render ended at the cap, not the hour
    assert s.samples == 5 and s.done
    np.testing.assert_array_equal(img, fixed)


def test_progressive_passes_of_one_tile_add_in_sample_order(core, tmp_path):
    """Eight threads on one tile keep eight of its passes in flight, and they finish in any
    order. They are added in sample order (a float sum depends on its order), so the capped
    image is the fixed-sample render's bit for bit, every time (CI once saw 1-ulp
    differences in a viewport test when a later pass came first)."""
    desc = file_scene(core, tmp_path, spp=24, seed=5, threads=8, tile_size=16)
    fixed, _ = core.render(desc)
    capped = dict(desc, settings=dict(desc["settings"], time_limit=3600.0, sample_cap=24))
    for _ in range(4):
        img, s = core.render(capped)
        assert s.samples == 24 and s.threads == 8
        np.testing.assert_array_equal(img, fixed)


def test_an_edit_reuses_the_structures_its_grids_have(core, tmp_path):
    """Issue 12, item 2: a scene built again after a material edit finds the majorant
    structures alive in the process (no build) unless the edit moves the extinction to
    another power of two, and the structure found is the one a fresh build makes (the same
    image as when nothing was cached)."""
    desc = file_scene(core, tmp_path, method="delta")
    first = built(core, desc)
    builds = core.native.majorant_builds()
    edited = dict(desc, volumes=[dict(desc["volumes"][0], material=dict(MATERIAL, color=(0.5, 0.9, 0.3)))])
    with_first_alive = core.render(built(core, edited))[0]
    assert core.native.majorant_builds() == builds  # found, not built
    denser = dict(desc, volumes=[dict(desc["volumes"][0], material=dict(MATERIAL, density=12.0))])
    built(core, denser)
    assert core.native.majorant_builds() == builds + 1  # four times the extinction: built for it
    del first
    gc.collect()
    alone = core.render(built(core, edited))[0]  # nothing alive to find now
    assert core.native.majorant_builds() == builds + 2
    np.testing.assert_array_equal(with_first_alive, alone)


def test_light_passes_can_be_left_out(core, tmp_path):
    """Issue 12, item 3: without light passes a session keeps Combined only (the viewport's
    case), the same Combined image; asking it for a light pass is an error, not zeros."""
    desc = file_scene(core, tmp_path)
    full, with_passes = core.render(desc)
    lean, without = core.render(dict(desc, settings=dict(desc["settings"], light_passes=False)))
    np.testing.assert_array_equal(lean, full)
    h, w = full.shape[:2]
    assert with_passes.read(0, 0, w, h, "volume_direct")[..., :3].max() > 0
    with pytest.raises(RuntimeError, match="keeps no light passes"):
        without.read(0, 0, w, h, "volume_direct")


def test_the_viewport_takes_any_structure_its_grid_has(core, tmp_path):
    """settings.reuse_structures (the viewport's): an edit that changes what the structure's
    cell size is tuned for (here grey to chromatic, a control, and 8 times the extinction) builds nothing while a
    structure of that grid is alive; without it the edit builds one. Either image is unbiased:
    the reused one agrees with a fresh build within the noise (a 4-sigma test per pixel)."""
    desc = file_scene(core, tmp_path, method="auto", spp=1)
    desc["volumes"][0]["material"] = dict(MATERIAL, color=(0.7, 0.7, 0.7))  # grey: tuned with or without a control
    first = built(core, desc)
    chromatic = dict(MATERIAL, color=(0.9, 0.5, 0.3), density=24.0)
    edit = dict(desc, volumes=[dict(desc["volumes"][0], material=chromatic)])
    builds = core.native.majorant_builds()
    reused = built(core, dict(edit, settings=dict(edit["settings"], reuse_structures=True)))
    assert core.native.majorant_builds() == builds
    fresh = built(core, edit)
    assert core.native.majorant_builds() == builds + 1
    assert fresh.plan["volumes"] != reused.plan["volumes"]  # tuned otherwise: another structure

    def mean_and_se(s, n=24):
        imgs = np.stack([core.render(s.with_view({"settings": dict(edit["settings"], spp=1, seed=k)}))[0][..., :3]
                         for k in range(n)]).astype(np.float64)
        return imgs.mean(0), imgs.std(0, ddof=1) / np.sqrt(n)
    (ma, sa), (mb, sb) = mean_and_se(reused), mean_and_se(fresh)
    z = np.abs(ma - mb) / np.sqrt(sa ** 2 + sb ** 2 + 1e-12)
    assert (z < 4).mean() > 0.99 and ma.mean() > 0
    del first
