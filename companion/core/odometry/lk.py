"""Single-level (no pyramid) Lucas-Kanade of given points, as cv2.calcOpticalFlowPyrLK does it at
``maxLevel=0`` (Bouguet's pyramidal LK, "Pyramidal Implementation of the Lucas Kanade Feature
Tracker", Intel 2000; OpenCV's ``LKTrackerInvoker``), but with the derivatives computed only
where they are used. Pure: arrays in, arrays out.

cv2 computes the Scharr derivatives of the WHOLE first image on every call (and copies both
images into bordered buffers); the fine KLT pass uses a 9 x 9 window around ~300 points. Here:

* :func:`lk_templates` -- per point, the template: the first image bilinearly interpolated at
  the window's subpixel position and its Scharr derivatives there (inside the image: Scharr of
  the interpolated window grown by a pixel; near the border: the derivatives of the
  (window + 1)^2 pixels the interpolation reads, 0 outside the image, interpolated), and the
  2 x 2 gradient matrix;
  a point whose matrix' smaller eigenvalue / window area is below ``min_eig`` (OpenCV's
  ``minEigThreshold`` default 1e-4, same units) or that is off the image has no template. The
  keyframe's templates do not depend on the frame: the caller may keep them per keyframe.
* :func:`lk_track` -- per point, Newton steps from the guess: the second image sampled
  bilinearly at the window, residual against the template, step ``G^-1 b``; stop after
  ``max_iter`` steps or a step below ``eps`` px, or OpenCV's oscillation test (a step undoing the
  previous one to 0.01 px: half a step back, stop). Status 0 when the window leaves the image
  (OpenCV's bounds: the window's corner beyond ``-window`` or past the last row/column).

Same as OpenCV: the image outside the frame is reflected (BORDER_REFLECT_101, what cv2's
bordered pyramid holds), the derivatives outside it are 0 (cv2's constant derivative border),
Scharr 3-10-3 derivatives (32 x the gradient), intensities scaled by 32, the gradient matrix and
the residual vector scaled by 2^-20, the same eigenvalue test, the same termination.
Approximated: OpenCV rounds the bilinear weights to 14-bit fixed point, the interpolated
intensities to 1/32 grey level and the interpolated derivatives to integers (int16) and sums in
integers; here everything is float32 (the window sums too; the gradient matrix's rows added
in float64), without those roundings -- results differ from cv2 by rounding noise (median
0.001 px, below 0.01 px at the 95th percentile on textured points), not bit-identical.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["lk_templates", "lk_track", "LkTemplates"]

_SCALE = 1.0 / (1 << 20)           # OpenCV's FLT_SCALE: G and b in the same units as cv2's
_FLT_EPSILON = 1.1920929e-07
_F3 = np.float32(3.0)
_F10 = np.float32(10.0)
_F32 = np.float32(32.0)


class LkTemplates:
    """Templates of points on one image for :func:`lk_track`: ``tpl``, ``gx``, ``gy`` (N, window^2)
    float32 (32 x intensity, Scharr x/y derivative at the window's pixels), ``g`` (N, 3) float64
    (the gradient matrix' G11, G12, G22, scaled), ``ok`` (N,) bool (trackable: inside the image,
    well conditioned), ``pts`` the points (N, 2) float32, ``window``; ``rows`` (N,) int64: the
    points' rows in those arrays when they hold more points (a subset of a cache, not copied;
    None: row i is point i)."""

    __slots__ = ("pts", "window", "tpl", "gx", "gy", "g", "ok", "rows")

    def __init__(self, pts, window, tpl, gx, gy, g, ok, rows=None):
        self.pts, self.window = pts, window
        self.tpl, self.gx, self.gy, self.g, self.ok = tpl, gx, gy, g, ok
        self.rows = rows


def lk_templates(image: np.ndarray, pts: np.ndarray, window: int,
                 min_eig: float = 1e-4) -> LkTemplates:
    """The LK templates of ``pts`` (N, 2) on ``image`` (H, W) uint8 for a ``window`` px square
    window (see the module docstring)."""
    image = np.ascontiguousarray(image, np.uint8)
    pts = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 2))
    win = int(window)
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"image {image.shape} too small for LK")
    n = len(pts)
    tpl = np.empty((n, win * win), np.float32)
    gx = np.empty((n, win * win), np.float32)
    gy = np.empty((n, win * win), np.float32)
    g = np.zeros((n, 3), np.float64)
    ok = np.zeros(n, np.bool_)
    _templates(image, pts, win, float(min_eig), tpl, gx, gy, g, ok)
    return LkTemplates(pts, win, tpl, gx, gy, g, ok)


def lk_track(t: LkTemplates, image: np.ndarray, guess: np.ndarray, max_iter: int = 10,
             eps: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Track the templates ``t`` into ``image`` (H, W) uint8 from ``guess`` (N, 2). Returns
    (tracked (N, 2) float32, status (N,) bool); a point without a template or whose window
    left the image has status False (its position is where it stopped)."""
    image = np.ascontiguousarray(image, np.uint8)
    guess = np.asarray(guess, np.float32).reshape(-1, 2)
    out = np.array(guess, np.float32)
    if out.shape != t.pts.shape:
        raise ValueError(f"guess has shape {guess.shape} but the templates {t.pts.shape}")
    status = np.zeros(len(out), np.bool_)
    rows = np.arange(len(out)) if t.rows is None else np.asarray(t.rows, np.int64)
    _track(image, t.tpl, t.gx, t.gy, t.g, t.ok, rows, t.window, int(max_iter),
           float(eps) ** 2, out, status)
    return out, status


