"""Warp a raw frame to the virtual nadir camera, north-up (pure: OpenCV on arrays).

Same conventions as :mod:`companion.geometry` (virtual camera ``R_nv = R_bc_default``, i.e.
de-rotated by yaw: image top = north, image x = east). The odometry does its own warp rather than
calling :class:`companion.geometry.Rectifier` because it composes the rectification with a
*view* homography ``V`` (the predicted scale/rotation keyframe -> frame) in the same single warp, so
that KLT sees the frame in the keyframe's scale and orientation at no extra cost. The warp is the
exact rotation homography ``H = V K_v R_nv^T R_nc K^-1`` (lens distortion: through
cv2.initUndistortRectifyMap + remap, cached while the attitude changes less than
``[rectify] cache_tol_deg``).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from companion.geometry import R_BC_DEFAULT, Camera

__all__ = ["NadirWarper"]


class NadirWarper:
    """camera: the real camera; scale: virtual focal length / real (``[rectify] canvas_scale``)."""

    def __init__(self, camera: Camera, scale: float = 1.0, cache_tol_deg: float = 0.01):
        self.camera = camera
        f = 0.5 * (camera.fx + camera.fy) * float(scale)
        self.Kv = np.array([[f, 0.0, camera.cx], [0.0, f, camera.cy], [0.0, 0.0, 1.0]])
        self.Kv_inv = np.linalg.inv(self.Kv)
        self.K_inv = np.linalg.inv(camera.K)
        self.f = f
        self.size = (camera.width, camera.height)
        self._tol = math.radians(cache_tol_deg)
        self._cache = None

    def R_vc(self, attitude) -> np.ndarray:
        """(3, 3) real camera -> virtual nadir camera rotation for an attitude (rad)."""
        return R_BC_DEFAULT.T @ self.camera.R_nc(attitude.roll, attitude.pitch, attitude.yaw)

    def homography(self, attitude, V: np.ndarray | None = None) -> np.ndarray:
        """(3, 3) raw (undistorted) pixel -> virtual pixel (then ``V``)."""
        H = self.Kv @ self.R_vc(attitude) @ self.K_inv
        return H if V is None else V @ H

    def warp(self, image: np.ndarray, attitude, V: np.ndarray | None = None) -> np.ndarray:
        """The virtual view (H, W) uint8; outside the real view = 0."""
        if not self.camera.distorted:
            return cv2.warpPerspective(image, self.homography(attitude, V), self.size,
                                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        R = self.R_vc(attitude)
        Kn = self.Kv if V is None else V @ self.Kv
        key = (R, Kn)
        c = self._cache
        if c is None or np.abs(c[0] - R).max() > self._tol or np.abs(c[1] - Kn).max() > 1e-6:
            m1, m2 = cv2.initUndistortRectifyMap(self.camera.K, np.array(self.camera.dist), R, Kn,
                                                 self.size, cv2.CV_16SC2)
            self._cache = c = (R, Kn, m1, m2)
        del key
        return cv2.remap(image, c[2], c[3], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def mask(self, attitude, V: np.ndarray | None = None, margin: int = 0) -> np.ndarray:
        """(H, W) uint8 255 where the virtual pixel sees the real image (eroded by ``margin``)."""
        ones = np.full((self.camera.height, self.camera.width), 255, np.uint8)
        m = self.warp(ones, attitude, V)
        m = np.where(m > 254, 255, 0).astype(np.uint8)
        if margin > 0:
            m = cv2.erode(m, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
        return m
