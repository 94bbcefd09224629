"""Robust 2-D motion estimators keyframe -> frame on matched point sets (pure numpy/OpenCV).

All estimators take ``src`` (N, 2) keyframe pixels and ``dst`` (N, 2) current-frame pixels (the
same virtual nadir camera) and return a :class:`Fit`: the similarity as a 3x3 matrix ``M``
(``dst ~ M @ [src, 1]``), the inlier mask, the inlier RMS residual in px and the number of
hypotheses scored.

* :func:`clustered_similarity` -- the paper's clustered RANSAC in its 1-point form. The matches'
  displacements are first de-rotated and de-scaled by a predicted similarity (``prior``: the
  previous frame's motion, or the telemetry yaw change and the altitude ratio), so every inlier has
  nearly the same residual displacement; a 2-D vote over these displacements (bins of
  ``2 * inlier_px``, peak found with a 3x3 box sum) gives the dominant cluster -- each bin is a
  1-point hypothesis, all scored in one ``bincount``. The hypothesis is verified on all matches with
  a loose gate, refined by least squares (Umeyama) on the inliers, and re-verified with shrinking
  gates (3x, 1x ``inlier_px``).
* :func:`ransac_similarity` -- cv2.estimateAffinePartial2D with RANSAC, then the same LS refit.
* :func:`magsac_similarity` -- OpenCV's USAC_MAGSAC. OpenCV 5 does not accept USAC methods in
  estimateAffinePartial2D, so it runs on estimateAffine2D (6 DOF) and the similarity is refitted by
  LS on MAGSAC's inliers (said here because it is an approximation of "MAGSAC on a similarity").
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Fit", "fit_similarity_ls", "fit_homography_ls", "clustered_similarity",
           "ransac_similarity", "magsac_similarity", "estimate", "ESTIMATORS"]


@dataclass
class Fit:
    """Result of a robust fit. M: (3, 3) similarity (or homography) keyframe px -> frame px;
    inliers: (N,) bool; residual_px: RMS residual of the inliers (px); hypotheses: scored count."""
    M: np.ndarray
    inliers: np.ndarray
    residual_px: float
    hypotheses: int = 0
    ok: bool = True

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def scale(self) -> float:
        return float(np.hypot(self.M[0, 0], self.M[1, 0]))

    @property
    def angle(self) -> float:
        """Rotation of the similarity, rad (image x toward image y positive)."""
        return float(np.arctan2(self.M[1, 0], self.M[0, 0]))


def _failed(n: int) -> Fit:
    return Fit(np.eye(3), np.zeros(n, bool), float("nan"), 0, False)


def fit_similarity_ls(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (Umeyama, no reflection) src -> dst; (3, 3). Needs >= 2 points."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    var = float((a * a).sum())
    if var <= 1e-12:
        M = np.eye(3)
        M[:2, 2] = md - ms
        return M
    # For 2-D similarity: [c -s; s c] with c = sum(a.b)/var, s = sum(a x b)/var
    c = float((a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]).sum()) / var
    s = float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()) / var
    M = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    M[:2, 2] = md - M[:2, :2] @ ms
    return M


def fit_homography_ls(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography src -> dst (:func:`_homography_py`: normalised DLT + Gauss-Newton
    on the transfer error, a numba kernel); None if degenerate. src, dst: (N, 2) px, N >= 8;
    returns (3, 3) with H[2, 2] = 1. Degenerate sets (all points on one line, coincident
    points) return None."""
    if len(src) < 8:
        return None
    src = np.ascontiguousarray(src, np.float64)
    dst = np.ascontiguousarray(dst, np.float64)
    try:
        H = (_homography_nb or _homography_py)(src, dst, 2)
    except np.linalg.LinAlgError:
        # a set the spread test passes but that fixes no homography (all points but one on a
        # line): the Gauss-Newton normal matrix is singular
        return None
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    return H / H[2, 2]


def _centroid(p):
    """Mean x, y of an (N, 2) array, N >= 1 (a loop: numba-compiled with its callers)."""
    n = p.shape[0]
    mx = my = 0.0
    for i in range(n):
        mx += p[i, 0]
        my += p[i, 1]
    return mx / n, my / n


