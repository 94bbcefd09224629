"""Metric motion from the fitted homography, robust to relief. Pure.

The ground point G below the current camera is seen at the current view's nadir pixel
(principal point moved by the frame's residual tilt); the fit maps it back into the keyframe
view, whose ray (through the keyframe's tilt as assigned when it was made, so that errors
telescope from keyframe to keyframe instead of accumulating) meets G. Where G really is in the
keyframe view is the plane's estimate plus the relief parallax of the inliers near the nadir
(:func:`nadir_parallax`); its depth is ``h`` (the rangefinder reads h at G itself, so a hill under
the camera does not change the scale) times the Euclidean depth ratio (:func:`depth_ratio`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.geometry import R_BC_DEFAULT

from .estimators import apply
from .geometry2d import cross3, rotmat

__all__ = ["depth_ratio", "nadir_parallax", "Nadir", "locate_nadir", "position"]

_E3 = np.array([0.0, 0.0, 1.0])


def depth_ratio(A: np.ndarray, xk: np.ndarray, fallback: float) -> float:
    """Depth ratio keyframe / frame (along the optical axes) of the ground point seen at ``xk``.

    A: (3, 3) plane homography keyframe -> frame in normalised coordinates, any scale; xk: (3,)
    the point in the keyframe, normalised homogeneous. A Euclidean plane homography
    ``R + t n^T / d`` has its middle singular value equal to 1, and maps ``Z_kf x_kf`` to
    ``Z_frame x_frame``, so the ratio is ``1 / (A xk)_z`` once A is divided by that singular value
    (sign: points in front of both cameras). This holds for any plane normal: the area scale
    ``sqrt(det J)`` of the image map equals the depth ratio only for a level plane; over a slope
    (the plane fitted to hills) a horizontal move of B at depth d changes it by slope x B / 2d
    (1 % per 0.08 rad at the keyframe spacing) although no depth changed. ``fallback`` is
    returned for a degenerate A."""
    sv = np.linalg.svd(A, compute_uv=False)
    if not (np.all(np.isfinite(sv)) and sv[1] > 0):
        return fallback
    z = float(A[2] @ xk) / float(sv[1])
    if z * float(xk[2]) < 0:
        z = -z
    if not (z > 0 and math.isfinite(z)):
        return fallback
    return 1.0 / z


def nadir_parallax(Hn: np.ndarray, src: np.ndarray, dst: np.ndarray, c_nad: np.ndarray,
                   radius_px: float, min_points: int) -> np.ndarray:
    """(2,) px: where the ground point under the current camera really is in the keyframe view,
    relative to where the plane homography puts it.

    Hn: (3, 3) plane homography keyframe -> frame (nominal px); src, dst: (N, 2) its inliers in
    the keyframe and the current view; c_nad: (2,) the current view's nadir pixel. Over relief
    (hills, buildings) a point off the fitted plane is seen displaced along the baseline by its
    parallax, f B dh / d^2 px (B: baseline, dh: height off the plane, d: depth): at 60 m with a
    keyframe 15 m back, 1 px and 0.1 m of position per 0.5 m of relief. The nadir's own parallax
    is taken as the Gaussian-weighted (sigma ``radius_px`` about c_nad in the current view) mean
    of the inliers' parallax ``src - Hn^-1(dst)`` (approximation: the relief is smooth over
    that radius). Zero with fewer than ``min_points`` inliers of weight > 0.1 (too few to
    average the tracking noise)."""
    if len(src) < max(min_points, 1):
        return np.zeros(2)
    Hi = np.linalg.inv(Hn)
    if _parallax_nb is None:  # pragma: no cover - numba is a core dependency
        q = src - apply(Hi, dst)
        w = np.exp(-0.5 * ((dst - c_nad) ** 2).sum(1) / (radius_px * radius_px))
        if np.count_nonzero(w > 0.1) < min_points:
            return np.zeros(2)
        return (w[:, None] * q).sum(0) / w.sum()
    out = np.empty(3)
    n_near = _parallax_nb(np.ascontiguousarray(Hi), np.ascontiguousarray(src, np.float64),
                          np.ascontiguousarray(dst, np.float64), float(c_nad[0]), float(c_nad[1]),
                          float(radius_px) * float(radius_px), out)
    if n_near < min_points:
        return np.zeros(2)
    return out[:2] / out[2]


def _parallax_py(Hi, src, dst, cx, cy, r2, out):
    """Kernel of :func:`nadir_parallax`: one pass over the inliers for the weighted sums of
    ``src - Hi(dst)`` (out[0:2]) and of the weights (out[2]); returns how many weights are > 0.1.
    The same arithmetic as the numpy version, summed in order (numpy sums pairwise: the results
    differ in the last bits, ~1e-16 relative)."""
    sx = sy = sw = 0.0
    near = 0
    for i in range(src.shape[0]):
        x, y = dst[i, 0], dst[i, 1]
        z = Hi[2, 0] * x + Hi[2, 1] * y + Hi[2, 2]
        qx = src[i, 0] - (Hi[0, 0] * x + Hi[0, 1] * y + Hi[0, 2]) / z
        qy = src[i, 1] - (Hi[1, 0] * x + Hi[1, 1] * y + Hi[1, 2]) / z
        w = np.exp(-0.5 * ((x - cx) ** 2 + (y - cy) ** 2) / r2)
        if w > 0.1:
            near += 1
        sx += w * qx
        sy += w * qy
        sw += w
    out[0], out[1], out[2] = sx, sy, sw
    return near


try:  # numba is a core dependency; the numpy path only keeps imports working without it
    from numba import njit as _njit
    _parallax_nb = _njit(cache=True, nogil=True)(_parallax_py)
except ImportError:  # pragma: no cover
    _parallax_nb = None


@dataclass
class Nadir:
    """x_k: (2,) where the ground point under the current camera is in the keyframe view (px);
    s: depth ratio keyframe / frame there; nd_z: the vertical's z in the current camera."""
    x_k: np.ndarray
    s: float
    nd_z: float


