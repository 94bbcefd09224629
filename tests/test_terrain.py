"""Terrains: procedural world (determinism, seams, levels, texture, relief) and orthophotos."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.terrain import OrthoTerrain, ProceduralTerrain


@pytest.fixture(scope="module", autouse=True)
def _generator_only():
    """The on-disk tile cache off here (sim/tile_store.py, tested in test_tile_store.py): these
    tests are of the generator (made twice, made again after an eviction), not of the cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COMPANION_SIM_TILE_CACHE", "off")
        yield


@pytest.fixture(scope="module")
def world():
    assert ProceduralTerrain(seed=5).store is None
    return ProceduralTerrain(seed=5)


def test_deterministic_from_seed(world):
    a = ProceduralTerrain(seed=5)._make_tile(1, 3, -2)
    b = world._make_tile(1, 3, -2)
    c = ProceduralTerrain(seed=6)._make_tile(1, 3, -2)
    assert a.tobytes() == b.tobytes()
    assert np.abs(a - c).mean() > 5.0


def test_tiles_match_the_scene_function_and_each_other(world):
    T = world.tile_size
    for L in (0, 3):
        s = world.mpp * 2 ** L
        t00 = world.tile(L, 4, 7).copy()
        t01 = world.tile(L, 4, 8).copy()
        t10 = world.tile(L, 5, 7).copy()
        # apron = first column/row of the neighbour
        assert np.array_equal(t00[:, T], t01[:, 0])
        assert np.array_equal(t00[T, :], t10[0, :])
        # tile pixel (r, c) is the scene at the pixel centre of the level
        r = np.array([0, 17, 255])
        c = np.array([3, 128, 256])
        n = (4 * T + r + 0.5) * s
        e = (7 * T + c + 0.5) * s
        np.testing.assert_allclose(t00[r, c], world.scene(n, e, s), atol=1e-3)


