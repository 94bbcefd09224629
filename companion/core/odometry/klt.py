"""KLT tracking of a keyframe's points into the current frame, straight from the keyframe image
(never chained frame to frame). Pure.

Per frame (docs/odometry.md, "Tracking"), on images band-passed as ``128 + 2 (image - box
mean)`` (exposure steps and drift change the mean and the gain; the local-mean-free image keeps
LK unbiased):

1. *coarse pass*: ``coarse_points`` of the keyframe points -- the first ones (ranked within
   grid cells, so well spread) among those the prediction puts inside the current view -- with
   the full pyramid on the wide-band-passed once-halved images (cv2.pyrDown's pixel j is centred
   on source pixel 2j, so x/2 maps a point; level 0 is left to the fine pass), forward only. A
   clustered similarity and a LS homography of these refine the prediction. If fewer than 16 survive,
   all points are tracked with the full pyramid at full resolution.
2. *fine pass*: all points from the refined prediction with few levels and a small window, on
   the narrow-band-passed images (small windows stay off the black border of the rectified view,
   which moves with the attitude and drags coarse-level windows along).
3. *retry*: if the fine pass keeps fewer than ``retry_frac`` of the points, all points again
   with the full pyramid from the raw prediction, kept if more survive.
"""
from __future__ import annotations

import math
import cv2
import numpy as np

from .estimators import apply, estimate, fit_homography_ls
from .lk import LkTemplates, lk_templates
from .tracker import pyramid, track_klt

__all__ = ["highpass", "spread", "view_homography", "KltImages", "KltTracker", "min_eigenvalue",
           "snap_to_corners"]


def highpass(image: np.ndarray, box: int) -> np.ndarray:
    """(H, W) uint8 ``128 + 2 (image - box mean)``, saturated: the local-mean-free image KLT tracks
    on (exposure steps and drift change the mean and the gain; this keeps LK unbiased)."""
    b = cv2.blur(image, (box, box))
    return cv2.addWeighted(image, 2.0, b, -2.0, 128.0)


def spread(pts: np.ndarray, response: np.ndarray, mask: np.ndarray, kmax: int) -> np.ndarray:
    """Indices of up to ``kmax`` of ``pts`` (N, 2) inside ``mask``, spread on a grid of about
    kmax / 4 cells: rank r within each cell (strongest ``response`` first), all rank-0 points
    first, then rank 1, ... -- so any prefix of the result is spread over the view too."""
    h, w = mask.shape
    xi = np.clip(pts[:, 0].astype(int), 0, w - 1)
    yi = np.clip(pts[:, 1].astype(int), 0, h - 1)
    idx = np.nonzero(mask[yi, xi] > 0)[0]
    if len(idx) <= kmax:
        return idx
    g = max(2, int(round(math.sqrt(kmax / 4))))
    cell = (np.minimum(pts[idx, 1] * g / h, g - 1).astype(int) * g
            + np.minimum(pts[idx, 0] * g / w, g - 1).astype(int))
    order = np.lexsort((-response[idx], cell))
    idx, cell = idx[order], cell[order]
    # rank within the cell: position in the sorted order minus the cell's first position
    start = np.r_[0, np.nonzero(np.diff(cell))[0] + 1]
    rank = np.arange(len(idx)) - np.repeat(start, np.diff(np.r_[start, len(idx)]))
    return idx[np.argsort(rank, kind="stable")[:kmax]]


