"""Pyramidal Lucas-Kanade tracking of the keyframe's points straight from the keyframe image
(never chained frame to frame), with the predicted positions as initial flow and a
forward-backward check. Pure (arrays in, arrays out).

The LK itself is our own numba kernel (:func:`_lk`), written to do what OpenCV's
``calcOpticalFlowPyrLK`` does (iterative LK per pyramid level from the coarsest, 14-bit
fixed-point bilinear weights, image values x 32 and Scharr derivatives of the template image,
reflect-101 borders for the images and zero derivatives outside them, the same minimum-eigenvalue
test, stopping rules and half-step on oscillation), so its results are those of OpenCV to
within float rounding (``tests/test_odometry.py`` compares them). Why not OpenCV's: its Python
binding takes no prebuilt pyramid, so each call rebuilt both pyramids and the template's
derivatives over the whole image (~0.2 ms at level 0, ~0.8 ms with 3 levels on 640x480, four
calls per frame). Here a :class:`Pyramid` is built once per image (the keyframe's once per
keyframe, the frame's once per frame, shared by the coarse, fine and retry passes) and the
derivatives are computed only inside the windows.
"""
from __future__ import annotations

import cv2
import numpy as np

try:  # numba is a core dependency; the pure-Python fallback only keeps imports working
    from numba import njit as _njit
except ImportError:  # pragma: no cover
    _njit = None

__all__ = ["track_klt", "Pyramid", "build_pyramid", "lk_track", "Templates", "klt_templates"]


class Pyramid:
    """Gaussian pyramid of one (H, W) uint8 image.

    ``base``: the image, flattened (a view when it is C-contiguous); ``buf``: levels 1.. in one
    flat uint8 buffer, each with a reflect-101 border of ``pads[l]`` px (so that LK windows at
    the small levels need no border tests): level l >= 1 is
    ``buf[offs[l]:...]`` as (hs[l] + 2 pads[l], ws[l] + 2 pads[l]); level l+1 = cv2.pyrDown of
    level l (size ((W+1)//2, (H+1)//2)), as OpenCV's buildOpticalFlowPyramid makes them;
    ``pads[0]`` = 0."""
    __slots__ = ("base", "buf", "offs", "hs", "ws", "pads")

    def __init__(self, base, buf, offs, hs, ws, pads):
        self.base, self.buf, self.offs, self.hs, self.ws, self.pads = base, buf, offs, hs, ws, pads

    @property
    def levels(self) -> int:
        """Levels above the base."""
        return len(self.hs) - 1

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.hs[0]), int(self.ws[0])

    def level(self, k: int) -> np.ndarray:
        """(hs[k], ws[k]) view of level k (without its border)."""
        h, w = int(self.hs[k]), int(self.ws[k])
        if k == 0:
            return self.base.reshape(h, w)
        p, o = int(self.pads[k]), int(self.offs[k])
        full = self.buf[o:o + (h + 2 * p) * (w + 2 * p)].reshape(h + 2 * p, w + 2 * p)
        return full[p:p + h, p:p + w]


def _max_level(h: int, w: int, levels: int, window: int) -> int:
    """OpenCV's rule: a level exists only while both its sides exceed the window."""
    n = 0
    while n < levels:
        h, w = (h + 1) // 2, (w + 1) // 2
        if w <= window or h <= window:
            break
        n += 1
    return n


