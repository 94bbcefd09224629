"""Plane-induced homography decomposition and small rotation helpers (pure numpy/OpenCV).

Between two views of a plane with unit normal ``n`` (in the first camera's coordinates, pointing
away from the camera, i.e. down) at distance ``d``: ``X_2 = R X_1 + t`` and, in normalised
coordinates, ``A = K^-1 H K ~ R + (t/d) n^T``. For any ``u`` perpendicular to ``n``, ``A u ~ R u``,
so R follows from two such directions by orthogonal Procrustes, the scale of A from their norms,
and ``t/d = lambda A n - R n``. With ``n`` known (the ground is level; the keyframe's residual tilt
is estimated) this needs no SVD ambiguity resolution.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["decompose_plane_homography", "rotvec", "rotmat", "cross3"]


def cross3(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs ~15 us a call on 3-vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def rotvec(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (rad) of a rotation matrix."""
    v, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    return v.ravel()


def rotmat(v) -> np.ndarray:
    """(3, 3) rotation matrix of a rotation vector (rad)."""
    R, _ = cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))
    return R


def decompose_plane_homography(A: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """A: (3, 3) normalised homography view 1 -> view 2 (any scale); n: (3,) plane normal in view 1.

    Returns (R (3, 3), t_over_d (3,), lam) with ``lam * A = R + t_over_d n^T`` (least squares)."""
    n = np.asarray(n, np.float64)
    n = n / np.linalg.norm(n)
    e = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u1 = e - n * (e @ n)
    u1 /= np.linalg.norm(u1)
    u2 = cross3(n, u1)
    a1, a2 = A @ u1, A @ u2
    if A[2, 2] < 0:                     # keep the sign that maps points in front of the camera
        a1, a2, A = -a1, -a2, -A
    lam = 2.0 / (np.linalg.norm(a1) + np.linalg.norm(a2))
    b1, b2 = lam * a1, lam * a2
    B = np.stack([b1, b2, cross3(b1, b2)], 1)
    U = np.stack([u1, u2, n], 1)
    M = B @ U.T
    W, _, Vt = np.linalg.svd(M)
    R = W @ Vt
    if np.linalg.det(R) < 0:
        W[:, -1] *= -1
        R = W @ Vt
    t = lam * (A @ n) - R @ n
    return R, t, float(lam)