def view_homography(M_pred: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """(3, 3) homography that undoes the predicted scale/rotation keyframe -> frame about the
    principal point ``c``, or None when they are small (|log scale| <= 0.03, rotation <= 2 deg).
    Warping the frame with it (in the same warp as the rectification) shows it at the
    keyframe's scale and orientation, so KLT survives a 1.5x zoom or a fast yaw."""
    s = math.hypot(M_pred[0, 0], M_pred[1, 0])
    th = math.atan2(M_pred[1, 0], M_pred[0, 0])
    if abs(math.log(max(s, 1e-6))) <= 0.03 and abs(th) <= math.radians(2.0):
        return None
    co, sn = math.cos(-th) / s, math.sin(-th) / s
    V = np.array([[co, -sn, 0.0], [sn, co, 0.0], [0.0, 0.0, 1.0]])
    V[:2, 2] = c - V[:2, :2] @ c
    return V


class KltImages:
    """One image's band-passed versions for the KLT passes, each made on first use (the
    keyframe's once per keyframe, the frame's once per frame): ``fine`` (narrow band, full
    resolution: the fine pass), ``coarse_half`` (wide band on the once-halved image: the coarse
    pass), ``coarse`` (wide band, full resolution: the all-points fallback and the retry)."""

    def __init__(self, image: np.ndarray, kc):
        self.image = image
        self._kc = kc
        self._fine = self._coarse = self._coarse_half = None
        self._half = self._quarter = None
        self._pyr = {}
        self._lk = {}

    def pyramid(self, which: str, levels: int, window: int) -> list[np.ndarray]:
        """:func:`.tracker.pyramid` of the version ``which`` ("fine", "coarse_half"), made once."""
        key = (which, levels, window)
        p = self._pyr.get(key)
        if p is None:
            p = self._pyr[key] = pyramid(getattr(self, which), levels, window)
        return p

    def templates(self, which: str, pts: np.ndarray, idx: np.ndarray | None, window: int,
                  levels: int, scale: float = 1.0) -> list[LkTemplates]:
        """Per level of :meth:`pyramid`, the LK templates (:func:`.lk.lk_templates`) of
        ``pts[idx] * scale`` (``idx`` None: all), each point's made once (the keyframe's
        points: once per keyframe, on first use)."""
        key = (which, levels, window, scale)
        c = self._lk.get(key)
        if c is None or not (c.pts is pts or (c.pts.shape == pts.shape
                                               and np.array_equal(c.pts, pts))):
            c = self._lk[key] = _TemplateCache(self.pyramid(which, levels, window), pts,
                                               window, scale)
        return c.get(idx)

    @property
    def half(self) -> np.ndarray:
        """cv2.pyrDown(image): the once-halved image (Gaussian 5 x 5, then every other pixel)."""
        if self._half is None:
            self._half = cv2.pyrDown(self.image)
        return self._half

    @property
    def quarter(self) -> np.ndarray:
        """cv2.pyrDown of :attr:`half`: the image reduced 4 times, what the photometric check
        compares (:func:`.photometric.view_ncc`; one more pyrDown of an image the coarse pass
        has made anyway, instead of a separate INTER_AREA resize)."""
        if self._quarter is None:
            self._quarter = cv2.pyrDown(self.half)
        return self._quarter

    @property
    def fine(self) -> np.ndarray:
        if self._fine is None:
            self._fine = highpass(self.image, self._kc.highpass_px)
        return self._fine

    @property
    def coarse(self) -> np.ndarray:
        if self._coarse is None:
            self._coarse = highpass(self.image, self._kc.coarse_highpass_px)
        return self._coarse

    @property
    def coarse_half(self) -> np.ndarray:
        """The wide band-pass of cv2.pyrDown(image), box half as wide (pixel j of the halved
        image is centred on pixel 2j: x/2 maps a point)."""
        if self._coarse_half is None:
            self._coarse_half = highpass(self.half,
                                         max(3, (self._kc.coarse_highpass_px // 2) | 1))
        return self._coarse_half


class _TemplateCache:
    """LK templates of one points array on each level of one pyramid, made per point on first
    use (:meth:`KltImages.templates`)."""

    def __init__(self, pyr, pts, window, scale):
        self.pyr, self.pts, self.window, self.scale = pyr, pts, window, scale
        self.have = [np.zeros(len(pts), bool) for _ in pyr]
        self.full = [None] * len(pyr)
        self.complete = [len(pts) == 0] * len(pyr)

    def get(self, idx):
        out = []
        for lev, img in enumerate(self.pyr):
            full = self.full[lev]
            have = self.have[lev]
            if not self.complete[lev]:
                miss = np.flatnonzero(~have) if idx is None else idx[~have[idx]]
                if len(miss):
                    full = self._make(lev, img, miss, full)
                    have[miss] = True
                    self.complete[lev] = bool(have.all())
            if idx is None:
                out.append(full)
            else:
                out.append(LkTemplates(full.pts[idx], self.window, full.tpl, full.gx, full.gy,
                                       full.g, full.ok, idx))      # rows idx of full
        return out

    def _make(self, lev, img, miss, full):
        n = len(self.pts)
        s = np.float32(self.scale / (1 << lev))
        t = lk_templates(img, self.pts[miss] * s, self.window)
        if len(miss) == n:
            full = t
        else:
            if full is None:
                a = self.window * self.window
                full = LkTemplates(self.pts * s, self.window, np.zeros((n, a), np.float32),
                                   np.zeros((n, a), np.float32), np.zeros((n, a), np.float32),
                                   np.zeros((n, 3)), np.zeros(n, bool))
            for name in ("tpl", "gx", "gy", "g", "ok"):
                getattr(full, name)[miss] = getattr(t, name)
        self.full[lev] = full
        return full


class KltTracker:
    """The KLT passes of :mod:`companion.core.odometry.klt`. ``kc``: the [odometry.klt] config;
    ``estimator``, ``inlier_px``: the coarse pass's robust fit ([odometry])."""

    def __init__(self, kc, estimator: str, inlier_px: float):
        self.kc = kc
        self.estimator = estimator
        self.inlier_px = inlier_px

    def keyframe_images(self, image: np.ndarray) -> KltImages:
        return KltImages(image, self.kc)

    def track(self, kfi: KltImages, pts: np.ndarray, image: np.ndarray | KltImages,
              Mp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track the keyframe points ``pts`` (N, 2) float32 into ``image`` (the current view,
        already warped by the view homography; or its :class:`KltImages`, which then keeps the
        versions made for later use) from the prediction ``Mp`` (3, 3) keyframe -> image.
        Returns (tracked (N, 2), ok (N,) bool)."""
        kc = self.kc
        cur = image if isinstance(image, KltImages) else KltImages(image, kc)
        Mr = Mp
        Mp = self._refine(kfi, pts, cur, Mp)
        if kc.lk == "numba":   # the keyframe's pyramid and templates kept with the keyframe
            fw, fl = kc.fine_window, kc.fine_levels
            tracked, ok = track_klt(kfi.pyramid("fine", fl, fw), cur.pyramid("fine", fl, fw),
                                    pts, apply(Mp, pts), fw, fl, kc.fb_px, "numba",
                                    kfi.templates("fine", pts, None, fw, fl))
        else:
            tracked, ok = track_klt(kfi.fine, cur.fine, pts, apply(Mp, pts), kc.fine_window,
                                    kc.fine_levels, kc.fb_px, "cv2")
        if np.count_nonzero(ok) < kc.retry_frac * len(pts):
            # the fine pass lost most points (a bad refined prediction, a sudden
            # attitude/velocity change): all points with the full pyramid from the motion
            # prediction, kept if it tracks more
            tr_r, ok_r = track_klt(kfi.coarse, cur.coarse, pts, apply(Mr, pts), kc.window,
                                   kc.levels, kc.coarse_fb_px, "cv2")
            if np.count_nonzero(ok_r) > np.count_nonzero(ok):
                tracked, ok = tr_r, ok_r
        return tracked, ok

    def _refine(self, kfi: KltImages, pts, cur: KltImages, Mp) -> np.ndarray:
        """The coarse pass: the prediction refined by a well-spread subset tracked with the
        full pyramid (a similarity, then a homography: the residual tilt's projective terms)."""
        kc = self.kc
        nc = min(kc.coarse_points, len(pts))
        q = apply(Mp, pts)
        mg = kc.window
        h, w = cur.image.shape
        inside = np.flatnonzero((q[:, 0] >= mg) & (q[:, 1] >= mg)
                                & (q[:, 0] < w - mg) & (q[:, 1] < h - mg))
        sel = inside[:nc] if len(inside) >= nc else np.arange(nc)
        sub, guess = pts[sel], q[sel]
        if kc.levels >= 1:
            # forward only: this pass only refines the prediction, through a robust fit whose
            # gate removes a failed track (the backward pass cost as much as the forward one)
            # cv2's LK: the numba one here too (32 points, 3 levels, keyframe templates cached;
            # ~0.3 ms a frame less) moved tilt30-s2's ATE from 0.184 to 0.196 m (one event at
            # 32 s, where this pass steers the fit; cv2 with a 0.0199 px stopping step instead
            # of 0.02: 0.184 m), the other flights as cv2 (/work/notes/s8/lk.md)
            tr_c, ok_c = track_klt(kfi.coarse_half, cur.coarse_half, sub * 0.5, guess * 0.5,
                                   kc.window, kc.levels - 1, None, "cv2")
            tr_c = tr_c * 2.0
        else:
            tr_c, ok_c = track_klt(kfi.coarse, cur.coarse, sub, guess, kc.window, kc.levels,
                                   kc.coarse_fb_px, "cv2")
        if np.count_nonzero(ok_c) < 16:
            sub = pts
            tr_c, ok_c = track_klt(kfi.coarse, cur.coarse, sub, apply(Mp, sub), kc.window,
                                   kc.levels, kc.coarse_fb_px, "cv2")
        if np.count_nonzero(ok_c) >= 8:
            fc = estimate(self.estimator, sub[ok_c].astype(np.float64),
                          tr_c[ok_c].astype(np.float64), self.inlier_px, Mp, 6)
            if fc.ok:
                Mp = fc.M
                if fc.n_inliers >= 16:
                    Hc = fit_homography_ls(sub[ok_c][fc.inliers], tr_c[ok_c][fc.inliers])
                    if Hc is not None:
                        Mp = Hc
        return Mp


def min_eigenvalue(image: np.ndarray, window: int) -> np.ndarray:
    """(H, W) float32: at every pixel the smaller eigenvalue of the LK structure tensor (the image
    gradients' second moments summed over a ``window`` px square, Sobel 3x3 gradients;
    cv2.cornerMinEigenVal, up to a constant factor) -- what conditions an LK track (Shi and
    Tomasi, "Good Features to Track", CVPR 1994)."""
    return cv2.cornerMinEigenVal(image, int(window), 3)


def snap_to_corners(eig: np.ndarray, pts: np.ndarray, radius: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each point (N, 2) moved to the pixel within its ``radius`` (N,) px (a square) where
    ``eig`` (:func:`min_eigenvalue`; (H, W), no NaN) is largest, the first such pixel in
    row-major order; returns (points (N, 2) float32 at whole pixels, that value (N,)).

    A SURF keypoint is the centre of a blob (an extremum of the Hessian determinant), where the
    image gradient vanishes: LK's structure tensor is weakest right there and strongest towards
    the blob's rim. Moving the point by a fraction of its scale to the best-conditioned pixel
    keeps it on the keyframe's SURF structure and makes it as trackable as a corner."""
    xi = np.rint(np.asarray(pts, np.float64)[:, 0]).astype(np.int64)
    yi = np.rint(np.asarray(pts, np.float64)[:, 1]).astype(np.int64)
    out = np.empty((len(xi), 2), np.float32)
    val = np.empty(len(xi), np.float32)
    _snap(np.ascontiguousarray(eig, np.float32), xi, yi, np.asarray(radius, np.int64), out, val)
    return out, val


def _snap_py(eig, xi, yi, radius, out, val):
    """Kernel of :func:`snap_to_corners` (the first maximum in row-major order wins): the
    reference loop, one comparison per pixel."""
    h, w = eig.shape
    for i in range(xi.shape[0]):
        x0 = min(max(xi[i], 0), w - 1)
        y0 = min(max(yi[i], 0), h - 1)
        r = radius[i]
        best, bx, by = -np.inf, x0, y0
        for y in range(max(y0 - r, 0), min(y0 + r, h - 1) + 1):
            row = eig[y]
            for x in range(max(x0 - r, 0), min(x0 + r, w - 1) + 1):
                if row[x] > best:
                    best, bx, by = row[x], x, y
        out[i, 0], out[i, 1], val[i] = bx, by, best


def _row_max(row, a, b):
    """max(row[a:b]) (b > a; no NaN in it)."""
    m = row[a]
    for x in range(a + 1, b):
        v = row[x]
        m = v if v > m else m
    return m


def _snap_rows(eig, xi, yi, radius, out, val):
    """:func:`_snap_py` by rows: each row's maximum (a branch-free reduction the compiler
    vectorises), the first row holding the square's maximum, then the first pixel of it equal
    to that maximum -- the pixel the reference loop picks (strictly greater replaces: the first
    maximum in row-major order) wherever ``eig`` has no NaN (cv2.cornerMinEigenVal of an image
    has none)."""
    h, w = eig.shape
    for i in range(xi.shape[0]):
        x0 = min(max(xi[i], 0), w - 1)
        y0 = min(max(yi[i], 0), h - 1)
        r = radius[i]
        ya, yb = max(y0 - r, 0), min(y0 + r, h - 1)
        xa, xb = max(x0 - r, 0), min(x0 + r, w - 1)
        best = eig[ya, xa]
        by = ya
        for y in range(ya, yb + 1):
            m = _row_max(eig[y], xa, xb + 1)
            if m > best:
                best, by = m, y
        row = eig[by]
        bx = xa
        for x in range(xa, xb + 1):
            if row[x] == best:
                bx = x
                break
        out[i, 0], out[i, 1], val[i] = bx, by, best


try:  # numba is a core dependency; the Python loop only keeps imports working without it
    from numba import njit as _njit
    # nnan: lets LLVM vectorise the max reduction (the ordered compare-and-select it would
    # otherwise keep is what NaN needs); the kernel's result assumes no NaN anyway
    _row_max = _njit(cache=True, nogil=True, inline="always", fastmath={"nnan"})(_row_max)
    _snap = _njit(cache=True, nogil=True)(_snap_rows)
except ImportError:  # pragma: no cover
    _snap = _snap_py