def build_pyramid(image: np.ndarray, levels: int, window: int = 5) -> Pyramid:
    """Pyramid of ``levels`` levels above the base (fewer if a level's side would not exceed
    ``window``, OpenCV's rule); levels >= 1 get a border of window + 1 px. image: (H, W) uint8
    (not copied if C-contiguous: do not modify it while the pyramid is in use)."""
    image = np.ascontiguousarray(image, np.uint8)
    h, w = image.shape
    n = _max_level(h, w, int(levels), int(window))
    p = int(window) + 1
    hs, ws = [h], [w]
    for _ in range(n):
        hs.append((hs[-1] + 1) // 2)
        ws.append((ws[-1] + 1) // 2)
    pads = np.array([0] + [p] * n, np.int64)
    offs = np.zeros(n + 1, np.int64)
    for k in range(2, n + 1):
        offs[k] = offs[k - 1] + (hs[k - 1] + 2 * p) * (ws[k - 1] + 2 * p)
    size = int(offs[n] + (hs[n] + 2 * p) * (ws[n] + 2 * p)) if n else 0
    buf = np.empty(size, np.uint8)
    pyr = Pyramid(image.reshape(-1), buf, offs, np.array(hs, np.int64), np.array(ws, np.int64), pads)
    prev = image
    for k in range(1, n + 1):
        small = cv2.pyrDown(prev, dstsize=(ws[k], hs[k]))
        o = int(offs[k])
        full = buf[o:o + (hs[k] + 2 * p) * (ws[k] + 2 * p)].reshape(hs[k] + 2 * p, ws[k] + 2 * p)
        full[...] = cv2.copyMakeBorder(small, p, p, p, p, cv2.BORDER_REFLECT_101)
        prev = small
    return pyr


_uintp = np.uintp
_U1 = np.uintp(1)
_U2 = np.uintp(2)


def _refl(i, n):
    """Reflect-101 index (|offset| < n assumed)."""
    if i < 0:
        return -i
    if i >= n:
        return 2 * n - 2 - i
    return i


def _templates_py(p_base, p_buf, po, ph, pw, pp, p0, win, max_level, T, TX, TY, A, code):
    """LK templates of the points p0 (N, 2) float32 in a pyramid (p_base level 0, p_buf levels
    >= 1 at offsets po, sizes ph, pw; see :class:`Pyramid`), levels 0..max_level: T, TX, TY
    (N, L+1, win*win) float64 (passed flat) -- the window's grey values x 32 and Scharr derivatives,
    bilinearly interpolated at the point with OpenCV's 14-bit weights and descaling (integer
    values) --, A (N, L+1, 3) float32 the structure tensor (A11, A12, A22, OpenCV's scale),
    code (N, L+1) uint8: 0 = window off the image, 2 = usable. The Scharr derivatives are
    computed inside the window only; out of the image grey values are reflect-101 and
    derivatives 0 (as OpenCV's padded pyramids). Integer-valued sums are held in float64
    (exact; numba would widen int32 products to int64, which does not vectorise) and indexed
    by unsigned offsets (no negative-index wrap-around, which blocks vectorisation too)."""
    n = p0.shape[0]
    g = win + 1
    ug = _uintp(g)
    uwin = _uintp(win)
    gi = np.empty(g * g, np.float64)        # template grey values on the integer grid
    gx = np.empty(g * g, np.float64)        # its Scharr derivatives (0 outside the image)
    gy = np.empty(g * g, np.float64)
    half = np.float32((win - 1) * 0.5)
    one = np.float32(1.0)
    wscale = np.float32(16384.0)
    fscale = np.float32(1.0 / (1 << 20))
    for level in range(max_level, -1, -1):
        pb = p_base if level == 0 else p_buf
        o, H, W, pad = po[level], ph[level], pw[level], pp[level]
        stride = W + 2 * pad                  # padded levels: reflect-101 border of pad px
        org = o + pad * stride + pad          # index of pixel (0, 0)
        uW = _uintp(stride)
        sc = np.float32(1.0 / (1 << level))
        for i in range(n):
            tb = _uintp((i * (max_level + 1) + level) * win * win)   # this window in T, TX, TY
            prx = p0[i, 0] * sc - half
            pry = p0[i, 1] * sc - half
            ix = int(np.floor(prx))
            iy = int(np.floor(pry))
            if ix < -win or ix >= W or iy < -win or iy >= H:
                code[i, level] = 0
                continue
            code[i, level] = 2
            # ---- template grid: grey and Scharr derivatives at (ix + xx, iy + yy), 0 <= xx, yy <= win
            interior = ix >= 1 and iy >= 1 and ix + g < W and iy + g < H
            if interior or pad > win:
                for yy in range(g):
                    rm = _uintp(org + (iy + yy - 1) * stride + ix - 1)   # row above, from column ix - 1
                    r0 = rm + uW
                    rp = r0 + uW
                    k0 = _uintp(yy * g)
                    if g == 16:                       # the default coarse window (15 px)
                        _grow16(pb, rm, r0, rp, gi, gx, gy, k0)
                        continue
                    for xx in range(ug):
                        am = float(pb[rm + xx])
                        ac = float(pb[rm + xx + _U1])
                        ap = float(pb[rm + xx + _U2])
                        bm = float(pb[r0 + xx])
                        bp = float(pb[r0 + xx + _U2])
                        cm = float(pb[rp + xx])
                        cc = float(pb[rp + xx + _U1])
                        cp = float(pb[rp + xx + _U2])
                        gi[k0 + xx] = float(pb[r0 + xx + _U1])
                        gx[k0 + xx] = 3.0 * (ap + cp - am - cm) + 10.0 * (bp - bm)
                        gy[k0 + xx] = 3.0 * (cm - am + cp - ap) + 10.0 * (cc - ac)
                if not interior:              # padded level: derivatives are 0 off the image
                    for yy in range(g):
                        y = iy + yy
                        for xx in range(g):
                            x = ix + xx
                            if x < 0 or y < 0 or x >= W or y >= H:
                                gx[yy * g + xx] = 0.0
                                gy[yy * g + xx] = 0.0
            else:
                for yy in range(g):
                    y = iy + yy
                    for xx in range(g):
                        x = ix + xx
                        k = yy * g + xx
                        gi[k] = float(pb[org + _refl(y, H) * stride + _refl(x, W)])
                        if x < 0 or y < 0 or x >= W or y >= H:
                            gx[k] = 0.0
                            gy[k] = 0.0
                        else:
                            ym = y - 1 if y > 0 else (1 if H > 1 else 0)
                            yp = y + 1 if y < H - 1 else (H - 2 if H > 1 else 0)
                            xm = x - 1 if x > 0 else (1 if W > 1 else 0)
                            xp = x + 1 if x < W - 1 else (W - 2 if W > 1 else 0)
                            a_ = org + ym * stride
                            b_ = org + y * stride
                            c_ = org + yp * stride
                            gx[k] = (3.0 * (float(pb[a_ + xp]) + float(pb[c_ + xp])
                                            - float(pb[a_ + xm]) - float(pb[c_ + xm]))
                                     + 10.0 * (float(pb[b_ + xp]) - float(pb[b_ + xm])))
                            gy[k] = (3.0 * (float(pb[c_ + xm]) - float(pb[a_ + xm])
                                            + float(pb[c_ + xp]) - float(pb[a_ + xp]))
                                     + 10.0 * (float(pb[c_ + x]) - float(pb[a_ + x])))
            # ---- interpolated template (OpenCV's 14-bit weights and descaling)
            a = np.float32(prx - np.float32(ix))
            b = np.float32(pry - np.float32(iy))
            w00 = np.int32(np.rint((one - a) * (one - b) * wscale))
            w01 = np.int32(np.rint(a * (one - b) * wscale))
            w10 = np.int32(np.rint((one - a) * b * wscale))
            w11 = np.int32(16384) - w00 - w01 - w10
            f00, f01, f10, f11 = float(w00), float(w01), float(w10), float(w11)
            a11 = 0.0
            a12 = 0.0
            a22 = 0.0
            for yy in range(win):
                k0 = _uintp(yy * g)
                t0 = _uintp(yy * win)
                if win == 15:
                    c11, c12, c22 = _trow15(gi, gx, gy, k0, f00, f01, f10, f11, T, TX, TY, tb + t0)
                    a11 += c11
                    a12 += c12
                    a22 += c22
                    continue
                for xx in range(uwin):
                    k = k0 + xx
                    v = gi[k] * f00 + gi[k + _U1] * f01 + gi[k + ug] * f10 + gi[k + ug + _U1] * f11
                    vx = gx[k] * f00 + gx[k + _U1] * f01 + gx[k + ug] * f10 + gx[k + ug + _U1] * f11
                    vy = gy[k] * f00 + gy[k + _U1] * f01 + gy[k + ug] * f10 + gy[k + ug + _U1] * f11
                    v = np.floor((v + 256.0) * (1.0 / 512.0))
                    vx = np.floor((vx + 8192.0) * (1.0 / 16384.0))
                    vy = np.floor((vy + 8192.0) * (1.0 / 16384.0))
                    T[tb + t0 + xx] = v
                    TX[tb + t0 + xx] = vx
                    TY[tb + t0 + xx] = vy
                    a11 += vx * vx
                    a12 += vx * vy
                    a22 += vy * vy
            A[i, level, 0] = np.float32(a11) * fscale
            A[i, level, 1] = np.float32(a12) * fscale
            A[i, level, 2] = np.float32(a22) * fscale


def _iterate_py(T, TX, TY, A, code, n_base, n_buf, no, nh, nw, npd, p0, p1, status, win, max_level,
                max_iter, eps2, min_eig):
    """The LK iterations of :func:`_templates_py`'s templates into the next pyramid (n_*),
    levels max_level..0 (coarse to fine), what cv2.calcOpticalFlowPyrLK does with
    OPTFLOW_USE_INITIAL_FLOW: p1 (N, 2) float32 initial guesses, overwritten by the result;
    status (N,) uint8, set to 0 where tracking failed (window off the image, minimum
    eigenvalue below min_eig at level 0); eps2: squared step limit (px^2)."""
    n = p0.shape[0]
    nlev = A.shape[1] - 1              # levels the templates hold (>= max_level)
    uwin = _uintp(win)
    half = np.float32((win - 1) * 0.5)
    one = np.float32(1.0)
    wscale = np.float32(16384.0)
    fscale = np.float32(1.0 / (1 << 20))
    area2 = np.float32(2.0 * win * win)
    for level in range(max_level, -1, -1):
        nb = n_base if level == 0 else n_buf
        oj, HJ, WJ, padj = no[level], nh[level], nw[level], npd[level]
        sj = WJ + 2 * padj
        orgj = oj + padj * sj + padj
        uWJ = _uintp(sj)
        sc = np.float32(1.0 / (1 << level))
        for i in range(n):
            if level == max_level:
                nx = p1[i, 0] * sc
                ny = p1[i, 1] * sc
            else:
                nx = p1[i, 0] * np.float32(2.0)
                ny = p1[i, 1] * np.float32(2.0)
            p1[i, 0] = nx
            p1[i, 1] = ny
            if code[i, level] == 0:
                if level == 0:
                    status[i] = 0
                continue
            tb = _uintp((i * (nlev + 1) + level) * win * win)   # this window in T, TX, TY
            A11 = A[i, level, 0]
            A12 = A[i, level, 1]
            A22 = A[i, level, 2]
            D = A11 * A22 - A12 * A12
            me = (A22 + A11 - np.sqrt((A11 - A22) * (A11 - A22) + np.float32(4.0) * A12 * A12)) / area2
            if me < min_eig or D < np.float32(1.1920929e-07):
                if level == 0:
                    status[i] = 0
                continue
            D = one / D
            nx = nx - half
            ny = ny - half
            pdx_ = np.float32(0.0)
            pdy_ = np.float32(0.0)
            for j in range(max_iter):
                jx = int(np.floor(nx))
                jy = int(np.floor(ny))
                if jx < -win or jx >= WJ or jy < -win or jy >= HJ:
                    if level == 0:
                        status[i] = 0
                    break
                a = np.float32(nx - np.float32(jx))
                b = np.float32(ny - np.float32(jy))
                w00 = np.int32(np.rint((one - a) * (one - b) * wscale))
                w01 = np.int32(np.rint(a * (one - b) * wscale))
                w10 = np.int32(np.rint((one - a) * b * wscale))
                w11 = np.int32(16384) - w00 - w01 - w10
                f00, f01, f10, f11 = float(w00), float(w01), float(w10), float(w11)
                b1 = 0.0
                b2 = 0.0
                if padj >= win or (jx >= 0 and jy >= 0 and jx + win < WJ and jy + win < HJ):
                    for yy in range(win):
                        r0 = _uintp(orgj + (jy + yy) * sj + jx)
                        r1 = r0 + uWJ
                        t0 = _uintp(yy * win)
                        if win == 15:                 # the default coarse window: a fixed-length
                            c1, c2 = _jrow15(nb, r0, r1, f00, f01, f10, f11, T, TX, TY, tb + t0)
                            b1 += c1                  # row vectorises fully (~1.7x faster)
                            b2 += c2
                            continue
                        for xx in range(uwin):
                            x1 = xx + _U1
                            v = (float(nb[r0 + xx]) * f00 + float(nb[r0 + x1]) * f01
                                 + float(nb[r1 + xx]) * f10 + float(nb[r1 + x1]) * f11)
                            k = tb + t0 + xx
                            diff = np.floor((v + 256.0) * (1.0 / 512.0)) - T[k]
                            b1 += diff * TX[k]
                            b2 += diff * TY[k]
                else:
                    for yy in range(win):
                        y = jy + yy
                        ya = orgj + _refl(y, HJ) * sj
                        yb = orgj + _refl(y + 1, HJ) * sj
                        for xx in range(win):
                            x = jx + xx
                            xa = _refl(x, WJ)
                            xb = _refl(x + 1, WJ)
                            v = (float(nb[ya + xa]) * f00 + float(nb[ya + xb]) * f01
                                 + float(nb[yb + xa]) * f10 + float(nb[yb + xb]) * f11)
                            k = tb + _uintp(yy * win + xx)
                            diff = np.floor((v + 256.0) * (1.0 / 512.0)) - T[k]
                            b1 += diff * TX[k]
                            b2 += diff * TY[k]
                B1 = np.float32(b1) * fscale
                B2 = np.float32(b2) * fscale
                dx = (A12 * B2 - A22 * B1) * D
                dy = (A12 * B1 - A11 * B2) * D
                nx = nx + dx
                ny = ny + dy
                p1[i, 0] = nx + half
                p1[i, 1] = ny + half
                if float(dx) * float(dx) + float(dy) * float(dy) <= eps2:
                    break
                if j > 0 and abs(dx + pdx_) < 0.01 and abs(dy + pdy_) < 0.01:
                    p1[i, 0] -= dx * np.float32(0.5)
                    p1[i, 1] -= dy * np.float32(0.5)
                    break
                pdx_ = dx
                pdy_ = dy
            if level == 0 and status[i] != 0:
                # OpenCV's final check: the window at the result must still touch the image
                jx = int(np.floor(p1[i, 0] - half))
                jy = int(np.floor(p1[i, 1] - half))
                if jx < -win or jx >= WJ or jy < -win or jy >= HJ:
                    status[i] = 0


def _grow16(pb, rm, r0, rp, gi, gx, gy, k0):
    """One row of the template grid (grey, Scharr x/y) for a 15 px window (16 grid columns),
    as in :func:`_templates_py` with a constant trip count."""
    for xx in range(_uintp(16)):
        am = float(pb[rm + xx])
        ac = float(pb[rm + xx + _U1])
        ap = float(pb[rm + xx + _U2])
        bm = float(pb[r0 + xx])
        bp = float(pb[r0 + xx + _U2])
        cm = float(pb[rp + xx])
        cc = float(pb[rp + xx + _U1])
        cp = float(pb[rp + xx + _U2])
        gi[k0 + xx] = float(pb[r0 + xx + _U1])
        gx[k0 + xx] = 3.0 * (ap + cp - am - cm) + 10.0 * (bp - bm)
        gy[k0 + xx] = 3.0 * (cm - am + cp - ap) + 10.0 * (cc - ac)


def _trow15(gi, gx, gy, k0, f00, f01, f10, f11, T, TX, TY, t0):
    """One row of the interpolated 15 px template and its structure-tensor sums (see
    :func:`_templates_py`), constant trip count."""
    a11 = 0.0
    a12 = 0.0
    a22 = 0.0
    g = _uintp(16)
    for xx in range(_uintp(15)):
        k = k0 + xx
        v = gi[k] * f00 + gi[k + _U1] * f01 + gi[k + g] * f10 + gi[k + g + _U1] * f11
        vx = gx[k] * f00 + gx[k + _U1] * f01 + gx[k + g] * f10 + gx[k + g + _U1] * f11
        vy = gy[k] * f00 + gy[k + _U1] * f01 + gy[k + g] * f10 + gy[k + g + _U1] * f11
        v = np.floor((v + 256.0) * (1.0 / 512.0))
        vx = np.floor((vx + 8192.0) * (1.0 / 16384.0))
        vy = np.floor((vy + 8192.0) * (1.0 / 16384.0))
        T[t0 + xx] = v
        TX[t0 + xx] = vx
        TY[t0 + xx] = vy
        a11 += vx * vx
        a12 += vx * vy
        a22 += vy * vy
    return a11, a12, a22


def _jrow15(nb, r0, r1, f00, f01, f10, f11, T, TX, TY, k0):
    """One window row of the LK step sums for a 15 px window (the loop of :func:`_iterate_py`
    with a constant trip count, which LLVM vectorises without a scalar remainder)."""
    b1 = 0.0
    b2 = 0.0
    for xx in range(_uintp(15)):
        x1 = xx + _U1
        v = (float(nb[r0 + xx]) * f00 + float(nb[r0 + x1]) * f01
             + float(nb[r1 + xx]) * f10 + float(nb[r1 + x1]) * f11)
        k = k0 + xx
        diff = np.floor((v + 256.0) * (1.0 / 512.0)) - T[k]
        b1 += diff * TX[k]
        b2 += diff * TY[k]
    return b1, b2


if _njit is not None:
    _refl = _njit(cache=True, nogil=True, inline="always")(_refl)
    _fm = {"reassoc", "contract"}
    _jrow15 = _njit(cache=True, nogil=True, inline="always", fastmath=_fm)(_jrow15)
    _trow15 = _njit(cache=True, nogil=True, inline="always", fastmath=_fm)(_trow15)
    _grow16 = _njit(cache=True, nogil=True, inline="always", fastmath=_fm)(_grow16)
    # reassociation only lets LLVM vectorise the window sums: they add integers held exactly
    # in float64, so the order does not change them
    _templates = _njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})(_templates_py)
    _iterate = _njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})(_iterate_py)
