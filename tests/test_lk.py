"""The numba LK (companion.core.odometry.lk) against cv2.calcOpticalFlowPyrLK, against an
independent numpy reference (whole-image cv2.Scharr derivatives), edge cases, and the
per-keyframe template cache of KltImages. Accuracy and behaviour only, never timings."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from companion.core.odometry import lk as lk_mod
from companion.core.odometry.lk import lk_templates, lk_track
from companion.core.odometry.tracker import track_klt

_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02)


def _waves(width, height, shift=(0.0, 0.0), n=40, seed=0):
    """(H, W) uint8 sum of plane waves (wavelengths 8-40 px), rendered exactly at an offset:
    pixel (x, y) of the result shows the texture at (x - sx, y - sy)."""
    rng = np.random.default_rng(seed)
    th, lam = rng.uniform(0, np.pi, n), rng.uniform(8.0, 40.0, n)
    ph, amp = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.0, n)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    xs, ys = xs - shift[0], ys - shift[1]
    f = sum(a * np.sin(2 * np.pi / la * (np.cos(t) * xs + np.sin(t) * ys) + p)
            for t, la, p, a in zip(th, lam, ph, amp))
    return np.clip(np.rint(128 + 90 * f / 12.0), 0, 255).astype(np.uint8)


def _cv2_lk(a, b, p0, guess, window, levels=0):
    q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0.reshape(-1, 1, 2).astype(np.float32),
                                        guess.reshape(-1, 1, 2).astype(np.float32).copy(),
                                        winSize=(window, window), maxLevel=levels,
                                        criteria=_CRIT, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return q.reshape(-1, 2), st.ravel() == 1


def _ref_lk(a, b, p, guess, win, iters=10, eps=0.02, min_eig=1e-4):
    """Single-level Bouguet LK in float64 from whole-image derivatives: cv2.Scharr (reflected
    border), 0 outside the image, images reflected outside; OpenCV's units and tests."""
    pad = win + 3
    ap = cv2.copyMakeBorder(a, pad, pad, pad, pad, cv2.BORDER_REFLECT_101).astype(np.float64)
    bp = cv2.copyMakeBorder(b, pad, pad, pad, pad, cv2.BORDER_REFLECT_101).astype(np.float64)
    dx = np.pad(cv2.Scharr(a, cv2.CV_64F, 1, 0), pad)
    dy = np.pad(cv2.Scharr(a, cv2.CV_64F, 0, 1), pad)
    h, w = a.shape
    half = (win - 1) / 2

    def sample(img, x, y):
        ix, iy = math.floor(x), math.floor(y)
        fa, fb = x - ix, y - iy
        s = img[iy + pad:iy + pad + win + 1, ix + pad:ix + pad + win + 1]
        return ((1 - fa) * (1 - fb) * s[:-1, :-1] + fa * (1 - fb) * s[:-1, 1:]
                + (1 - fa) * fb * s[1:, :-1] + fa * fb * s[1:, 1:])

    def out(x, y):
        return x < -win or y < -win or math.floor(x) >= w or math.floor(y) >= h

    x0, y0 = p[0] - half, p[1] - half
    if out(x0, y0):
        return guess, False
    t, gx, gy = 32 * sample(ap, x0, y0), sample(dx, x0, y0), sample(dy, x0, y0)
    g11, g12, g22 = (gx * gx).sum() / 2**20, (gx * gy).sum() / 2**20, (gy * gy).sum() / 2**20
    me = (g11 + g22 - math.sqrt((g11 - g22) ** 2 + 4 * g12 ** 2)) / (2 * win * win)
    if me < min_eig:
        return guess, False
    x, y = guess[0] - half, guess[1] - half
    prev = None
    for j in range(iters):
        if out(x, y):
            return np.array([x + half, y + half]), False
        d = 32 * sample(bp, x, y) - t
        b1, b2 = (d * gx).sum() / 2**20, (d * gy).sum() / 2**20
        det = g11 * g22 - g12 ** 2
        ddx, ddy = (g12 * b2 - g22 * b1) / det, (g12 * b1 - g11 * b2) / det
        x, y = x + ddx, y + ddy
        if ddx * ddx + ddy * ddy <= eps * eps:
            break
        if prev is not None and abs(ddx + prev[0]) < 0.01 and abs(ddy + prev[1]) < 0.01:
            x, y = x - ddx / 2, y - ddy / 2
            break
        prev = (ddx, ddy)
    return np.array([x + half, y + half]), True


