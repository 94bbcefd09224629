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
    """Least-squares homography src -> dst (what cv2.findHomography does with method 0: points
    rounded to float32, Hartley-normalised DLT, then at most 10 Levenberg-Marquardt steps on
    the reprojection error in dst); None if degenerate. (3, 3) with H[2, 2] = 1. Needs >= 8
    points."""
    if len(src) < 8:
        return None
    if _homography_nb is not None:
        H = np.empty((3, 3))
        ok = _homography_nb(np.ascontiguousarray(src, np.float64),
                            np.ascontiguousarray(dst, np.float64), H)
        if not ok:
            return None
    else:  # pragma: no cover (no numba)
        H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
        if H is None:
            return None
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return None
    return H / H[2, 2]


def _homography_py(src, dst, H):
    """Kernel of :func:`fit_homography_ls`; writes H (3, 3), returns False if degenerate. Our
    own implementation of OpenCV's method-0 homography (HomographyEstimatorCallback::runKernel
    and the LM refinement of findHomography), ~8x faster than the cv2 call on ~300 points."""
    n = src.shape[0]
    S = np.empty((n, 2))
    Dp = np.empty((n, 2))
    for i in range(n):                       # findHomography converts the points to float32
        S[i, 0] = np.float32(src[i, 0])
        S[i, 1] = np.float32(src[i, 1])
        Dp[i, 0] = np.float32(dst[i, 0])
        Dp[i, 1] = np.float32(dst[i, 1])
    cMx = cMy = cmx = cmy = 0.0
    for i in range(n):
        cMx += S[i, 0]
        cMy += S[i, 1]
        cmx += Dp[i, 0]
        cmy += Dp[i, 1]
    cMx /= n
    cMy /= n
    cmx /= n
    cmy /= n
    sMx = sMy = smx = smy = 0.0
    for i in range(n):
        sMx += abs(S[i, 0] - cMx)
        sMy += abs(S[i, 1] - cMy)
        smx += abs(Dp[i, 0] - cmx)
        smy += abs(Dp[i, 1] - cmy)
    eps = 2.220446049250313e-16
    if abs(smx) < eps or abs(smy) < eps or abs(sMx) < eps or abs(sMy) < eps:
        return False
    smx = n / smx
    smy = n / smy
    sMx = n / sMx
    sMy = n / sMy
    L = np.zeros((9, 9))
    lx = np.empty(9)
    ly = np.empty(9)
    for i in range(n):
        x = (Dp[i, 0] - cmx) * smx
        y = (Dp[i, 1] - cmy) * smy
        X = (S[i, 0] - cMx) * sMx
        Y = (S[i, 1] - cMy) * sMy
        lx[0] = X
        lx[1] = Y
        lx[2] = 1.0
        lx[3] = 0.0
        lx[4] = 0.0
        lx[5] = 0.0
        lx[6] = -x * X
        lx[7] = -x * Y
        lx[8] = -x
        ly[0] = 0.0
        ly[1] = 0.0
        ly[2] = 0.0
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
    w, V = np.linalg.eigh(L)                 # ascending: column 0 is the null vector
    H0 = np.empty((3, 3))
    for j in range(9):
        H0[j // 3, j % 3] = V[j, 0]
    inv_n = np.array([[1.0 / smx, 0.0, cmx], [0.0, 1.0 / smy, cmy], [0.0, 0.0, 1.0]])
    n2 = np.array([[sMx, 0.0, -cMx * sMx], [0.0, sMy, -cMy * sMy], [0.0, 0.0, 1.0]])
    Hd = inv_n @ H0 @ n2
    if abs(Hd[2, 2]) < 1e-300:
        return False
    Hd = Hd / Hd[2, 2]
    # Levenberg-Marquardt on the 8 parameters (H22 = 1), at most 10 iterations (OpenCV's
    # LMSolver: lambda 1, halved above a gain ratio of 0.75, raised by nu below 0.25, steps
    # on the diagonal-scaled normal equations; stops when the step or the residual is below
    # FLT_EPSILON)
    x = np.empty(8)
    for j in range(8):
        x[j] = Hd[j // 3, j % 3]
    r = np.empty(2 * n)
    J = np.empty((2 * n, 8))
    S0 = _h_residuals(x, S, Dp, r, J, True)
    A = J.T @ J
    v = J.T @ r
    Dg = np.empty(8)
    for j in range(8):
        Dg[j] = A[j, j]
    lam = 1.0
    lc = 0.75
    rd = np.empty(2 * n)
    feps = 1.1920928955078125e-07
    for it in range(10):
        Ap = A.copy()
        for j in range(8):
            Ap[j, j] += lam * Dg[j]
        d = np.linalg.solve(Ap, v)
        xd = x - d
        Sd = _h_residuals(xd, S, Dp, rd, J, False)
        td = 2.0 * v - A @ d
        dS = 0.0
        for j in range(8):
            dS += d[j] * td[j]
        R = (S0 - Sd) / (dS if abs(dS) > eps else 1.0)
        if R > 0.75:
            lam *= 0.5
            if lam < lc:
                lam = 0.0
        elif R < 0.25:
            t = 0.0
            for j in range(8):
                t += d[j] * v[j]
            nu = (Sd - S0) / (t if abs(t) > eps else 1.0) + 2.0
            nu = min(max(nu, 2.0), 10.0)
            if lam == 0.0:
                Ai = np.linalg.inv(A)
                mx = eps
                for j in range(8):
                    mx = max(mx, abs(Ai[j, j]))
                lam = lc = 1.0 / mx
                nu *= 0.5
            lam *= nu
        if Sd < S0:
            S0 = Sd
            x = xd
            _h_residuals(x, S, Dp, r, J, True)
            A = J.T @ J
            v = J.T @ r
        dmax = 0.0
        for j in range(8):
            dmax = max(dmax, abs(d[j]))
        rmax = 0.0
        for j in range(2 * n):
            rmax = max(rmax, abs(r[j]))
        if dmax < feps or rmax < feps:
            break
    for j in range(8):
        H[j // 3, j % 3] = x[j]
    H[2, 2] = 1.0
    return True


def _h_residuals(h, S, Dp, r, J, want_j):
    """Reprojection residuals (2N,) of the 8-parameter homography h and their Jacobian."""
    s = 0.0
    for i in range(S.shape[0]):
        X, Y = S[i, 0], S[i, 1]
        ww = h[6] * X + h[7] * Y + 1.0
        ww = 1.0 / ww if abs(ww) > 2.220446049250313e-16 else 0.0
        xi = (h[0] * X + h[1] * Y + h[2]) * ww
        yi = (h[3] * X + h[4] * Y + h[5]) * ww
        ex = xi - Dp[i, 0]
        ey = yi - Dp[i, 1]
        r[2 * i] = ex
        r[2 * i + 1] = ey
        s += ex * ex + ey * ey
        if want_j:
            J[2 * i, 0] = X * ww
            J[2 * i, 1] = Y * ww
            J[2 * i, 2] = ww
            J[2 * i, 3] = 0.0
            J[2 * i, 4] = 0.0
            J[2 * i, 5] = 0.0
            J[2 * i, 6] = -X * ww * xi
            J[2 * i, 7] = -Y * ww * xi
            J[2 * i + 1, 0] = 0.0
            J[2 * i + 1, 1] = 0.0
            J[2 * i + 1, 2] = 0.0
            J[2 * i + 1, 3] = X * ww
            J[2 * i + 1, 4] = Y * ww
            J[2 * i + 1, 5] = ww
            J[2 * i + 1, 6] = -X * ww * yi
            J[2 * i + 1, 7] = -Y * ww * yi
    return s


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
    _h_residuals = _njit(cache=True, nogil=True)(_h_residuals)
    _homography_nb = _njit(cache=True, nogil=True)(_homography_py)
else:  # pragma: no cover
    _refine_nb = _homography_nb = None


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