def _reflect(i, n):
    """BORDER_REFLECT_101 index (n >= 2; clamped beyond one reflection)."""
    if i < 0:
        i = -i
    if i >= n:
        i = 2 * n - 2 - i
    return min(max(i, 0), n - 1)


def _templates_loop(img, pts, win, min_eig, tpl, gx, gy, g, ok):
    h, w = img.shape
    half = (win - 1) * 0.5
    m = win + 3
    patch = np.empty((m, m), np.float32)
    dxp = np.empty((win + 1, win + 1), np.float32)
    dyp = np.empty((win + 1, win + 1), np.float32)
    m1 = win + 2
    hbuf = np.zeros((m1 + 1) * m1, np.float32)
    flat = np.zeros(m1 * m1 + 2, np.float32)
    fdx = np.zeros(win * m1, np.float32)
    fdy = np.zeros(win * m1, np.float32)
    for i in range(pts.shape[0]):
        px = pts[i, 0] - half
        py = pts[i, 1] - half
        if not (px == px and py == py):
            continue
        fx = math.floor(px)
        fy = math.floor(py)
        if fx < -win or fx >= w or fy < -win or fy >= h:      # OpenCV's bounds
            continue
        ix = int(fx)
        iy = int(fy)
        a = np.float32(px - fx)
        b = np.float32(py - fy)
        w00 = (np.float32(1.0) - a) * (np.float32(1.0) - b)    # float32 bilinear weights
        w01 = a * (np.float32(1.0) - b)                          # (OpenCV: 14-bit fixed point;
        w10 = (np.float32(1.0) - a) * b                          # approximated)
        w11 = a * b
        s11 = 0.0
        s12 = 0.0
        s22 = 0.0
        if ix >= 1 and iy >= 1 and ix + win + 1 < w and iy + win + 1 < h:
            # inside: the image interpolated on the window grown by one pixel (separable:
            # rows in x, then in y), then Scharr on that (Scharr is linear: the same as
            # interpolating the pixels' derivatives); flat loops of stride m1 = win + 2 (the
            # last two columns of each row are not used), which LLVM vectorises
            for r in range(m1 + 1):
                jr = img[iy - 1 + r, ix - 1:ix + m1]
                hr = hbuf[r * m1:(r + 1) * m1]
                for c in range(m1):
                    j0 = np.float32(jr[c])
                    hr[c] = j0 + a * (np.float32(jr[c + 1]) - j0)
            for k in range(m1 * m1):
                h0 = hbuf[k]
                flat[k] = h0 + b * (hbuf[k + m1] - h0)
            for k in range(win * m1):
                fdx[k] = (_F3 * (flat[k + 2] - flat[k] + flat[k + 2 + 2 * m1] - flat[k + 2 * m1])
                          + _F10 * (flat[k + 2 + m1] - flat[k + m1]))
                fdy[k] = (_F3 * (flat[k + 2 * m1] - flat[k] + flat[k + 2 + 2 * m1] - flat[k + 2])
                          + _F10 * (flat[k + 1 + 2 * m1] - flat[k + 1]))
            ti = tpl[i]
            gxi = gx[i]
            gyi = gy[i]
            for r in range(win):
                t11 = np.float32(0.0)      # per-row float32 sums, float64 total
                t12 = np.float32(0.0)
                t22 = np.float32(0.0)
                for c in range(win):
                    k = r * m1 + c
                    ddx = fdx[k]
                    ddy = fdy[k]
                    ti[r * win + c] = _F32 * flat[k + 1 + m1]
                    gxi[r * win + c] = ddx
                    gyi[r * win + c] = ddy
                    t11 += ddx * ddx
                    t12 += ddx * ddy
                    t22 += ddy * ddy
                s11 += t11
                s12 += t12
                s22 += t22
        else:
            # near or past the frame's edge: the pixels on rows/cols [i - 1, i + win + 1],
            # reflected outside the frame (what cv2's bordered copy holds), their Scharr
            # derivatives, 0 outside the frame (cv2's constant border), then interpolated
            for r in range(m):
                yy = _reflect(iy - 1 + r, h)
                for c in range(m):
                    patch[r, c] = img[yy, _reflect(ix - 1 + c, w)]
            for r in range(win + 1):
                y = iy + r
                for c in range(win + 1):
                    x = ix + c
                    if y < 0 or y >= h or x < 0 or x >= w:
                        dxp[r, c] = 0.0
                        dyp[r, c] = 0.0
                    else:
                        dxp[r, c] = (_F3 * (patch[r, c + 2] - patch[r, c] + patch[r + 2, c + 2]
                                            - patch[r + 2, c])
                                     + _F10 * (patch[r + 1, c + 2] - patch[r + 1, c]))
                        dyp[r, c] = (_F3 * (patch[r + 2, c] - patch[r, c] + patch[r + 2, c + 2]
                                            - patch[r, c + 2])
                                     + _F10 * (patch[r + 2, c + 1] - patch[r, c + 1]))
            for r in range(win):
                for c in range(win):
                    k = r * win + c
                    v = (w00 * patch[r + 1, c + 1] + w01 * patch[r + 1, c + 2]
                         + w10 * patch[r + 2, c + 1] + w11 * patch[r + 2, c + 2])
                    ddx = (w00 * dxp[r, c] + w01 * dxp[r, c + 1] + w10 * dxp[r + 1, c]
                           + w11 * dxp[r + 1, c + 1])
                    ddy = (w00 * dyp[r, c] + w01 * dyp[r, c + 1] + w10 * dyp[r + 1, c]
                           + w11 * dyp[r + 1, c + 1])
                    tpl[i, k] = _F32 * v
                    gx[i, k] = ddx
                    gy[i, k] = ddy
                    s11 += ddx * ddx
                    s12 += ddx * ddy
                    s22 += ddy * ddy
        a11 = s11 * _SCALE
        a12 = s12 * _SCALE
        a22 = s22 * _SCALE
        det = a11 * a22 - a12 * a12
        me = (a22 + a11 - math.sqrt((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12)) / (2.0 * win * win)
        g[i, 0] = a11
        g[i, 1] = a12
        g[i, 2] = a22
        ok[i] = not (me < min_eig or det < _FLT_EPSILON)


def _track_loop(img, tpl, gx, gy, g, ok, rows, win, max_iter, eps2, out, status):
    h, w = img.shape
    half = (win - 1) * 0.5
    xs = np.empty(win + 1, np.int64)
    ys = np.empty(win + 1, np.int64)
    hrow = np.empty((win + 1) * win, np.float32)
    for n in range(out.shape[0]):
        i = rows[n]            # the template's row
        if not ok[i]:
            continue
        a11 = g[i, 0]
        a12 = g[i, 1]
        a22 = g[i, 2]
        dinv = 1.0 / (a11 * a22 - a12 * a12)
        nx = out[n, 0] - half
        ny = out[n, 1] - half
        if not (nx == nx and ny == ny):
            continue
        st = True
        pdx = 0.0
        pdy = 0.0
        for j in range(max_iter):
            fx = math.floor(nx)
            fy = math.floor(ny)
            if fx < -win or fx >= w or fy < -win or fy >= h:    # OpenCV's bounds
                st = False
                break
            ix = int(fx)
            iy = int(fy)
            a = np.float32(nx - fx)      # float32 bilinear weights (OpenCV: 14-bit fixed
            b = np.float32(ny - fy)      # point, rounded; approximated)
            # separable bilinear: each of the win + 1 rows interpolated in x once, then one
            # flat loop over the window (interpolation in y, residual, sums: float32, which
            # LLVM vectorises)
            if ix >= 0 and iy >= 0 and ix + win < w and iy + win < h:
                for r in range(win + 1):
                    jr = img[iy + r, ix:ix + win + 1]
                    hr = hrow[r * win:(r + 1) * win]
                    for c in range(win):
                        j0 = np.float32(jr[c])
                        hr[c] = j0 + a * (np.float32(jr[c + 1]) - j0)
            else:      # the window reaches past the frame: reflected indices
                for c in range(win + 1):
                    xs[c] = _reflect(ix + c, w)
                    ys[c] = _reflect(iy + c, h)
                for r in range(win + 1):
                    jr = img[ys[r]]
                    for c in range(win):
                        j0 = np.float32(jr[xs[c]])
                        hrow[r * win + c] = j0 + a * (np.float32(jr[xs[c + 1]]) - j0)
            ti = tpl[i]
            gxi = gx[i]
            gyi = gy[i]
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            for k in range(win * win):
                h0 = hrow[k]
                diff = _F32 * (h0 + b * (hrow[k + win] - h0)) - ti[k]
                s1 += diff * gxi[k]
                s2 += diff * gyi[k]
            b1 = np.float64(s1)
            b2 = np.float64(s2)
            b1 *= _SCALE
            b2 *= _SCALE
            dx = (a12 * b2 - a22 * b1) * dinv
            dy = (a12 * b1 - a11 * b2) * dinv
            nx += dx
            ny += dy
            out[n, 0] = nx + half
            out[n, 1] = ny + half
            if dx * dx + dy * dy <= eps2:
                break
            if j > 0 and abs(dx + pdx) < 0.01 and abs(dy + pdy) < 0.01:
                # oscillating between two positions (OpenCV): the midpoint
                out[n, 0] -= dx * 0.5
                out[n, 1] -= dy * 0.5
                break
            pdx = dx
            pdy = dy
        status[n] = st


try:  # numba is a core dependency; the Python loops only keep imports working without it
    from numba import njit as _njit
    _reflect = _njit(cache=True, nogil=True, inline="always")(_reflect)
    # fastmath without nnan/ninf (the NaN tests stay): lets LLVM reassociate the window sums
    # (rounding differences only)
    _FM = {"reassoc", "contract", "nsz", "arcp"}
    _templates = _njit(cache=True, nogil=True, fastmath=_FM)(_templates_loop)
    _track = _njit(cache=True, nogil=True, fastmath=_FM)(_track_loop)
except ImportError:  # pragma: no cover
    _templates = _templates_loop
    _track = _track_loop
