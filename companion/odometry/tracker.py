"""Pyramidal Lucas-Kanade tracking of the keyframe's points straight from the keyframe image
(never chained frame to frame), with the predicted positions as initial flow and a
forward-backward check. Pure (OpenCV on the given arrays)."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["track_klt"]


def track_klt(kf_image: np.ndarray, image: np.ndarray, pts: np.ndarray, predicted: np.ndarray,
              window: int = 21, levels: int = 3, fb_px: float = 0.5,
              kf_pyramid=None) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` (N, 2) of ``kf_image`` into ``image`` starting from ``predicted`` (N, 2).

    Returns (tracked (N, 2) float32, ok (N,) bool): ok where both LK passes converged, the point
    is inside the image and the forward-backward error is below ``fb_px``."""
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(predicted, np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02)
    win = (int(window), int(window))
    src = kf_image  # (OpenCV's Python binding does not take a prebuilt pyramid reliably)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(src, image, p0, p1, winSize=win, maxLevel=int(levels),
                                          criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0b = p0.copy()
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(image, src, p1, p0b, winSize=win, maxLevel=int(levels),
                                           criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.sqrt(((p0b - p0) ** 2).sum(-1)).ravel()
    q = p1.reshape(-1, 2)
    h, w = image.shape[:2]
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_px) & inside & np.isfinite(fb)
    return q, ok
