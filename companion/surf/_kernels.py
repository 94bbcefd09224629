"""Compiled SURF kernels (numba, ``cache=True, nogil=True``). Internal: use :mod:`companion.surf`.

Conventions (as OpenCV's xfeatures2d ``surf.cpp``):
- ``S`` is the integral image, shape (H+1, W+1): ``S[r, c]`` = sum of ``img[:r, :c]``. int32 for
  uint8 images that fit (sums below 2**31), float64 otherwise. Kernels are generic over both.
- A box ``x in [xa, xb), y in [ya, yb)`` relative to an origin (r0, c0) sums to
  ``S[r0+ya, c0+xa] + S[r0+yb, c0+xb] - S[r0+yb, c0+xa] - S[r0+ya, c0+xb]``.
- One Hessian layer of filter size ``size`` sampled every ``step`` px is stored in an array of
  shape (H//step, W//step); entry ``(i, j)`` belongs to the filter whose top-left corner is at
  ``((i - m)*step, (j - m)*step)`` with ``m = (size//2)//step``; its centre is that corner plus
  ``(size-1)/2``. Entries whose filter does not fit inside the image stay 0.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_NB = dict(cache=True, nogil=True)


def _rnd(v: float) -> int:
    """cvRound of a Python float (round half to even, as lrint)."""
    return int(np.rint(v))


def hessian_geometry(size: int) -> tuple:
    """Lobe bounds of the 9x9 Dxx/Dyy/Dxy box patterns scaled to ``size`` (cvRound, as OpenCV).

    Returns (t, y0, y1, a1, a4, a5, a8, inv_a_xx, inv_a_xy): Dxx lobes are x in [0,t), [t,2t),
    [2t,size), y in [y0,y1) (Dyy transposed); Dxy lobes are [a1,a4) and [a5,a8) on both axes.
    """
    r = size / 9.0
    t = _rnd(3 * r)
    y0, y1 = _rnd(2 * r), _rnd(7 * r)
    a1, a4, a5, a8 = _rnd(r), _rnd(4 * r), _rnd(5 * r), _rnd(8 * r)
    return (t, y0, y1, a1, a4, a5, a8, 1.0 / (t * (y1 - y0)), 1.0 / ((a4 - a1) * (a4 - a1)))


@njit(fastmath=True, **_NB)
def hessian_layer(S, size, step, t, y0, y1, a1, a4, a5, a8, inv_xx, inv_xy, out):
    """Fill ``out`` (H//step, W//step) float32 with det(H) = Dxx*Dyy - 0.81*Dxy**2 of one layer.

    Dxx = (whole 3-lobe box - 3 x middle lobe) / lobe area (the 1,-2,1 weights normalised by
    area as OpenCV does); Dyy likewise transposed; Dxy = 4 boxes +1,-1,-1,+1 / box area.
    """
    H1, W1 = S.shape
    if size > H1 - 1 or size > W1 - 1:
        return
    ni = 1 + (H1 - 1 - size) // step
    nj = 1 + (W1 - 1 - size) // step
    m = (size // 2) // step
    fxx = np.float32(inv_xx)
    fxy = np.float32(inv_xy)
    t2 = 2 * t
    for i in range(ni):
        r0 = i * step
        # rows used by Dxx (y0, y1), Dyy (0, t, 2t, size) and Dxy (a1, a4, a5, a8)
        Ry0 = S[r0 + y0]
        Ry1 = S[r0 + y1]
        R0 = S[r0]
        Rt = S[r0 + t]
        Rt2 = S[r0 + t2]
        Rs = S[r0 + size]
        Ra1 = S[r0 + a1]
        Ra4 = S[r0 + a4]
        Ra5 = S[r0 + a5]
        Ra8 = S[r0 + a8]
        orow = out[i + m]
        for j in range(nj):
            c = j * step
            # Dxx: whole box x [0,size) y [y0,y1) minus 3 x middle x [t,2t)
            btot = Ry0[c] + Ry1[c + size] - Ry1[c] - Ry0[c + size]
            bmid = Ry0[c + t] + Ry1[c + t2] - Ry1[c + t] - Ry0[c + t2]
            dxx = np.float32(btot - 3 * bmid) * fxx
            # Dyy: whole box x [y0,y1) y [0,size) minus 3 x middle y [t,2t)
            btot = R0[c + y0] + Rs[c + y1] - Rs[c + y0] - R0[c + y1]
            bmid = Rt[c + y0] + Rt2[c + y1] - Rt2[c + y0] - Rt[c + y1]
            dyy = np.float32(btot - 3 * bmid) * fxx
            # Dxy: +[a1,a4)^2 - [a5,a8)x[a1,a4) - [a1,a4)x[a5,a8) + [a5,a8)^2
            b1 = Ra1[c + a1] + Ra4[c + a4] - Ra4[c + a1] - Ra1[c + a4]
            b2 = Ra1[c + a5] + Ra4[c + a8] - Ra4[c + a5] - Ra1[c + a8]
            b3 = Ra5[c + a1] + Ra8[c + a4] - Ra8[c + a1] - Ra5[c + a4]
            b4 = Ra5[c + a5] + Ra8[c + a8] - Ra8[c + a5] - Ra5[c + a8]
            dxy = np.float32(b1 - b2 - b3 + b4) * fxy
            orow[j + m] = dxx * dyy - np.float32(0.81) * dxy * dxy


@njit(**_NB)
def _solve3(A, b):
    """Solve A x = b (3x3, partial pivoting). Returns (ok, x0, x1, x2)."""
    M = np.empty((3, 4))
    for r in range(3):
        for c in range(3):
            M[r, c] = A[r, c]
        M[r, 3] = b[r]
    for k in range(3):
        p = k
        for r in range(k + 1, 3):
            if abs(M[r, k]) > abs(M[p, k]):
                p = r
        if abs(M[p, k]) < 1e-30:
            return False, 0.0, 0.0, 0.0
        if p != k:
            for c in range(4):
                tmp = M[k, c]
                M[k, c] = M[p, c]
                M[p, c] = tmp
        for r in range(k + 1, 3):
            f = M[r, k] / M[k, k]
            for c in range(k, 4):
                M[r, c] -= f * M[k, c]
    x2 = M[2, 3] / M[2, 2]
    x1 = (M[1, 3] - M[1, 2] * x2) / M[1, 1]
    x0 = (M[0, 3] - M[0, 1] * x1 - M[0, 2] * x2) / M[0, 0]
    return True, x0, x1, x2


@njit(**_NB)
def find_maxima(dets, sizes, step, octave, thr, out_f, out_i, n0):
    """3x3x3 non-maximum suppression + Brown-Lowe interpolation over the middle layers of one octave.

    ``dets`` (L+2, R, C) float32. Writes candidates from row ``n0`` on: ``out_f[n] = (x, y, size,
    response)``, ``out_i[n] = (octave, layer size, sum_i, sum_j)`` (filter top-left for the mask
    test). Returns the new row count, or -1 when the output arrays are full.
    """
    nl = dets.shape[0]
    R = dets.shape[1]
    C = dets.shape[2]
    n = n0
    cap = out_f.shape[0]
    A = np.empty((3, 3))
    b = np.empty(3)
    for l in range(1, nl - 1):
        size = sizes[l]
        margin = (sizes[l + 1] // 2) // step + 1
        D0 = dets[l - 1]
        D1 = dets[l]
        D2 = dets[l + 1]
        for i in range(margin, R - margin):
            for j in range(margin, C - margin):
                v = D1[i, j]
                if v <= thr:
                    continue
                if not (v > D1[i, j - 1] and v > D1[i, j + 1] and v > D1[i - 1, j - 1]
                        and v > D1[i - 1, j] and v > D1[i - 1, j + 1] and v > D1[i + 1, j - 1]
                        and v > D1[i + 1, j] and v > D1[i + 1, j + 1]):
                    continue
                ismax = True
                for dd in range(2):
                    D = D0 if dd == 0 else D2
                    for di in range(-1, 2):
                        for dj in range(-1, 2):
                            if not v > D[i + di, j + dj]:
                                ismax = False
                    if not ismax:
                        break
                if not ismax:
                    continue
                # Brown & Lowe: one Newton step on a 3D quadratic (central differences)
                b[0] = -(D1[i, j + 1] - D1[i, j - 1]) / 2.0
                b[1] = -(D1[i + 1, j] - D1[i - 1, j]) / 2.0
                b[2] = -(D2[i, j] - D0[i, j]) / 2.0
                dxy = (D1[i + 1, j + 1] - D1[i + 1, j - 1] - D1[i - 1, j + 1] + D1[i - 1, j - 1]) / 4.0
                dxs = (D2[i, j + 1] - D2[i, j - 1] - D0[i, j + 1] + D0[i, j - 1]) / 4.0
                dys = (D2[i + 1, j] - D2[i - 1, j] - D0[i + 1, j] + D0[i - 1, j]) / 4.0
                A[0, 0] = D1[i, j - 1] - 2.0 * v + D1[i, j + 1]
                A[1, 1] = D1[i - 1, j] - 2.0 * v + D1[i + 1, j]
                A[2, 2] = D0[i, j] - 2.0 * v + D2[i, j]
                A[0, 1] = dxy
                A[1, 0] = dxy
                A[0, 2] = dxs
                A[2, 0] = dxs
                A[1, 2] = dys
                A[2, 1] = dys
                ok, x0, x1, x2 = _solve3(A, b)
                if not ok or (x0 == 0.0 and x1 == 0.0 and x2 == 0.0):
                    continue
                if abs(x0) > 1.0 or abs(x1) > 1.0 or abs(x2) > 1.0:
                    continue
                if n >= cap:
                    return -1
                sum_i = step * (i - (size // 2) // step)
                sum_j = step * (j - (size // 2) // step)
                ds = size - sizes[l - 1]
                out_f[n, 0] = sum_j + (size - 1) * 0.5 + x0 * step
                out_f[n, 1] = sum_i + (size - 1) * 0.5 + x1 * step
                out_f[n, 2] = np.rint(size + x2 * ds)
                out_f[n, 3] = v
                out_i[n, 0] = octave
                out_i[n, 1] = size
                out_i[n, 2] = sum_i
                out_i[n, 3] = sum_j
                n += 1
    return n


@njit(**_NB)
def mask_and_sign(S, MS, cand_i, use_mask, keep, lap):
    """Per candidate: OpenCV's mask test (mean of the mask over the filter box >= 0.5, ``MS`` =
    integral of min(mask, 1)) into ``keep``, and the sign of the Laplacian (Dxx + Dyy at the
    un-interpolated maximum, as OpenCV's trace layer) into ``lap``."""
    for n in range(cand_i.shape[0]):
        size = cand_i[n, 1]
        r0 = cand_i[n, 2]
        c0 = cand_i[n, 3]
        if use_mask:
            tot = (MS[r0, c0] + MS[r0 + size, c0 + size] - MS[r0 + size, c0] - MS[r0, c0 + size])
            keep[n] = tot / float(size * size) >= 0.5
        else:
            keep[n] = True
        r = size / 9.0
        t = int(np.rint(3 * r))
        y0 = int(np.rint(2 * r))
        y1 = int(np.rint(7 * r))
        btot = S[r0 + y0, c0] + S[r0 + y1, c0 + size] - S[r0 + y1, c0] - S[r0 + y0, c0 + size]
        bmid = S[r0 + y0, c0 + t] + S[r0 + y1, c0 + 2 * t] - S[r0 + y1, c0 + t] - S[r0 + y0, c0 + 2 * t]
        dxx = float(btot) - 3.0 * float(bmid)
        btot = S[r0, c0 + y0] + S[r0 + size, c0 + y1] - S[r0 + size, c0 + y0] - S[r0, c0 + y1]
        bmid = S[r0 + t, c0 + y0] + S[r0 + 2 * t, c0 + y1] - S[r0 + 2 * t, c0 + y0] - S[r0 + t, c0 + y1]
        dyy = float(btot) - 3.0 * float(bmid)
        tr = dxx + dyy
        lap[n] = 1 if tr > 0 else (-1 if tr < 0 else 0)


@njit(fastmath=True, **_NB)
def orientation(S, xs, ys, sizes, apt, aptw, angles, valid):
    """Dominant orientation per keypoint, as OpenCV: Haar wavelets of size 4s on the grid points
    of a radius-6 circle (spacing s = 1.2 size/9), Gaussian (sigma 2.5s) weights, sum of responses
    in a 60 deg window slid in 5 deg steps; angle = atan2(-sum_y, sum_x) in degrees [0, 360).
    Keypoints without any sample (or whose wavelet exceeds the image) get ``valid = False``.

    Implementation: each sample's angle is rounded to whole degrees (as OpenCV does before its
    window test) and accumulated in a 360-bin histogram; windows are read from its circular
    prefix sums instead of re-summing every sample for every window (same sums).
    """
    H1, W1 = S.shape
    ns = apt.shape[0]
    hx = np.zeros(361)
    hy = np.zeros(361)
    cx_ = np.zeros(721)
    cy_ = np.zeros(721)
    X = np.empty(ns)
    Y = np.empty(ns)
    A = np.empty(ns, np.int64)
    for k in range(xs.shape[0]):
        s = np.float32(sizes[k]) * np.float32(1.2) / np.float32(9.0)
        g = 2 * int(np.rint(2.0 * s))
        if H1 < g or W1 < g:
            valid[k] = False
            continue
        h = g // 2
        w = 1.0 / (h * g)
        off = (g - 1) / 2.0
        na = 0
        for q in range(ns):
            x = int(np.rint(xs[k] + apt[q, 0] * s - off))
            y = int(np.rint(ys[k] + apt[q, 1] * s - off))
            if y < 0 or y >= H1 - g or x < 0 or x >= W1 - g:
                continue
            # dx: right half minus left half; dy: top half minus bottom half (OpenCV's patterns)
            left = S[y, x] + S[y + g, x + h] - S[y + g, x] - S[y, x + h]
            right = S[y, x + h] + S[y + g, x + g] - S[y + g, x + h] - S[y, x + g]
            top = S[y, x] + S[y + h, x + g] - S[y + h, x] - S[y, x + g]
            bot = S[y + h, x] + S[y + g, x + g] - S[y + g, x] - S[y + h, x + g]
            vx = float(right - left) * w * aptw[q]
            vy = float(top - bot) * w * aptw[q]
            X[na] = vx
            Y[na] = vy
            a = math.atan2(vy, vx) * (180.0 / math.pi)
            if a < 0:
                a += 360.0
            ia = int(np.rint(a))
            if ia >= 360:
                ia -= 360
            A[na] = ia
            na += 1
        if na == 0:
            valid[k] = False
            continue
        valid[k] = True
        for d in range(360):
            hx[d] = 0.0
            hy[d] = 0.0
        for q in range(na):
            hx[A[q]] += X[q]
            hy[A[q]] += Y[q]
        # circular prefix over two turns: window at i covers degrees i-29 .. i+29
        cx_[0] = 0.0
        cy_[0] = 0.0
        for d in range(720):
            cx_[d + 1] = cx_[d] + hx[d % 360]
            cy_[d + 1] = cy_[d] + hy[d % 360]
        best = 0.0
        bx = 0.0
        by = 0.0
        for i in range(0, 360, 5):
            lo = i - 29 + 360
            hi = i + 29 + 360 + 1
            if hi > 720:
                lo -= 360
                hi -= 360
            sx = cx_[hi] - cx_[lo]
            sy = cy_[hi] - cy_[lo]
            mod = sx * sx + sy * sy
            if mod > best:
                best = mod
                bx = sx
                by = sy
        a = math.atan2(-by, bx) * (180.0 / math.pi)
        if a < 0:
            a += 360.0
        if a >= 360.0:
            a -= 360.0
        angles[k] = a


@njit(**_NB)
def _area_tab(src, dst, scale, idx, wt, cnt):
    """INTER_AREA weights from ``src`` samples to ``dst`` (as OpenCV's computeResizeAreaTab)."""
    for dx in range(dst):
        fsx1 = dx * scale
        fsx2 = fsx1 + scale
        sx1 = int(math.ceil(fsx1))
        sx2 = int(math.floor(fsx2))
        sx2 = min(sx2, src - 1)
        sx1 = min(sx1, sx2)
        cw = min(scale, src - fsx1)
        c = 0
        if sx1 - fsx1 > 1e-3:
            idx[dx, c] = sx1 - 1
            wt[dx, c] = (sx1 - fsx1) / cw
            c += 1
        for sx in range(sx1, sx2):
            idx[dx, c] = sx
            wt[dx, c] = 1.0 / cw
            c += 1
        if fsx2 - sx2 > 1e-3:
            idx[dx, c] = sx2
            wt[dx, c] = min(min(fsx2 - sx2, 1.0), cw) / cw
            c += 1
        cnt[dx] = c


@njit(fastmath=True, **_NB)
def describe_kernel(img, xs, ys, sizes, angles, upright, extended, round8, DW, out):
    """SURF descriptor per keypoint, as OpenCV: a window of (PATCH_SZ+1)s = 21s pixels, rotated by
    the keypoint angle, sampled bilinearly (nearest, clamped, outside the image), area-resized to
    21x21, 2x2 Haar gradients weighted by a Gaussian (sigma 3.3 patch px), summed over 4x4
    sub-regions of 5x5, unit length. ``round8``: round samples to uint8 as OpenCV (uint8 input).
    Upright: the axis-aligned window OpenCV uses for U-SURF (direction 270 deg)."""
    H, W = img.shape
    P = 20
    dsize = out.shape[1]
    maxwin = 1
    for k in range(xs.shape[0]):
        s = np.float32(sizes[k]) * np.float32(1.2) / np.float32(9.0)
        ws = int((P + 1) * s)
        if ws > maxwin:
            maxwin = ws
    win = np.empty((maxwin, maxwin), np.float32)
    tmp = np.empty((maxwin, P + 1), np.float32)
    patch = np.empty((P + 1, P + 1), np.float32)
    idx = np.empty((P + 1, maxwin + 2), np.int64)
    wt = np.empty((P + 1, maxwin + 2))
    cnt = np.empty(P + 1, np.int64)
    DXa = np.empty((P, P), np.float32)
    DYa = np.empty((P, P), np.float32)
    for k in range(xs.shape[0]):
        s = np.float32(sizes[k]) * np.float32(1.2) / np.float32(9.0)
        ws = int((P + 1) * s)
        if ws < 1:
            ws = 1
        cx = np.float32(xs[k])
        cy = np.float32(ys[k])
        off = np.float32(-(ws - 1) / 2.0)
        if not upright:
            d = np.float32(angles[k]) * np.float32(math.pi / 180.0)
            sin_d = np.float32(-math.sin(d))
            cos_d = np.float32(math.cos(d))
            sx0 = cx + off * cos_d + off * sin_d
            sy0 = cy - off * sin_d + off * cos_d
            for i in range(ws):
                px = float(sx0) + i * float(sin_d)
                py = float(sy0) + i * float(cos_d)
                for j in range(ws):
                    ix = int(math.floor(px))
                    iy = int(math.floor(py))
                    if 0 <= ix < W - 1 and 0 <= iy < H - 1:
                        a = np.float32(px - ix)
                        bb = np.float32(py - iy)
                        v = (img[iy, ix] * (np.float32(1.0) - a) * (np.float32(1.0) - bb)
                             + img[iy, ix + 1] * a * (np.float32(1.0) - bb)
                             + img[iy + 1, ix] * (np.float32(1.0) - a) * bb
                             + img[iy + 1, ix + 1] * a * bb)
                        if round8:
                            v = np.float32(np.rint(v))
                        win[i, j] = v
                    else:
                        x = min(max(int(np.rint(px)), 0), W - 1)
                        y = min(max(int(np.rint(py)), 0), H - 1)
                        win[i, j] = img[y, x]
                    px += float(cos_d)
                    py -= float(sin_d)
        else:
            x0 = int(np.rint(cx + off))
            y0 = int(np.rint(cy - off))
            for i in range(ws):
                x = min(max(x0 + i, 0), W - 1)
                for j in range(ws):
                    y = min(max(y0 - j, 0), H - 1)
                    win[i, j] = img[y, x]
        # INTER_AREA ws x ws -> 21 x 21 (separable weights)
        scale = ws / float(P + 1)
        _area_tab(ws, P + 1, scale, idx, wt, cnt)
        for i in range(ws):
            for dx in range(P + 1):
                acc = 0.0
                for c in range(cnt[dx]):
                    acc += wt[dx, c] * win[i, idx[dx, c]]
                tmp[i, dx] = acc
        for dy in range(P + 1):
            for dx in range(P + 1):
                acc = 0.0
                for c in range(cnt[dy]):
                    acc += wt[dy, c] * tmp[idx[dy, c], dx]
                if round8:
                    acc = np.rint(acc)
                    if acc < 0:
                        acc = 0.0
                    elif acc > 255:
                        acc = 255.0
                patch[dy, dx] = acc
        for i in range(P):
            for j in range(P):
                dw = DW[i, j]
                DXa[i, j] = (patch[i, j + 1] - patch[i, j] + patch[i + 1, j + 1] - patch[i + 1, j]) * dw
                DYa[i, j] = (patch[i + 1, j] - patch[i, j] + patch[i + 1, j + 1] - patch[i, j + 1]) * dw
        for q in range(dsize):
            out[k, q] = 0.0
        sq = 0.0
        o = 0
        for i in range(4):
            for j in range(4):
                if extended:
                    v0 = 0.0
                    v1 = 0.0
                    v2 = 0.0
                    v3 = 0.0
                    v4 = 0.0
                    v5 = 0.0
                    v6 = 0.0
                    v7 = 0.0
                    for y in range(i * 5, i * 5 + 5):
                        for x in range(j * 5, j * 5 + 5):
                            tx = DXa[y, x]
                            ty = DYa[y, x]
                            if ty >= 0:
                                v0 += tx
                                v1 += abs(tx)
                            else:
                                v2 += tx
                                v3 += abs(tx)
                            if tx >= 0:
                                v4 += ty
                                v5 += abs(ty)
                            else:
                                v6 += ty
                                v7 += abs(ty)
                    out[k, o] = v0
                    out[k, o + 1] = v1
                    out[k, o + 2] = v2
                    out[k, o + 3] = v3
                    out[k, o + 4] = v4
                    out[k, o + 5] = v5
                    out[k, o + 6] = v6
                    out[k, o + 7] = v7
                    sq += v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3 + v4 * v4 + v5 * v5 + v6 * v6 + v7 * v7
                    o += 8
                else:
                    v0 = 0.0
                    v1 = 0.0
                    v2 = 0.0
                    v3 = 0.0
                    for y in range(i * 5, i * 5 + 5):
                        for x in range(j * 5, j * 5 + 5):
                            tx = DXa[y, x]
                            ty = DYa[y, x]
                            v0 += tx
                            v1 += ty
                            v2 += abs(tx)
                            v3 += abs(ty)
                    out[k, o] = v0
                    out[k, o + 1] = v1
                    out[k, o + 2] = v2
                    out[k, o + 3] = v3
                    sq += v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
                    o += 4
        sc = 1.0 / (math.sqrt(sq) + 1.1920929e-07)
        for q in range(dsize):
            out[k, q] *= sc