@pytest.mark.parametrize("shift", [(0.37, -0.61), (2.3, 1.7), (-1.45, 0.2)])
@pytest.mark.parametrize("window", [9, 15])
def test_lk_known_subpixel_shifts_as_accurate_as_cv2(shift, window):
    """Exactly rendered subpixel shifts: within 0.05 px of the truth (median), status as cv2's,
    the same position as cv2's to its fixed-point rounding."""
    a, b = _waves(320, 240), _waves(320, 240, shift)
    rng = np.random.default_rng(2)
    p0 = rng.uniform(20, [300, 220], (150, 2)).astype(np.float32)
    p0[:75] = np.rint(p0[:75])              # keyframe points sit on whole pixels
    truth = p0 + np.float32(shift)
    guess = p0 + rng.normal(0, 0.5, p0.shape).astype(np.float32)
    qc, sc = _cv2_lk(a, b, p0, guess, window)
    q, st = lk_track(lk_templates(a, p0, window), b, guess)
    assert (st == sc).all() and st.mean() > 0.9
    err = np.hypot(*(q - truth)[st].T)
    err_cv = np.hypot(*(qc - truth)[st].T)
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.1
    assert np.median(err) <= np.median(err_cv) + 0.005
    assert np.percentile(np.hypot(*(q - qc)[st].T), 95) < 0.01


def test_lk_matches_the_independent_reference():
    """The kernel against _ref_lk (float64, whole-image cv2.Scharr): same status, same
    position to 1e-3 px, inside and at the border (reflected image, zero derivatives)."""
    a, b = _waves(96, 80, seed=3), _waves(96, 80, (0.8, -0.4), seed=3)
    pts = np.float32([[40.0, 30.0], [41.3, 33.7], [2.0, 3.0], [0.4, 70.6], [93.5, 40.2],
                      [-3.0, 10.0], [95.0, 79.0], [60.2, 1.1]])
    guess = pts + np.float32([0.5, -0.2])
    q, st = lk_track(lk_templates(a, pts, 9), b, guess)
    for i in range(len(pts)):
        qr, sr = _ref_lk(a, b, pts[i].astype(np.float64), guess[i].astype(np.float64), 9)
        assert st[i] == sr, i
        if sr:
            assert np.abs(q[i] - qr).max() < 1e-3, (i, q[i], qr)
    qc, sc = _cv2_lk(a, b, pts, guess, 9)
    assert (st == sc).all()
    assert np.abs(q - qc)[st].max() < 0.02


def test_lk_python_loops_equal_the_compiled_kernels():
    """The pure-Python loops (the fallback without numba) give what the kernels give."""
    a, b = _waves(64, 48, seed=4), _waves(64, 48, (0.3, 0.6), seed=4)
    pts = np.float32([[30.0, 20.0], [10.5, 12.25], [1.0, 46.0], [62.7, 3.3]])
    t = lk_templates(a, pts, 9)
    n = len(pts)
    tpl, gx, gy = (np.empty((n, 81), np.float32) for _ in range(3))
    g, ok = np.zeros((n, 3)), np.zeros(n, bool)
    lk_mod._templates_loop(a, pts, 9, 1e-4, tpl, gx, gy, g, ok)
    assert (ok == t.ok).all()
    assert np.allclose(tpl, t.tpl, atol=1e-3) and np.allclose(gx, t.gx, atol=1e-3)
    assert np.allclose(gy, t.gy, atol=1e-3) and np.allclose(g, t.g, rtol=1e-5)
    q, st = lk_track(t, b, pts)
    out, status = pts.copy(), np.zeros(n, bool)
    lk_mod._track_loop(b, tpl, gx, gy, g, ok, np.arange(n), 9, 10, 0.02 ** 2, out, status)
    assert (status == st).all() and np.abs(out - q).max() < 1e-3


def test_lk_edge_cases():
    """Flat image: no template (status 0); a window off the image or a NaN point: status 0,
    the guess returned; zero points; a guess mismatch raises."""
    flat = np.full((60, 80), 100, np.uint8)
    p = np.float32([[40.0, 30.0], [10.0, 10.0]])
    t = lk_templates(flat, p, 9)
    assert not t.ok.any()
    q, st = lk_track(t, flat, p)
    assert not st.any() and (q == p).all()
    a = _waves(80, 60, seed=5)
    p = np.float32([[40.0, 30.0], [-20.0, 5.0], [np.nan, 3.0], [40.0, 30.0]])
    g = np.float32([[40.2, 30.1], [10.0, 5.0], [5.0, 5.0], [40.0, 200.0]])
    t = lk_templates(a, p, 9)
    assert list(t.ok) == [True, False, False, True]
    q, st = lk_track(t, a, g)
    assert list(st) == [True, False, False, False]
    assert np.abs(q[0] - [40.0, 30.0]).max() < 0.05 and (q[1] == g[1]).all()
    qc, sc = _cv2_lk(a, a, p[[0, 1, 3]], g[[0, 1, 3]], 9)
    assert list(sc) == [True, False, False]
    e = lk_templates(a, np.zeros((0, 2), np.float32), 9)
    q, st = lk_track(e, a, np.zeros((0, 2), np.float32))
    assert q.shape == (0, 2) and st.shape == (0,)
    with pytest.raises(ValueError, match="guess has shape"):
        lk_track(t, a, np.zeros((3, 2), np.float32))