else:  # pragma: no cover
    _templates, _iterate = _templates_py, _iterate_py


class Templates:
    """LK templates of fixed points in one image (:func:`klt_templates`): reused by every pass
    that tracks the same points from the same image (the keyframe's, frame after frame)."""
    __slots__ = ("pts", "window", "levels", "T", "TX", "TY", "A", "code", "shape")

    def __init__(self, pts, window, levels, T, TX, TY, A, code, shape):
        self.pts, self.window, self.levels = pts, window, levels
        self.T, self.TX, self.TY, self.A, self.code, self.shape = T, TX, TY, A, code, shape


def klt_templates(image, pts: np.ndarray, window: int, levels: int) -> Templates:
    """Templates of ``pts`` (N, 2) in ``image`` ((H, W) uint8 or :class:`Pyramid`) for LK with
    this window and up to ``levels`` levels (fewer by OpenCV's rule)."""
    P = _as_pyramid(image, levels, window)
    h, w = P.shape
    lv = min(int(levels), P.levels, _max_level(h, w, int(levels), int(window)))
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 2))
    n, k = len(p0), int(window) * int(window)
    T = np.empty((n, lv + 1, k), np.float64)
    TX = np.empty((n, lv + 1, k), np.float64)
    TY = np.empty((n, lv + 1, k), np.float64)
    A = np.zeros((n, lv + 1, 3), np.float32)
    code = np.zeros((n, lv + 1), np.uint8)
    if n:
        _templates(P.base, P.buf, P.offs, P.hs, P.ws, P.pads, p0, int(window), lv, T.reshape(-1),
                   TX.reshape(-1), TY.reshape(-1), A, code)
    return Templates(p0, int(window), lv, T, TX, TY, A, code, (h, w))


