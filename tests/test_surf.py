"""companion.core.surf API behaviour: Keypoints, pyramid re-thresholding, masks, options, degenerate
and invalid input. Real images from ../shared when present, else a synthetic texture."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.core.surf import HessianPyramid, Keypoints, describe, detect, responses

SHARED = Path(__file__).parents[1].parent / "shared"


REAL = SHARED / "surf-reference" / "images" / "aukerman_park.png"
# a working Hessian threshold for the image the tests get (about 1000-1500 keypoints, the
# adaptive band's order): the real aerial image's responses are weaker than the synthetic
# fallback's (which has ~3000 keypoints at 300: so many candidates that the lazy outer layers
# fall back to whole-layer computation, as they should)
WORKING_THR = 300.0 if REAL.is_file() else 2000.0


def real_image() -> np.ndarray:
    if REAL.is_file():
        return cv2.imread(str(REAL), cv2.IMREAD_GRAYSCALE)
    rng = np.random.default_rng(1)       # fallback: blurred noise texture with blobs
    img = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 3)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


@pytest.fixture(scope="module")
def img():
    return real_image()


def test_keypoints_container(img):
    kp = detect(img, 1000)
    assert len(kp) > 50
    assert kp.pts.shape == (len(kp), 2) and kp.pts.dtype == np.float32
    assert np.all((kp.angle >= 0) & (kp.angle < 360))
    assert np.all(np.diff(kp.response) <= 0)          # strongest first, as OpenCV
    assert set(np.unique(kp.laplacian)) <= {-1, 1}
    assert np.all(kp.size >= 9) and np.all(kp.octave >= 0) and np.all(kp.octave < 4)
    sub = kp.subset(np.array([2, 0]))
    assert len(sub) == 2 and sub.x[1] == kp.x[0]
    cvk = kp.subset(np.arange(3)).to_cv()
    assert isinstance(cvk[0], cv2.KeyPoint) and cvk[1].pt == (float(kp.x[1]), float(kp.y[1]))
    assert cvk[0].class_id == kp.laplacian[0] and cvk[0].size == kp.size[0]
    e = Keypoints.empty()
    assert len(e) == 0 and e.pts.shape == (0, 2) and describe(img, e).shape == (0, 64)
    with pytest.raises(ValueError, match="entries"):
        Keypoints(kp.x, kp.y[:-1], kp.size, kp.angle, kp.response, kp.octave, kp.laplacian)


def test_pyramid_rethreshold_without_recompute(img):
    pyr = responses(img)
    assert isinstance(pyr, HessianPyramid)
    k_low = pyr.keypoints(300)
    passes = pyr.nms_passes
    dets_before = [d.copy() for d in pyr.dets]
    done_before = [pyr.computed(o) for o in range(pyr.octaves)]
    for thr in (400, 1000, 3000):            # higher thresholds: no new NMS, same as detect()
        k = pyr.keypoints(thr)
        assert pyr.nms_passes == passes
        assert pyr.count(thr) == len(k)
        ref = detect(img, thr)
        assert np.array_equal(k.x, ref.x) and np.array_equal(k.angle, ref.angle)
    for o, (a, b) in enumerate(zip(dets_before, pyr.dets)):
        assert np.array_equal(pyr.computed(o), done_before[o])
        assert np.array_equal(a[done_before[o]], b[done_before[o]])
    assert pyr.count(300) == len(k_low) >= pyr.count(1000)
    pyr.keypoints(100)                       # lower than ever asked: one more NMS, same Hessian
    assert pyr.nms_passes == passes + 1
    # the middle layers are untouched; of the lazy outer layers only not-yet-computed entries
    # were filled in (memoised)
    for o, (a, b) in enumerate(zip(dets_before, pyr.dets)):
        assert np.array_equal(a[1:-1], b[1:-1])
        done = done_before[o]
        assert np.array_equal(a[done], b[done]) and pyr.computed(o)[done].all()


def _full_pyramid(img, monkeypatch, octaves=4, layers=3):
    import sys
    monkeypatch.setattr(sys.modules["companion.core.surf.detect"], "_LAZY", False)
    full = HessianPyramid(img, octaves, layers)
    monkeypatch.undo()
    return full


@pytest.mark.parametrize("layers,thr", [(3, WORKING_THR), (1, WORKING_THR), (3, 0.0)])
def test_lazy_outer_layers_equal_full_computation(img, monkeypatch, layers, thr):
    """Outer layers computed entry by entry at the NMS candidates (memoised) give bit-identical
    responses and the same keypoints as the whole-layer computation, and at a working
    threshold stay mostly uncomputed; at threshold 0 on noise (candidates everywhere) the layers
    are computed whole."""
    src = img if thr > 0 else np.random.default_rng(3).integers(0, 256, (240, 320), dtype=np.uint8)
    full = _full_pyramid(src, monkeypatch, layers=layers)
    lazy = HessianPyramid(src, 4, layers)
    assert not any(lazy.computed(o)[[0, -1]].any() for o in range(lazy.octaves))
    kl, kf = lazy.keypoints(thr), full.keypoints(thr)
    assert len(kl) == len(kf) > 0
    for f in ("x", "y", "size", "response", "angle", "laplacian", "octave"):
        assert np.array_equal(getattr(kl, f), getattr(kf, f)), f
    computed = sum(int(lazy.computed(o).sum()) for o in range(lazy.octaves))
    total = sum(d.size for d in lazy.dets)
    for o, (a, b) in enumerate(zip(lazy.dets, full.dets)):
        done = lazy.computed(o)
        assert np.array_equal(a[done], b[done])
        assert np.array_equal(a[1:-1], b[1:-1])
    if thr > 0:
        assert lazy.lazy_stats[0] > 0 and lazy.lazy_stats[1] == 0
        assert computed < 0.75 * total             # the outer layers stayed mostly uncomputed
    else:
        assert lazy.lazy_stats[1] > 0              # low threshold: whole layers
    lazy.complete()
    assert all(np.array_equal(a, b) for a, b in zip(lazy.dets, full.dets))
    assert all(lazy.computed(o).all() for o in range(lazy.octaves))


@pytest.mark.parametrize("layers,thr,noise", [(3, 300, False), (2, 1500, False), (3, 0.0, True)])
def test_threshold_up_front_fused_equals_two_pass(img, monkeypatch, layers, thr, noise):
    """With the threshold known up front (detect), the Hessian rows and the NMS run fused in
    bands: the same keypoints (bit-identical), the same layers, the same re-thresholding as
    computing the pyramid first and thresholding it afterwards. On noise at threshold 0 the
    candidates overflow a small first output buffer: the fallback NMS at the first query gives
    the same result."""
    import importlib
    surf_detect = importlib.import_module("companion.core.surf.detect")
    src = np.random.default_rng(5).integers(0, 256, (240, 320), dtype=np.uint8) if noise else img
    two = HessianPyramid(src, 4, layers)
    if noise:
        monkeypatch.setattr(surf_detect, "_NMS_CAP", 64)
    fused = HessianPyramid(src, 4, layers, threshold=thr)
    if noise:
        assert fused.floor == np.inf and fused.nms_passes == 0       # overflowed: deferred
    else:
        assert fused.floor == thr and fused.nms_passes == 1
    for t in (thr, thr / 3):                 # the fused threshold, then a lower one (refill)
        kt, kf = two.keypoints(t), fused.keypoints(t)
        assert len(kt) == len(kf) > 0
        for f in ("x", "y", "size", "response", "angle", "laplacian", "octave"):
            assert np.array_equal(getattr(kt, f), getattr(kf, f)), f
    k = detect(src, thr, layers=layers)
    assert np.array_equal(k.response, two.keypoints(thr).response)
    for o in range(two.octaves):
        assert np.array_equal(two.dets[o][1:-1], fused.dets[o][1:-1])   # middle layers
    two.complete()
    fused.complete()
    assert all(np.array_equal(a, b) for a, b in zip(two.dets, fused.dets))


def test_mask(img):
    mask = np.zeros_like(img)
    mask[100:380, 150:500] = 255
    kp = detect(img, 500, mask=mask)
    full = detect(img, 500)
    assert 0 < len(kp) < len(full)
    xi, yi = np.rint(kp.x).astype(int), np.rint(kp.y).astype(int)
    assert np.all(mask[yi, xi] > 0)
    with pytest.raises(ValueError, match="shape"):
        detect(img, 500, mask=mask[:-1])
    with pytest.raises(TypeError, match="uint8"):
        detect(img, 500, mask=mask.astype(bool))


def test_options(img):
    kp = detect(img, 1500)
    d64 = describe(img, kp)
    d128 = describe(img, kp, extended=True)
    assert d64.shape == (len(kp), 64) and d128.shape == (len(kp), 128)
    assert d64.dtype == np.float32 and np.allclose(np.linalg.norm(d128, axis=1), 1, atol=1e-4)
    up = detect(img, 1500, upright=True)
    assert np.all(up.angle == 270.0) and np.array_equal(up.x, kp.x)
    du = describe(img, up, upright=True)
    assert np.allclose(np.linalg.norm(du, axis=1), 1, atol=1e-4)
    # fast and exact descriptors agree closely
    de = describe(img, kp, exact=True)
    assert np.median(np.linalg.norm(de - d64, axis=1)) < 0.05
    # float32 input on the 0-255 scale gives the same keypoints
    kf = detect(img.astype(np.float32), 1500)
    assert len(kf) == len(kp) and np.allclose(kf.x, kp.x, atol=1e-3)
    df = describe(img.astype(np.float32), kf)
    assert np.median(np.linalg.norm(df - d64, axis=1)) < 0.02


def test_degenerate_images(img):
    assert len(detect(np.full((480, 640), 128, np.uint8), 0.0)) == 0     # uniform: nothing
    for shape in ((1, 1), (5, 7), (20, 20), (2, 400)):                     # too small: empty
        assert len(detect(np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8), 10)) == 0
    # huge: more pixels than an int32 integral holds -> float64 path, still works
    big = np.tile(img, (7, 5))
    assert big.size * 255 > 2 ** 31
    kp = detect(big, 3000, octaves=2)
    small = detect(img, 3000, octaves=2)
    inner = (small.x > 40) & (small.x < 600) & (small.y > 40) & (small.y < 440)
    # the tile at (row 3, col 2) finds the same interior keypoints as the single image
    sel = (kp.x >= 2 * 640 + 40) & (kp.x < 2 * 640 + 600) & (kp.y >= 3 * 480 + 40) & (kp.y < 3 * 480 + 440)
    assert abs(int(sel.sum()) - int(inner.sum())) <= 0.02 * inner.sum() + 2
    nan = np.zeros((64, 64), np.float32)
    nan[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detect(nan, 10)
    nan[3, 4] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        describe(nan, Keypoints.empty())


def test_bad_input_types(img):
    for bad in (img.astype(np.float64), img.astype(np.int16), img.astype(np.uint16)):
        with pytest.raises(TypeError, match="dtype"):
            detect(bad, 100)
    with pytest.raises(ValueError, match="2-D"):
        detect(np.dstack([img] * 3), 100)
    with pytest.raises(TypeError, match="numpy"):
        detect(img.tolist(), 100)
    with pytest.raises(TypeError, match="Keypoints"):
        describe(img, np.zeros((3, 2)))


def test_bad_settings(img):
    for thr in (-1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="threshold"):
            detect(img, thr)
    with pytest.raises(TypeError, match="threshold"):
        detect(img, "high")
    for octaves, layers in ((0, 3), (4, 0), (9, 3), (2.5, 3), (True, 3)):
        with pytest.raises(ValueError, match="octaves|layers"):
            detect(img, 100, octaves=octaves, layers=layers)
    kp = detect(img, 3000)
    noangle = Keypoints(kp.x, kp.y, kp.size, np.full(len(kp), -1, np.float32), kp.response,
                        kp.octave, kp.laplacian)
    with pytest.raises(ValueError, match="orientation"):
        describe(img, noangle)


@pytest.mark.parametrize("shape", [(37, 51), (50, 33), (481, 641)])
def test_phase_split_equals_strided_slices(shape):
    """The row-and-column phases the Hessian reads hold exactly S[rp::step, cp::step] (zero-
    padded) for the pairs of the plan, for int32 and float64 integral images and odd sizes."""
    from companion.core.surf._kernels import hessian as KH, integral as KI
    img = np.random.default_rng(7).integers(0, 256, (shape[0] - 1, shape[1] - 1), dtype=np.uint8)
    S32 = cv2.integral(img, sdepth=cv2.CV_32S)
    for S in (S32, S32.astype(np.float64)):
        for step in (2, 4, 8):
            o = step.bit_length() - 1
            plan = KH.phase_plan(step, [(s,) + KH.hessian_geometry(s)[:7] for s in
                                        ((15 << o), (21 << o), (27 << o))])
            for pm in (plan, np.arange(step * step)):
                P = KI.phase_split(S, step, pm, np.full(S.size * 2, 99, S.dtype))
                assert P.shape[0] == pm.max() + 1
                for u in np.flatnonzero(pm >= 0):
                    blk = S[u // step::step, u % step::step]
                    d = P[pm[u]]
                    assert np.array_equal(d[:blk.shape[0], :blk.shape[1]], blk)
                    assert not d[blk.shape[0]:].any() and not d[:, blk.shape[1]:].any()
            if step == 8:
                assert plan.max() + 1 < step * step / 4        # few of the 64 pairs copied