@pytest.mark.parametrize("levels,window", [(0, 9), (2, 15), (3, 9)])
def test_track_klt_numba_and_cv2_agree(levels, window):
    """track_klt's two implementations (pyramid, forward-backward check) agree on status for
    nearly all points and on positions to rounding, from a 3 px off guess with the pyramid."""
    a, b = _waves(320, 240, seed=6), _waves(320, 240, (3.2, -2.6) if levels else (0.7, -0.4),
                                           seed=6)
    rng = np.random.default_rng(7)
    p0 = np.rint(rng.uniform(-5, [325, 245], (200, 2))).astype(np.float32)
    q1, ok1 = track_klt(a, b, p0, p0.copy(), window, levels, 0.5, "cv2")
    q2, ok2 = track_klt(a, b, p0, p0.copy(), window, levels, 0.5, "numba")
    assert (ok1 == ok2).mean() > 0.98 and ok2.mean() > 0.8
    both = ok1 & ok2
    assert np.percentile(np.hypot(*(q1 - q2)[both].T), 95) < 0.01
    with pytest.raises(ValueError, match="impl"):
        track_klt(a, b, p0, p0, window, levels, 0.5, "own")


def test_keyframe_template_cache_equals_fresh_templates():
    """KltImages.templates: the subset rows of the per-keyframe cache track exactly like
    templates made afresh; made once per point (a second call adds none)."""
    from companion.config import Config
    from companion.core.odometry.klt import KltImages
    kc = Config().odometry.klt
    a, b = _waves(320, 240, seed=8), _waves(320, 240, (1.4, 0.9), seed=8)
    kfi, cur = KltImages(a, kc), KltImages(b, kc)
    rng = np.random.default_rng(9)
    pts = np.rint(rng.uniform(30, [290, 210], (100, 2))).astype(np.float32)
    for sel in (np.arange(10, 42), np.arange(0, 100, 3), None):
        tl = kfi.templates("coarse_half", pts, sel, 15, 2, 0.5)
        sub = pts if sel is None else pts[sel]
        for lev, t in enumerate(tl):
            fresh = lk_templates(kfi.pyramid("coarse_half", 2, 15)[lev], sub * 0.5 / 2**lev, 15)
            guess = sub * 0.5 / 2**lev
            q1, s1 = lk_track(t, cur.pyramid("coarse_half", 2, 15)[lev], guess)
            q2, s2 = lk_track(fresh, cur.pyramid("coarse_half", 2, 15)[lev], guess)
            assert (s1 == s2).all() and (q1 == q2).all()
    c = kfi._lk[("coarse_half", 2, 15, 0.5)]
    assert all(c.complete) and all(h.all() for h in c.have)
    assert kfi.templates("fine", pts, None, 9, 0)[0] is kfi.templates("fine", pts, None, 9, 0)[0]


def test_the_vo_with_the_numba_fine_pass_tracks_like_cv2s():
    """[odometry.klt] lk = "numba" through the whole VO (the keyframe's templates cached, the
    backward pass on the kept points): every frame of a synthetic tilted line tracked, positions
    within a few cm of the cv2 path's."""
    from companion.config import Config
    from companion.core.geometry import Camera
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.synthetic import PlanarWorld, make_flight, procedural_texture
    world = PlanarWorld(procedural_texture(1536, seed=4), 0.05)
    cam = Camera.from_config(Config().camera)
    seq = make_flight("line", 60, cam, world, seed=1, speed=6.0, altitude=22.0, tilt_deg=6.0)
    pos = {}
    for lk in ("numba", "cv2"):
        vo = VisualOdometry(Config().replace(odometry={"klt": {"lk": lk}}), cam)
        est = [vo.process(s.frame, s.t, s.attitude, s.altitude) for s in seq]
        assert all(e.status.value in ("ok", "init") for e in est), [e.message for e in est]
        pos[lk] = np.array([e.position[:2] for e in est])
    assert np.abs(pos["numba"] - pos["cv2"]).max() < 0.05