def _normaliser(p):
    """(3, 3) similarity moving the points' centroid to 0 and their mean distance to sqrt(2)
    (Hartley, "In Defense of the Eight-Point Algorithm", PAMI 1997)."""
    n = p.shape[0]
    mx, my = _centroid(p)
    d = 0.0
    for i in range(n):
        d += np.sqrt((p[i, 0] - mx) ** 2 + (p[i, 1] - my) ** 2)
    d /= n
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    T = np.eye(3)
    T[0, 0] = T[1, 1] = s
    T[0, 2] = -s * mx
    T[1, 2] = -s * my
    return T


def _homography_py(src, dst, iters):
    """Least-squares homography src -> dst: the normalised DLT (the null vector of the 2N x 9
    design matrix, as the eigenvector of its 9 x 9 normal matrix with the smallest eigenvalue),
    then ``iters`` Gauss-Newton steps on the forward transfer error sum |H(src) - dst|^2 over
    the 8 entries of H with H22 = 1 (Hartley and Zisserman, Multiple View Geometry, 2nd ed.,
    sec. 4.4 and 4.5). NaN entries for a degenerate set (all points on one line, coincident)."""
    n = src.shape[0]
    if not (_spread(src) and _spread(dst)):
        return np.full((3, 3), np.nan)
    T1 = _normaliser(src)
    T2 = _normaliser(dst)
    G = np.zeros((9, 9))
    r1 = np.zeros(9)
    r2 = np.zeros(9)
    for i in range(n):
        x = T1[0, 0] * src[i, 0] + T1[0, 2]
        y = T1[1, 1] * src[i, 1] + T1[1, 2]
        u = T2[0, 0] * dst[i, 0] + T2[0, 2]
        v = T2[1, 1] * dst[i, 1] + T2[1, 2]
        r1[0], r1[1], r1[2], r1[3], r1[4], r1[5] = x, y, 1.0, 0.0, 0.0, 0.0
        r1[6], r1[7], r1[8] = -u * x, -u * y, -u
        r2[0], r2[1], r2[2], r2[3], r2[4], r2[5] = 0.0, 0.0, 0.0, x, y, 1.0
        r2[6], r2[7], r2[8] = -v * x, -v * y, -v
        # G += r1 r1^T + r2 r2^T, upper triangle, the terms that are not exactly zero (r1 is 0
        # at 3..5, r2 at 0..2; adding a zero product would leave the sums as they are)
        for a in range(3):
            for b in range(a, 3):
                G[a, b] += r1[a] * r1[b]
                G[a + 3, b + 3] += r2[a + 3] * r2[b + 3]
            for b in range(6, 9):
                G[a, b] += r1[a] * r1[b]
                G[a + 3, b] += r2[a + 3] * r2[b]
        for a in range(6, 9):
            for b in range(a, 9):
                G[a, b] += r1[a] * r1[b] + r2[a] * r2[b]
    for a in range(9):
        for b in range(a):
            G[a, b] = G[b, a]
    w, V = np.linalg.eigh(G)
    Hn = np.empty((3, 3))
    for k in range(9):
        Hn[k // 3, k % 3] = V[k, 0]
    H = np.linalg.inv(T2) @ Hn @ T1
    if H[2, 2] == 0.0:
        return H * np.nan
    H = H / H[2, 2]
    # Gauss-Newton on the 8 free entries (in pixels; the DLT start is close)
    h = np.empty(8)
    for k in range(8):
        h[k] = H[k // 3, k % 3]
    J = np.empty(8)
    for _ in range(iters):
        A = np.zeros((8, 8))
        g = np.zeros(8)
        for i in range(n):
            x, y = src[i, 0], src[i, 1]
            wd = h[6] * x + h[7] * y + 1.0
            px = (h[0] * x + h[1] * y + h[2]) / wd
            py = (h[3] * x + h[4] * y + h[5]) / wd
            ex, ey = px - dst[i, 0], py - dst[i, 1]
            # d px / d h (non-zero at 0..2, 6, 7), then d py / d h (at 3..5, 6, 7); the
            # products with the zero entries are left out (they would add exact zeros)
            for c in range(2):
                o = 3 * c                       # the block of h that this coordinate depends on
                J[0] = x / wd
                J[1] = y / wd
                J[2] = 1.0 / wd
                q = px if c == 0 else py
                J[6] = -q * x / wd
                J[7] = -q * y / wd
                e = ex if c == 0 else ey
                for a in range(3):
                    g[a + o] += J[a] * e
                    for b in range(a, 3):
                        A[a + o, b + o] += J[a] * J[b]
                    for b in range(6, 8):
                        A[a + o, b] += J[a] * J[b]
                for a in range(6, 8):
                    g[a] += J[a] * e
                    for b in range(a, 8):
                        A[a, b] += J[a] * J[b]
        for a in range(8):
            for b in range(a):
                A[a, b] = A[b, a]
        dh = np.linalg.solve(A, g)
        step = 0.0
        for k in range(8):
            h[k] -= dh[k]
            step += dh[k] * dh[k]
        if step < 1e-24:
            break
    for k in range(8):
        H[k // 3, k % 3] = h[k]
    H[2, 2] = 1.0
    return H


def _median_rows(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=0) of an (N, 2) array, N >= 1 (the same values, without its overhead)."""
    n = len(a)
    k = n // 2
    if n % 2:
        return np.partition(a, k, axis=0)[k]
    p = np.partition(a, (k - 1, k), axis=0)
    return 0.5 * (p[k - 1] + p[k])


def _spread(p) -> bool:
    """The points spread in two directions (not all on one line, not coincident): the smaller
    eigenvalue of their 2x2 scatter matrix is above 1e-9 of the larger (closed form)."""
    n = p.shape[0]
    mx, my = _centroid(p)
    sxx = syy = sxy = 0.0
    for i in range(n):
        dx, dy = p[i, 0] - mx, p[i, 1] - my
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    m = 0.5 * (sxx + syy)
    d = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
    lo, hi = m - d, m + d
    return np.isfinite(lo) and np.isfinite(hi) and lo > 1e-9 * max(hi, 1e-300)


def apply(M: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) points by a 3x3 matrix (projective division included)."""
    p = np.asarray(pts, np.float64)
    q = p @ M[:2, :2].T + M[:2, 2]
    if M[2, 0] != 0.0 or M[2, 1] != 0.0 or M[2, 2] != 1.0:
        w = p @ M[2, :2] + M[2, 2]
        q = q / w[:, None]
    return q


def _residuals(M, src, dst) -> np.ndarray:
    d = apply(M, src) - dst
    return np.sqrt((d * d).sum(1))


def _refine_py(M, src, dst, gates, min_pts):
    """Numba kernel of :func:`_refine` (same operations as fit_similarity_ls / _residuals /
    apply, in loops: the numpy version's many small array calls cost ~0.1 ms a frame).
    Returns (M, inliers, rms, refitted)."""
    n = src.shape[0]
    r = np.empty(n)
    inl = np.zeros(n, np.bool_)
    got = False
    for gi in range(gates.shape[0]):
        g = gates[gi]
        _residuals_into(M, src, dst, r)
        cnt = 0
        for i in range(n):
            if r[i] < g:
                cnt += 1
        if cnt < min_pts:
            break
        for i in range(n):
            inl[i] = r[i] < g
        got = True
        M = _sim_ls_masked(src, dst, inl)
    if not got:
        return M, np.zeros(n, np.bool_), np.nan, False
    _residuals_into(M, src, dst, r)
    g = gates[gates.shape[0] - 1]
    s2 = 0.0
    cnt = 0
    for i in range(n):
        inl[i] = r[i] < g
        if inl[i]:
            s2 += r[i] * r[i]
            cnt += 1
    rms = np.sqrt(s2 / cnt) if cnt > 0 else np.nan
    return M, inl, rms, True


def _residuals_into(M, src, dst, r):
    proj = M[2, 0] != 0.0 or M[2, 1] != 0.0 or M[2, 2] != 1.0
    for i in range(src.shape[0]):
        x, y = src[i, 0], src[i, 1]
        qx = M[0, 0] * x + M[0, 1] * y + M[0, 2]
        qy = M[1, 0] * x + M[1, 1] * y + M[1, 2]
        if proj:
            w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
            qx /= w
            qy /= w
        dx = qx - dst[i, 0]
        dy = qy - dst[i, 1]
        r[i] = np.sqrt(dx * dx + dy * dy)


def _sim_ls_masked(src, dst, mask):
    """fit_similarity_ls on the masked points (>= 1 assumed)."""
    n = 0
    msx = msy = mdx = mdy = 0.0
    for i in range(src.shape[0]):
        if mask[i]:
            msx += src[i, 0]
            msy += src[i, 1]
            mdx += dst[i, 0]
            mdy += dst[i, 1]
            n += 1
    msx /= n
    msy /= n
    mdx /= n
    mdy /= n
    var = 0.0
    sc = 0.0
    ss = 0.0
    for i in range(src.shape[0]):
        if mask[i]:
            ax, ay = src[i, 0] - msx, src[i, 1] - msy
            bx, by = dst[i, 0] - mdx, dst[i, 1] - mdy
            var += ax * ax + ay * ay
            sc += ax * bx + ay * by
            ss += ax * by - ay * bx
    M = np.eye(3)
    if var <= 1e-12:
        M[0, 2] = mdx - msx
        M[1, 2] = mdy - msy
        return M
    c = sc / var
    s = ss / var
    M[0, 0] = c
    M[0, 1] = -s
    M[1, 0] = s
    M[1, 1] = c
    M[0, 2] = mdx - (c * msx - s * msy)
    M[1, 2] = mdy - (s * msx + c * msy)
    return M


def _clustered_py(src, dst, P, b, inlier_px, min_inliers, hyp_max):
    """The vote and the fit of :func:`clustered_similarity` in loops (numba-compiled; the numpy
    version's ~40 small array calls cost ~0.2 ms a call, twice a frame). Returns (M, inliers,
    rms, hypotheses, state): state 0 = done (ok when >= min_inliers inliers), 1 = too few in
    the peak's cells (failed), 2 = the vote grid would exceed ``hyp_max`` cells or no match
    passed the loose gate (the caller's numpy path decides)."""
    n = src.shape[0]
    proj = P[2, 0] != 0.0 or P[2, 1] != 0.0 or P[2, 2] != 1.0
    r = np.empty((n, 2))
    ij = np.empty((n, 2), np.int64)
    for i in range(n):
        x, y = src[i, 0], src[i, 1]
        qx = x * P[0, 0] + y * P[0, 1] + P[0, 2]
        qy = x * P[1, 0] + y * P[1, 1] + P[1, 2]
        if proj:
            w = x * P[2, 0] + y * P[2, 1] + P[2, 2]
            qx /= w
            qy /= w
        r[i, 0] = dst[i, 0] - qx
        r[i, 1] = dst[i, 1] - qy
        ij[i, 0] = np.int64(np.floor(r[i, 0] / b))
        ij[i, 1] = np.int64(np.floor(r[i, 1] / b))
    lo0, lo1 = ij[0, 0], ij[0, 1]
    for i in range(n):
        lo0 = min(lo0, ij[i, 0])
        lo1 = min(lo1, ij[i, 1])
    hi0 = hi1 = 0
    for i in range(n):
        ij[i, 0] -= lo0 - 1                     # one empty cell of margin on each side
        ij[i, 1] -= lo1 - 1
        hi0 = max(hi0, ij[i, 0])
        hi1 = max(hi1, ij[i, 1])
    w, h = hi0 + 2, hi1 + 2
    dummy = np.zeros(n, np.bool_)
    if w * h > hyp_max:
        return P.copy(), dummy, np.nan, w * h, 2
    grid = np.zeros((h, w), np.int64)
    for i in range(n):
        grid[ij[i, 1], ij[i, 0]] += 1
    # the 3 x 3 box sum (zero outside), its first maximum in row-major order
    best, py, px = -1, 0, 0
    for yy in range(h):
        for xx in range(w):
            sacc = 0
            for dy in range(max(yy - 1, 0), min(yy + 1, h - 1) + 1):
                for dx in range(max(xx - 1, 0), min(xx + 1, w - 1) + 1):
                    sacc += grid[dy, dx]
            if sacc > best:
                best, py, px = sacc, yy, xx
    near = np.empty(n, np.bool_)
    cnt = 0
    for i in range(n):
        near[i] = abs(ij[i, 0] - px) <= 1 and abs(ij[i, 1] - py) <= 1
        if near[i]:
            cnt += 1
    if cnt < max(2, min_inliers):
        return P.copy(), dummy, np.nan, w * h, 1
    # the median of the peak's displacements (np.median: the mean of the two middle ones)
    cx = np.sort(r[near, 0])
    cy = np.sort(r[near, 1])
    k = cnt // 2
    if cnt % 2:
        c0, c1 = cx[k], cy[k]
    else:
        c0, c1 = 0.5 * (cx[k - 1] + cx[k]), 0.5 * (cy[k - 1] + cy[k])
    loose = np.empty(n, np.bool_)
    nl = 0
    for i in range(n):
        d0, d1 = r[i, 0] - c0, r[i, 1] - c1
        loose[i] = np.sqrt(d0 * d0 + d1 * d1) < 2.0 * b
        if loose[i]:
            nl += 1
    if nl == 0:
        return P.copy(), dummy, np.nan, w * h, 2
    M = _sim_ls_masked(src, dst, loose)
    gates = np.array([4.0 * inlier_px, 2.0 * inlier_px, inlier_px])
    M2, inl, rms, got = _refine_nb(M, src, dst, gates, 3)
    if not got:
        return M, inl, np.nan, w * h, 0
    return M2, inl, rms, w * h, 0


try:  # numba is a core dependency; the numpy path only keeps imports working without it
    from numba import njit as _njit
except ImportError:  # pragma: no cover
    _njit = None
if _njit is not None:
    _centroid = _njit(cache=True, nogil=True)(_centroid)
    _normaliser = _njit(cache=True, nogil=True)(_normaliser)
    _spread = _njit(cache=True, nogil=True)(_spread)
    _homography_nb = _njit(cache=True, nogil=True)(_homography_py)
    _residuals_into = _njit(cache=True, nogil=True)(_residuals_into)
    _sim_ls_masked = _njit(cache=True, nogil=True)(_sim_ls_masked)
    _refine_nb = _njit(cache=True, nogil=True)(_refine_py)
    _clustered_nb = _njit(cache=True, nogil=True)(_clustered_py)
else:  # pragma: no cover
    _refine_nb = _homography_nb = _clustered_nb = None


def _refine(M, src, dst, gates, min_pts=3):
    """LS refits with shrinking inlier gates; returns (M, inliers, rms)."""
    if _refine_nb is not None:
        M2, inl, rms, got = _refine_nb(np.ascontiguousarray(M, np.float64),
                                       np.ascontiguousarray(src, np.float64),
                                       np.ascontiguousarray(dst, np.float64),
                                       np.asarray(gates, np.float64), int(min_pts))
        if not got:
            return M, inl, float("nan")
        return M2, inl, float(rms)
    inl = None  # pragma: no cover (no numba)
    for g in gates:
        r = _residuals(M, src, dst)
        new = r < g
        if np.count_nonzero(new) < min_pts:
            break
        inl = new
        M = fit_similarity_ls(src[inl], dst[inl])
    if inl is None:
        return M, np.zeros(len(src), bool), float("nan")
    r = _residuals(M, src, dst)
    inl = r < gates[-1]
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
    return M, inl, rms


def clustered_similarity(src: np.ndarray, dst: np.ndarray, inlier_px: float = 2.0,
                         prior: np.ndarray | None = None, min_inliers: int = 3) -> Fit:
    """Clustered 1-point RANSAC (see module docstring). prior: (3, 3) predicted similarity."""
    src = np.asarray(src, np.float64).reshape(-1, 2)
    dst = np.asarray(dst, np.float64).reshape(-1, 2)
    n = len(src)
    if n < max(2, min_inliers):
        return _failed(n)
    P = np.eye(3) if prior is None else np.asarray(prior, np.float64)
    b = max(2.0 * float(inlier_px), 1.0)
    if _clustered_nb is not None and np.isfinite(b):
        M, inl, rms, hyp, state = _clustered_nb(
            np.ascontiguousarray(src), np.ascontiguousarray(dst), np.ascontiguousarray(P),
            b, float(inlier_px), int(min_inliers), 4_000_000)
        if state == 1:
            return _failed(n)
        if state == 0:
            return Fit(M, inl, float(rms), int(hyp), int(np.count_nonzero(inl)) >= min_inliers)
    return _clustered_np(src, dst, P, b, inlier_px, prior, min_inliers)


def _clustered_np(src, dst, P, b, inlier_px, prior, min_inliers) -> Fit:
    """The numpy path of :func:`clustered_similarity` (the kernel's reference; wild
    displacements)."""
    n = len(src)
    r = dst - apply(P, src)
    ij = np.floor(r / b).astype(np.int64)
    lo = ij.min(0)
    ij -= lo - 1                                     # one empty cell of margin on each side
    w, h = int(ij[:, 0].max()) + 2, int(ij[:, 1].max()) + 2
    if w * h > 4_000_000:                            # wild displacements: keep the central ones
        keep = np.all(np.abs(r - np.median(r, 0)) < 1000 * b, axis=1)
        return clustered_similarity(src[keep], dst[keep], inlier_px, prior, min_inliers) \
            if keep.sum() < n else _failed(n)
    grid = np.bincount(ij[:, 1] * w + ij[:, 0], minlength=w * h).reshape(h, w).astype(np.int32)
    box = cv2.boxFilter(grid.astype(np.float32), -1, (3, 3), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    py, px = np.unravel_index(int(np.argmax(box)), box.shape)
    near = (np.abs(ij[:, 0] - px) <= 1) & (np.abs(ij[:, 1] - py) <= 1)
    if np.count_nonzero(near) < max(2, min_inliers):
        return _failed(n)
    c = _median_rows(r[near])
    M = P.copy()
    M[:2, 2] += c                                   # correction of the prior's translation
    # verify on all, refine on inliers (loose gate first: the prior's scale/rotation may be off)
    d = r - c
    loose = np.sqrt((d * d).sum(1)) < 2.0 * b
    if _njit is not None and loose.any():
        M = _sim_ls_masked(src, dst, loose)
    else:
        M = fit_similarity_ls(src[loose], dst[loose])
    M, inl, rms = _refine(M, src, dst, (4.0 * inlier_px, 2.0 * inlier_px, inlier_px))
    ok = np.count_nonzero(inl) >= min_inliers
    return Fit(M, inl, rms, int(w * h), ok)


def ransac_similarity(src: np.ndarray, dst: np.ndarray, inlier_px: float = 2.0,
                      prior: np.ndarray | None = None, min_inliers: int = 3) -> Fit:
    """cv2.estimateAffinePartial2D (RANSAC, ``inlier_px``), then LS on its inliers."""
    src = np.asarray(src, np.float32).reshape(-1, 2)
    dst = np.asarray(dst, np.float32).reshape(-1, 2)
    n = len(src)
    if n < max(2, min_inliers):
        return _failed(n)
    A, mask = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                          ransacReprojThreshold=float(inlier_px),
                                          maxIters=2000, confidence=0.995, refineIters=0)
    if A is None:
        return _failed(n)
    M = np.vstack([A, [0.0, 0.0, 1.0]])
    M, inl, rms = _refine(M, src.astype(np.float64), dst.astype(np.float64), (inlier_px,))
    return Fit(M, inl, rms, 2000, np.count_nonzero(inl) >= min_inliers)


def magsac_similarity(src: np.ndarray, dst: np.ndarray, inlier_px: float = 2.0,
                      prior: np.ndarray | None = None, min_inliers: int = 3) -> Fit:
    """USAC_MAGSAC (on estimateAffine2D, see module docstring), then LS similarity on inliers."""
    src = np.asarray(src, np.float32).reshape(-1, 2)
    dst = np.asarray(dst, np.float32).reshape(-1, 2)
    n = len(src)
    if n < max(3, min_inliers):
        return _failed(n)
    A, mask = cv2.estimateAffine2D(src, dst, method=cv2.USAC_MAGSAC,
                                   ransacReprojThreshold=float(inlier_px), maxIters=2000,
                                   confidence=0.995)
    if A is None or mask is None or mask.sum() < 2:
        return _failed(n)
    m = mask.ravel().astype(bool)
    M = fit_similarity_ls(src[m], dst[m])
    M, inl, rms = _refine(M, src.astype(np.float64), dst.astype(np.float64), (inlier_px,))
    return Fit(M, inl, rms, 2000, np.count_nonzero(inl) >= min_inliers)


ESTIMATORS = {"clustered": clustered_similarity, "ransac": ransac_similarity,
              "magsac": magsac_similarity}


def estimate(method: str, src, dst, inlier_px: float = 2.0, prior=None, min_inliers: int = 3) -> Fit:
    """Dispatch by name ('clustered', 'ransac', 'magsac')."""
    try:
        fn = ESTIMATORS[method]
    except KeyError:
        raise ValueError(f"unknown estimator {method!r}; choose one of {', '.join(ESTIMATORS)}") from None
    return fn(src, dst, inlier_px, prior, min_inliers)