def test_no_seam_across_tile_borders(world):
    """Jumps across tile borders are like jumps anywhere else in the image."""
    T = world.tile_size
    img, (ty0, tx0) = world.mosaic(0, (10, 13, -6, -3))
    img = img[(10 - ty0) * T:(14 - ty0) * T + 1, (-6 - tx0) * T:(-2 - tx0) * T + 1]
    assert img.shape == (4 * T + 1, 4 * T + 1)
    d = np.abs(np.diff(img, axis=1))
    border = d[:, [T - 1 + k * T for k in range(1, 4)]].mean()
    inner = d[:, [T // 2 + k * T for k in range(0, 4)]].mean()
    everywhere = d.mean()
    assert border < 2.0 * everywhere + 1.0
    assert abs(border - inner) < 1.5 * everywhere + 1.0


@pytest.mark.parametrize("level", [0, 2, 4])
def test_levels_are_low_passed_versions_of_the_finer_level(world, level):
    """2x2-box downsampling level L gives level L+1 up to a small residual (same scene,
    coarser prefilter), so climbing does not change appearance abruptly."""
    s = world.mpp * 2 ** level
    half = 128 * s
    cn, ce = 333.0, -517.0
    fine = world.level_image(level, (cn - half, cn + half), (ce - half, ce + half)).astype(np.float64)
    coarse = world.level_image(level + 1, (cn - half, cn + half), (ce - half, ce + half)).astype(np.float64)
    down = cv2.resize(fine, (coarse.shape[1], coarse.shape[0]), interpolation=cv2.INTER_AREA)
    rms = np.sqrt(np.mean((down - coarse) ** 2))
    assert coarse.std() > 10
    assert rms < 0.3 * coarse.std(), (rms, coarse.std())


def test_texture_for_features_almost_everywhere(world):
    """ORB finds plenty of corners in nearly every 480x360 patch at the 15-40 m scales."""
    orb = cv2.ORB_create(1000)
    rng = np.random.default_rng(0)
    counts = []
    for k in range(12):
        n, e = rng.uniform(-2000, 2000, 2)
        L = k % 2
        s = world.mpp * 2 ** L
        img = world.level_image(L, (n - 180 * s, n + 180 * s), (e - 240 * s, e + 240 * s))
        img = np.clip(img, 0, 255).astype(np.uint8)
        counts.append(len(orb.detect(img, None)))
    counts = np.array(counts)
    assert np.mean(counts >= 250) >= 0.75, counts


def test_relief_is_smooth_and_bounded():
    t = ProceduralTerrain(seed=2, relief_m=4.0)
    n, e = np.meshgrid(np.linspace(-500, 500, 201), np.linspace(-500, 500, 201), indexing="ij")
    h = t.height(n, e)
    assert np.abs(h).max() <= 4.0 + 1e-9
    assert h.std() > 0.3
    gn, ge = t.height_gradient(n, e)
    assert np.hypot(gn, ge).max() < 0.5           # gentle hills
    d = 1e-4
    np.testing.assert_allclose((t.height(n + d, e) - t.height(n - d, e)) / (2 * d), gn, atol=1e-6)
    flat = ProceduralTerrain(seed=2, relief_m=0.0)
    assert not flat.has_relief and np.all(flat.height(n, e) == 0)


def test_sample_anti_aliased_by_footprint(world):
    n, e = np.meshgrid(np.arange(0, 40, 0.05), np.arange(0, 40, 0.05), indexing="ij")
    sharp = world.sample(n, e, 0.05)
    soft = world.sample(n, e, 0.8)
    assert soft.std() < sharp.std()
    assert abs(soft.mean() - sharp.mean()) < 3.0
    with pytest.raises(ValueError, match="finite"):
        world.sample(np.array([np.nan]), np.array([0.0]), 0.1)


def test_lru_eviction_regenerates_identical_tiles():
    t = ProceduralTerrain(seed=1, cache_tiles=4)
    a = t.tile(2, 0, 0).copy()
    for k in range(1, 9):
        t.tile(2, k, 0)
    assert (2, 0, 0) not in t.cache._slot
    assert np.array_equal(t.tile(2, 0, 0), a)


# ------------------------------------------------------------------------------ orthophotos

def _dot_image(H=64, W=80, mpp=0.5):
    img = np.full((H, W), 40, np.uint8)
    img[10, 20] = 250            # file row 10 (from the north), column 20
    return img


def test_ortho_convention_origin_is_image_centre():
    img = _dot_image()
    t = OrthoTerrain(img, mpp=0.5, origin_ned=(100.0, -50.0))
    H, W = img.shape
    n = 100.0 + (H / 2 - 10 - 0.5) * 0.5
    e = -50.0 + (20 + 0.5 - W / 2) * 0.5
    assert t.sample(np.array([n]), np.array([e]), 0.5)[0] == pytest.approx(250, abs=1e-3)
    assert t.sample(np.array([n + 0.5]), np.array([e]), 0.5)[0] == pytest.approx(40, abs=1e-3)
    assert t.valid(np.array([n]), np.array([e]))[0]
    assert not t.valid(np.array([n + 1000]), np.array([e]))[0]
    assert t.fill == pytest.approx(img.mean())


def test_ortho_files_colour_and_alpha(tmp_path):
    rgb = np.zeros((40, 50, 3), np.uint8)
    rgb[..., 0] = 200                                  # red in RGB order
    bgr = rgb[..., ::-1]
    p = tmp_path / "map.png"
    cv2.imwrite(str(p), bgr)
    t_file = OrthoTerrain(p, mpp=0.2)
    t_arr = OrthoTerrain(rgb, mpp=0.2)
    v_file = t_file.sample(np.array([0.0]), np.array([0.0]), 0.2)[0]
    v_arr = t_arr.sample(np.array([0.0]), np.array([0.0]), 0.2)[0]
    assert v_file == pytest.approx(0.299 * 200, abs=0.6) and v_arr == pytest.approx(v_file, abs=1e-3)
    # RGBA: alpha = 0 in the left half is no-data -> filled with the valid mean, not black
    rgba = np.zeros((40, 50, 4), np.uint8)
    rgba[..., :3] = 120
    rgba[:, 25:, 3] = 255
    rgba[:, :25, :3] = 0
    ta = OrthoTerrain(rgba, mpp=0.2)
    assert ta.fill == pytest.approx(120, abs=0.5)
    assert ta.valid_fraction == pytest.approx(0.5)
    left = ta.sample(np.array([0.0]), np.array([-3.0]), 0.2)[0]
    assert left == pytest.approx(120, abs=0.5)
    coarse = ta.sample(np.array([0.0]), np.array([-0.2]), 1.6)[0]   # no darkening at the border
    assert coarse == pytest.approx(120, abs=1.0)
    # 16-bit TIFF
    p16 = tmp_path / "map.tif"
    cv2.imwrite(str(p16), np.full((30, 30), 65535, np.uint16))
    assert OrthoTerrain(p16, mpp=1.0).sample(np.array([0.0]), np.array([0.0]), 1.0)[0] == pytest.approx(255, abs=0.01)


def test_ortho_height_array():
    img = np.full((100, 100), 90, np.uint8)
    yy, xx = np.mgrid[0:11, 0:11]
    hgt = 3.0 * np.exp(-((yy - 5) ** 2 + (xx - 5) ** 2) / 8.0)
    t = OrthoTerrain(img, mpp=0.1, height=hgt)
    assert t.has_relief
    assert t.height(np.array(0.0), np.array(0.0)) == pytest.approx(3.0, rel=1e-6)
    assert float(t.height(np.array(4.9), np.array(0.0))) == pytest.approx(3.0 * np.exp(-25 / 8.0), abs=0.01)
    assert OrthoTerrain(img, mpp=0.1).height(np.array(1.0), np.array(2.0)) == 0.0


def test_ortho_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        OrthoTerrain(tmp_path / "nope.png", mpp=0.1)
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="mpp"):
            OrthoTerrain(np.zeros((10, 10)), mpp=bad)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.png"):
        OrthoTerrain(junk, mpp=0.1)
    with pytest.raises(ValueError, match="no valid pixel"):
        OrthoTerrain(np.zeros((10, 10, 4), np.uint8), mpp=0.1)
    with pytest.raises(ValueError, match="mpp"):
        ProceduralTerrain(mpp=0)
    with pytest.raises(ValueError, match="relief_m"):
        ProceduralTerrain(relief_m=-1)