def locate_nadir(H: np.ndarray, rho: np.ndarray, si: np.ndarray, di: np.ndarray, c: np.ndarray,
                 f: float, Kv: np.ndarray, Kv_inv: np.ndarray, parallax_radius_px: float,
                 parallax_min_points: int) -> Nadir:
    """H: (3, 3) homography keyframe -> frame; rho: (2,) the frame's residual tilt (rad); si, di:
    the inliers; c, f, Kv, Kv_inv: the virtual view's principal point, focal length, K, K^-1."""
    D = rotmat([rho[0], rho[1], 0.0])
    nd = D.T @ _E3
    c_nad = c + f * nd[:2] / nd[2]
    Hn = H / H[2, 2]
    x_k = apply(np.linalg.inv(Hn), c_nad[None])[0]
    if parallax_radius_px > 0:
        x_k = x_k + nadir_parallax(Hn, si, di, c_nad, parallax_radius_px, parallax_min_points)
    wk = float(Hn[2, 0] * x_k[0] + Hn[2, 1] * x_k[1] + Hn[2, 2])
    s_area = math.sqrt(abs(float(np.linalg.det(Hn))) / abs(wk) ** 3)
    s = depth_ratio(Kv_inv @ Hn @ Kv, Kv_inv @ np.array([x_k[0], x_k[1], 1.0]), s_area)
    return Nadir(x_k, s, float(nd[2]))


def position(kf_pos: np.ndarray, nadir: Nadir, h: float, rho_kf: np.ndarray,
             rho_kf_best: np.ndarray, c: np.ndarray, f: float) -> np.ndarray:
    """(2,) north, east of the camera (m). ``h``: height above G (m); rho_kf: the keyframe's tilt
    as made (its rays); rho_kf_best: the best estimate of it now (corrects the sideways drift a
    climb through a tilted keyframe view would give)."""
    x_k = nadir.x_k
    ray = R_BC_DEFAULT @ rotmat([rho_kf[0], rho_kf[1], 0.0]) @ np.array(
        [(x_k[0] - c[0]) / f, (x_k[1] - c[1]) / f, 1.0])
    # s is the ratio of the depths along the two views' optical axes: G's depth in the current
    # view is h nd_z, in the keyframe's s times that, and its ray (z = 1 in the keyframe's
    # camera) scales to G's offset
    depth_k = h * nadir.s * nadir.nd_z * float(ray[2])          # vertical drop C_kf -> G
    pos = kf_pos + h * nadir.s * nadir.nd_z * ray[:2]
    d_rho = np.array([rho_kf_best[0] - rho_kf[0], rho_kf_best[1] - rho_kf[1], 0.0])
    return pos + (R_BC_DEFAULT @ cross3(d_rho, np.array([0.0, 0.0, depth_k - h])))[:2]
