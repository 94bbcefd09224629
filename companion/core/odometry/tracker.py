"""Pyramidal Lucas-Kanade of given points between two images, with a forward-backward check
(cv2.calcOpticalFlowPyrLK). Pure: arrays in, arrays out.

References: B. D. Lucas, T. Kanade, "An Iterative Image Registration Technique with an
Application to Stereo Vision", IJCAI 1981; J.-Y. Bouguet, "Pyramidal Implementation of the Lucas
Kanade Feature Tracker" (Intel, 2000).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["track_klt"]

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02)


def track_klt(kf_image: np.ndarray, image: np.ndarray, pts: np.ndarray, predicted: np.ndarray,
              window: int = 21, levels: int = 3, fb_px: float | None = 0.5
              ) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` (N, 2) of ``kf_image`` into ``image`` (both (H, W) uint8) from the guesses
    ``predicted`` (N, 2), with ``levels`` pyramid levels above the base and a ``window`` px
    square window.

    Returns (tracked (N, 2) float32, ok (N,) bool): ok where both LK passes (forward from the
    guesses, backward from the forward result; at most 10 iterations per level or a step below
    0.02 px) tracked the point, it is inside the image and the forward-backward error is below
    ``fb_px``; ``fb_px`` None: the forward pass only (no backward check)."""
    if len(pts) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 1, 2))
    p1 = np.array(np.asarray(predicted, np.float32).reshape(-1, 1, 2))
    if p1.shape != p0.shape:
        raise ValueError(f"predicted has shape {np.shape(predicted)} but pts has shape "
                         f"{np.shape(pts)}")
    win = (int(window), int(window))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(kf_image, image, p0, p1, winSize=win,
                                          maxLevel=int(levels), criteria=_CRITERIA,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    q = p1.reshape(-1, 2)
    h, w = image.shape[:2]
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    if fb_px is None:
        return q, (st1.ravel() == 1) & inside
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(image, kf_image, p1, p0.copy(), winSize=win,
                                           maxLevel=int(levels), criteria=_CRITERIA,
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.sqrt(((p0b - p0) ** 2).sum(-1)).ravel()
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_px) & inside & np.isfinite(fb)
    return q, ok
