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
    """Least-squares homography src -> dst; None if degenerate. (3, 3), H[2, 2] = 1; >= 8 points.

    What cv2.findHomography does with method 0 (our implementation; equal to it within 1e-3 px,
    ``tests/test_estimators.py``, ~2x faster on ~300 points): points rounded to float32,
    Hartley-normalised DLT (centroid and mean absolute deviation), the null vector of the 9x9
    normal matrix, then at most 10 Levenberg-Marquardt steps on the reprojection error in dst."""
    if len(src) < 8:
        return None
    if _dlt_normal is None:  # pragma: no cover (no numba)
        H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
        if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
            return None
        return H / H[2, 2]
    S = np.ascontiguousarray(np.asarray(src, np.float64).astype(np.float32), np.float64)
    D = np.ascontiguousarray(np.asarray(dst, np.float64).astype(np.float32), np.float64)
    H = np.empty((3, 3))
    code = _homography_kernel(S, D, H)
    if code == 1:
        return H if np.all(np.isfinite(H)) else None
    if code == 0:
        return None
    # (code 2: the null vector's inverse iteration did not settle -- a near-degenerate set --:
    # LAPACK's eigh decides)
    L, norm = _dlt_normal(S, D)
    if not np.all(np.isfinite(norm)):
        return None
    cMx, cMy, sMx, sMy, cmx, cmy, smx, smy = norm
    w, V = np.linalg.eigh(L)                 # ascending: column 0 spans the null space
    H0 = V[:, 0].reshape(3, 3)
    inv_n = np.array([[1.0 / smx, 0.0, cmx], [0.0, 1.0 / smy, cmy], [0.0, 0.0, 1.0]])
    n2 = np.array([[sMx, 0.0, -cMx * sMx], [0.0, sMy, -cMy * sMy], [0.0, 0.0, 1.0]])
    H = inv_n @ H0 @ n2
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    x = _lm_refine((H / H[2, 2]).ravel()[:8].copy(), S, D)
    H = np.append(x, 1.0).reshape(3, 3)
    return H if np.all(np.isfinite(H)) else None


def _lm_refine(x, S, D):
    """Levenberg-Marquardt on the 8 homography parameters x (H22 = 1), OpenCV's LMSolver
    scheme: lambda 1, halved above a gain ratio of 0.75 (0 below 0.75), raised by nu in
    [2, 10] below 0.25, damping on the normal matrix' diagonal; at most 10 steps, stops when the
    step or the largest residual is below FLT_EPSILON. Returns the refined x."""
    A, v, S0, rmax = _h_normal(x, S, D)
    Dg = np.empty(8)
    for j in range(8):
        Dg[j] = A[j, j]
    lam = 1.0
    lc = 0.75
    eps = 2.220446049250313e-16
    feps = 1.1920928955078125e-07
    Ap = np.empty((8, 8))
    for it in range(10):
        for j in range(8):
            for k in range(8):
                Ap[j, k] = A[j, k]
            Ap[j, j] += lam * Dg[j]
        d, ok = _solve8(Ap, v)
        if not ok:
            break
        xd = x - d
        Sd = _h_sse(xd, S, D)
        dS = 0.0
        t = 0.0
        for j in range(8):
            ad = 0.0
            for k in range(8):
                ad += A[j, k] * d[k]
            dS += d[j] * (2.0 * v[j] - ad)
            t += d[j] * v[j]
        R = (S0 - Sd) / (dS if abs(dS) > eps else 1.0)
        if R > 0.75:
            lam *= 0.5
            if lam < lc:
                lam = 0.0
        elif R < 0.25:
            nu = (Sd - S0) / (t if abs(t) > eps else 1.0) + 2.0
            nu = min(max(nu, 2.0), 10.0)
            if lam == 0.0:
                mx = eps
                for j in range(8):                # diagonal of A^-1, column by column
                    e = np.zeros(8)
                    e[j] = 1.0
                    for k in range(8):
                        for m in range(8):
                            Ap[k, m] = A[k, m]
                    col, ok = _solve8(Ap, e)
                    if ok:
                        mx = max(mx, abs(col[j]))
                lam = lc = 1.0 / mx
                nu *= 0.5
            lam *= nu
        if Sd < S0:
            x = xd
            A, v, S0, rmax = _h_normal(x, S, D)
        dmax = 0.0
        for j in range(8):
            dmax = max(dmax, abs(d[j]))
        if dmax < feps or rmax < feps:
            break
    return x


def _solve8(A, b):
    """Solve A x = b (A overwritten) by Gaussian elimination with partial pivoting;
    (x, False) if A is singular."""
    n = A.shape[0]
    x = b.copy()
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(A[i, c]) > abs(A[p, c]):
                p = i
        if A[p, c] == 0.0:
            return x, False
        if p != c:
            for k in range(n):
                tmp = A[c, k]
                A[c, k] = A[p, k]
                A[p, k] = tmp
            tmp = x[c]
            x[c] = x[p]
            x[p] = tmp
        for i in range(c + 1, n):
            f = A[i, c] / A[c, c]
            if f != 0.0:
                for k in range(c, n):
                    A[i, k] -= f * A[c, k]
                x[i] -= f * x[c]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for k in range(c + 1, n):
            acc -= A[c, k] * x[k]
        x[c] = acc / A[c, c]
    return x, True