def _as_pyramid(image, levels: int, window: int) -> Pyramid:
    if isinstance(image, Pyramid):
        return image
    return build_pyramid(image, levels, window)


def lk_track(prev, nxt, pts: np.ndarray, guess: np.ndarray, window: int = 21, levels: int = 3,
             max_iter: int = 10, eps: float = 0.02, min_eig: float = 1e-4,
             templates: Templates | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One LK pass (what cv2.calcOpticalFlowPyrLK does with OPTFLOW_USE_INITIAL_FLOW).

    prev, nxt: (H, W) uint8 images or :class:`Pyramid` of them; pts (N, 2) in prev; guess (N, 2)
    initial positions in nxt. Returns (positions (N, 2) float32, status (N,) bool). Uses at
    most ``levels`` levels, fewer if a pyramid has fewer or a level's side would not exceed the
    window (OpenCV's rule). ``templates``: :func:`klt_templates` of these pts in prev (prev is
    then not read; pass None for it)."""
    J = _as_pyramid(nxt, levels, window)
    h, w = J.shape
    if templates is None:
        templates = klt_templates(prev, pts, window, levels)
    elif templates.window != int(window) or len(templates.pts) != len(pts):
        raise ValueError(f"templates are for window {templates.window} and {len(templates.pts)} "
                         f"points, not {window} and {len(pts)}")
    if templates.shape != (h, w):
        raise ValueError(f"images differ in size: {templates.shape} vs {(h, w)}")
    lv = min(int(levels), templates.levels, J.levels)
    p0 = templates.pts
    p1 = np.array(np.asarray(guess, np.float32).reshape(-1, 2), np.float32, order="C")
    st = np.ones(len(p0), np.uint8)
    if len(p0):
        tp = templates
        _iterate(tp.T.reshape(-1), tp.TX.reshape(-1), tp.TY.reshape(-1), tp.A, tp.code, J.base, J.buf, J.offs, J.hs, J.ws, J.pads, p0, p1, st,
                 int(window), lv, int(max_iter), float(eps) ** 2, np.float32(min_eig))
    return p1, st.astype(bool)


def track_klt(kf_image, image, pts: np.ndarray, predicted: np.ndarray,
              window: int = 21, levels: int = 3, fb_px: float = 0.5,
              kf_pyramid=None, kf_templates: Templates | None = None, impl: str = "own"
              ) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` (N, 2) of ``kf_image`` into ``image`` starting from ``predicted`` (N, 2).

    kf_image, image: (H, W) uint8 or their :class:`Pyramid` (build them once with
    :func:`build_pyramid` when several passes share an image); ``kf_pyramid`` (older name)
    replaces kf_image if given; ``kf_templates``: :func:`klt_templates` of pts in kf_image with
    this window and levels (built once per keyframe; then only the backward pass makes
    templates). Returns (tracked (N, 2) float32, ok (N,) bool): ok where both LK passes (at
    most 10 iterations per level, until a step < 0.02 px) converged, the point is inside the
    image and the forward-backward error is below ``fb_px``."""
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    src = kf_pyramid if kf_pyramid is not None else kf_image
    if impl == "opencv":
        return _track_cv2(src, image, pts, predicted, window, levels, fb_px)
    if impl != "own":
        raise ValueError(f"impl must be 'own' or 'opencv', not {impl!r}")
    P = _as_pyramid(src, levels, window)
    J = _as_pyramid(image, levels, window)
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 2))
    q, st1 = lk_track(P, J, p0, predicted, window, levels, templates=kf_templates)
    p0b, st2 = lk_track(J, P, q, p0, window, levels)
    fb = np.sqrt(((p0b - p0) ** 2).sum(-1))
    h, w = J.shape
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    ok = st1 & st2 & (fb < fb_px) & inside & np.isfinite(fb)
    return q, ok


def _base(image) -> np.ndarray:
    return image.level(0) if isinstance(image, Pyramid) else np.asarray(image)


def _track_cv2(kf_image, image, pts, predicted, window, levels, fb_px):
    """:func:`track_klt` with cv2.calcOpticalFlowPyrLK (forward and backward pass from the
    given guesses, at most 10 iterations per level or a step < 0.02 px); a :class:`Pyramid`
    stands for its level 0 (cv2 builds its own pyramids: its Python binding takes none)."""
    I0, I1 = _base(kf_image), _base(image)
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 1, 2))
    p1 = np.array(np.asarray(predicted, np.float32).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02)
    win = (int(window), int(window))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(I0, I1, p0, p1, winSize=win, maxLevel=int(levels),
                                          criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(I1, I0, p1, p0.copy(), winSize=win,
                                           maxLevel=int(levels), criteria=crit,
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.sqrt(((p0b - p0) ** 2).sum(-1)).ravel()
    q = p1.reshape(-1, 2)
    h, w = I1.shape[:2]
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_px) & inside & np.isfinite(fb)
    return q, ok