def _homography_kernel(S, D, H):
    """The whole of :func:`fit_homography_ls` for float32-rounded S, D (N, 2): writes H;
    returns 1 (done), 0 (degenerate) or 2 (null vector unsettled: use eigh). The null vector of
    the 9x9 normal matrix L by inverse iteration on L + delta I (delta = 1e-13 trace L), to
    1e-14; it equals eigh's smallest eigenvector up to sign (irrelevant: H is scaled by H22)."""
    L, norm = _dlt_normal(S, D)
    if not norm[0] == norm[0]:
        return 0
    n = 9
    tr = 0.0
    for i in range(n):
        tr += L[i, i]
    if not tr > 0.0:
        return 0
    M = L.copy()
    for i in range(n):
        M[i, i] += 1e-13 * tr
    # LU with partial pivoting, in place
    piv = np.arange(n)
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if M[p, c] == 0.0:
            return 2
        if p != c:
            for k in range(n):
                tmp = M[c, k]
                M[c, k] = M[p, k]
                M[p, k] = tmp
            tp = piv[c]
            piv[c] = piv[p]
            piv[p] = tp
        for i in range(c + 1, n):
            M[i, c] /= M[c, c]
            f = M[i, c]
            if f != 0.0:
                for k in range(c + 1, n):
                    M[i, k] -= f * M[c, k]
    x = np.ones(n) / 3.0
    y = np.empty(n)
    settled = False
    for it in range(60):
        for i in range(n):                   # forward substitution (unit lower), permuted rhs
            acc = x[piv[i]]
            for k in range(i):
                acc -= M[i, k] * y[k]
            y[i] = acc
        for i in range(n - 1, -1, -1):       # back substitution
            acc = y[i]
            for k in range(i + 1, n):
                acc -= M[i, k] * y[k]
            y[i] = acc / M[i, i]
        nrm = 0.0
        for i in range(n):
            nrm += y[i] * y[i]
        nrm = np.sqrt(nrm)
        if not nrm > 0.0:
            return 2
        dot = 0.0
        for i in range(n):
            y[i] /= nrm
            dot += y[i] * x[i]
        sg = 1.0 if dot >= 0.0 else -1.0
        ch = 0.0
        for i in range(n):
            ch = max(ch, abs(sg * y[i] - x[i]))
            x[i] = sg * y[i]
        if ch < 1e-14:
            settled = True
            break
    if not settled:
        return 2
    cMx, cMy, sMx, sMy, cmx, cmy, smx, smy = (norm[0], norm[1], norm[2], norm[3], norm[4],
                                              norm[5], norm[6], norm[7])
    # H = inv_n @ H0 @ n2 with inv_n = [[1/smx, 0, cmx], [0, 1/smy, cmy], [0, 0, 1]],
    # n2 = [[sMx, 0, -cMx sMx], [0, sMy, -cMy sMy], [0, 0, 1]]
    inv_n = np.array([[1.0 / smx, 0.0, cmx], [0.0, 1.0 / smy, cmy], [0.0, 0.0, 1.0]])
    n2 = np.array([[sMx, 0.0, -cMx * sMx], [0.0, sMy, -cMy * sMy], [0.0, 0.0, 1.0]])
    T1 = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                T1[i, j] += inv_n[i, k] * x[3 * k + j]
    Hd = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                Hd[i, j] += T1[i, k] * n2[k, j]
    if not abs(Hd[2, 2]) > 1e-12:
        return 0
    h = np.empty(8)
    for j in range(8):
        h[j] = Hd[j // 3, j % 3] / Hd[2, 2]
    h = _lm_refine(h, S, D)
    for j in range(8):
        H[j // 3, j % 3] = h[j]
    H[2, 2] = 1.0
    return 1


def _dlt_normal(S, D):
    """The normalised DLT's 9x9 normal matrix of src S -> dst D (N, 2) and the normalisation
    (cMx, cMy, sMx, sMy, cmx, cmy, smx, smy): centroids and N / sum |deviation| per axis
    (NaN if a spread is zero)."""
    n = S.shape[0]
    cMx = cMy = cmx = cmy = 0.0
    for i in range(n):
        cMx += S[i, 0]
        cMy += S[i, 1]
        cmx += D[i, 0]
        cmy += D[i, 1]
    cMx /= n
    cMy /= n
    cmx /= n
    cmy /= n
    sMx = sMy = smx = smy = 0.0
    for i in range(n):
        sMx += abs(S[i, 0] - cMx)
        sMy += abs(S[i, 1] - cMy)
        smx += abs(D[i, 0] - cmx)
        smy += abs(D[i, 1] - cmy)
    L = np.zeros((9, 9))
    norm = np.full(8, np.nan)
    tiny = 2.220446049250313e-16
    if smx < tiny or smy < tiny or sMx < tiny or sMy < tiny:
        return L, norm
    smx = n / smx
    smy = n / smy
    sMx = n / sMx
    sMy = n / sMy
    lx = np.zeros(9)
    ly = np.zeros(9)
    for i in range(n):
        x = (D[i, 0] - cmx) * smx
        y = (D[i, 1] - cmy) * smy
        X = (S[i, 0] - cMx) * sMx
        Y = (S[i, 1] - cMy) * sMy
        lx[0] = X
        lx[1] = Y
        lx[2] = 1.0
        lx[6] = -x * X
        lx[7] = -x * Y
        lx[8] = -x
        ly[3] = X
        ly[4] = Y
        ly[5] = 1.0
        ly[6] = -y * X
        ly[7] = -y * Y
        ly[8] = -y
        for j in range(9):
            for k in range(j, 9):
                L[j, k] += lx[j] * lx[k] + ly[j] * ly[k]
    for j in range(9):
        for k in range(j):
            L[j, k] = L[k, j]
    norm[0] = cMx
    norm[1] = cMy
    norm[2] = sMx
    norm[3] = sMy
    norm[4] = cmx
    norm[5] = cmy
    norm[6] = smx
    norm[7] = smy
    return L, norm


def _h_normal(h, S, D):
    """Gauss-Newton normal equations of the reprojection error of the 8-parameter homography
    h (H22 = 1): J^T J (8, 8), J^T r (8,), the sum of squared residuals and the largest |r|."""
    A = np.zeros((8, 8))
    v = np.zeros(8)
    sse = 0.0
    rmax = 0.0
    jx = np.zeros(8)
    jy = np.zeros(8)
    for i in range(S.shape[0]):
        X, Y = S[i, 0], S[i, 1]
        ww = h[6] * X + h[7] * Y + 1.0
        ww = 1.0 / ww if abs(ww) > 2.220446049250313e-16 else 0.0
        xi = (h[0] * X + h[1] * Y + h[2]) * ww
        yi = (h[3] * X + h[4] * Y + h[5]) * ww
        ex = xi - D[i, 0]
        ey = yi - D[i, 1]
        sse += ex * ex + ey * ey
        rmax = max(rmax, abs(ex), abs(ey))
        jx[0] = X * ww
        jx[1] = Y * ww
        jx[2] = ww
        jx[6] = -X * ww * xi
        jx[7] = -Y * ww * xi
        jy[3] = X * ww
        jy[4] = Y * ww
        jy[5] = ww
        jy[6] = -X * ww * yi
        jy[7] = -Y * ww * yi
        for j in range(8):
            v[j] += jx[j] * ex + jy[j] * ey
            for k in range(j, 8):
                A[j, k] += jx[j] * jx[k] + jy[j] * jy[k]
    for j in range(8):
        for k in range(j):
            A[j, k] = A[k, j]
    return A, v, sse, rmax


def _h_sse(h, S, D):
    """Sum of squared reprojection residuals of the 8-parameter homography h."""
    sse = 0.0
    for i in range(S.shape[0]):
        X, Y = S[i, 0], S[i, 1]
        ww = h[6] * X + h[7] * Y + 1.0
        ww = 1.0 / ww if abs(ww) > 2.220446049250313e-16 else 0.0
        ex = (h[0] * X + h[1] * Y + h[2]) * ww - D[i, 0]
        ey = (h[3] * X + h[4] * Y + h[5]) * ww - D[i, 1]
        sse += ex * ex + ey * ey
    return sse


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


try:  # numba is a core dependency; the numpy path only keeps imports working without it
    from numba import njit as _njit
except ImportError:  # pragma: no cover
    _njit = None
if _njit is not None:
    _residuals_into = _njit(cache=True, nogil=True)(_residuals_into)
    _sim_ls_masked = _njit(cache=True, nogil=True)(_sim_ls_masked)
    _refine_nb = _njit(cache=True, nogil=True)(_refine_py)
    _dlt_normal = _njit(cache=True, nogil=True)(_dlt_normal)
    _h_normal = _njit(cache=True, nogil=True)(_h_normal)
    _h_sse = _njit(cache=True, nogil=True)(_h_sse)
    _solve8 = _njit(cache=True, nogil=True)(_solve8)
    _lm_refine = _njit(cache=True, nogil=True)(_lm_refine)
    _homography_kernel = _njit(cache=True, nogil=True)(_homography_kernel)
else:  # pragma: no cover
    _refine_nb = _dlt_normal = None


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
    r = dst - apply(P, src)
    b = max(2.0 * float(inlier_px), 1.0)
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
    c = np.median(r[near], axis=0)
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
