"""Pyramidal Lucas-Kanade of given points between two images, with a forward-backward check
(cv2.calcOpticalFlowPyrLK, or the same LK by :mod:`.lk`, which computes the derivatives only
in the windows). Pure: arrays in, arrays out.

References: B. D. Lucas, T. Kanade, "An Iterative Image Registration Technique with an
Application to Stereo Vision", IJCAI 1981; J.-Y. Bouguet, "Pyramidal Implementation of the Lucas
Kanade Feature Tracker" (Intel, 2000).
"""
from __future__ import annotations

import cv2
import numpy as np

from .lk import LkTemplates, lk_templates, lk_track

__all__ = ["track_klt", "pyramid"]

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02)


def track_klt(kf_image: np.ndarray, image: np.ndarray, pts: np.ndarray, predicted: np.ndarray,
              window: int = 21, levels: int = 3, fb_px: float | None = 0.5,
              impl: str = "numba", templates: LkTemplates | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` (N, 2) of ``kf_image`` into ``image`` (both (H, W) uint8) from the guesses
    ``predicted`` (N, 2), with ``levels`` pyramid levels above the base and a ``window`` px
    square window.

    Returns (tracked (N, 2) float32, ok (N,) bool): ok where both LK passes (forward from the
    guesses, backward from the forward result; at most 10 iterations per level or a step below
    0.02 px) tracked the point, it is inside the image and the forward-backward error is below
    ``fb_px``; ``fb_px`` None: the forward pass only (no backward check).

    ``impl`` "numba": :func:`.lk.lk_track` on each level (the same LK as cv2's in float32,
    derivatives only in the windows; the images may be given as :func:`pyramid` lists, e.g. kept
    per keyframe; ``templates``: the points' :func:`.lk.lk_templates` on ``kf_image``, or a list
    per level, made earlier, e.g. kept per keyframe); "cv2": cv2.calcOpticalFlowPyrLK."""
    if len(pts) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(np.asarray(pts, np.float32).reshape(-1, 1, 2))
    p1 = np.array(np.asarray(predicted, np.float32).reshape(-1, 1, 2))
    if p1.shape != p0.shape:
        raise ValueError(f"predicted has shape {np.shape(predicted)} but pts has shape "
                         f"{np.shape(pts)}")
    if impl == "numba":
        return _track_own(kf_image, image, p0.reshape(-1, 2), p1.reshape(-1, 2), int(window),
                          int(levels), fb_px, templates)
    if impl != "cv2":
        raise ValueError(f"impl {impl!r}: 'numba' or 'cv2'")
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


def pyramid(image: np.ndarray, levels: int, window: int) -> list[np.ndarray]:
    """[image, cv2.pyrDown(image), ...]: up to ``levels`` levels above the base, as cv2's
    buildOpticalFlowPyramid makes them (it stops before a level not larger than the window)."""
    pyr = [image]
    h, w = image.shape[:2]
    for _ in range(int(levels)):
        w, h = (w + 1) // 2, (h + 1) // 2
        if w <= window or h <= window:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _lk_pyr(kfp, curp, p0, guess, window, templates):
    """Forward pyramidal LK (Bouguet, as cv2): from the top level down, each level's result x 2
    the next one's guess; a point that fails on a level above the base keeps its position there
    (cv2 too); the base level's status is the result."""
    top = min(len(kfp), len(curp)) - 1
    q = guess * np.float32(1.0 / (1 << top))
    st = None
    for lev in range(top, -1, -1):
        t = templates[lev] if templates is not None and lev < len(templates) else None
        if t is None or t.window != window or t.pts.shape != p0.shape:
            t = lk_templates(kfp[lev], p0 * np.float32(1.0 / (1 << lev)), window)
        q, st = lk_track(t, curp[lev], q, _CRITERIA[1], _CRITERIA[2])
        if lev:
            q = q * np.float32(2.0)
    return q, st


def _track_own(kf_image, image, p0, p1, window, levels, fb_px, templates):
    """track_klt with :mod:`.lk` (same outputs as the cv2 path)."""
    kfp = kf_image if isinstance(kf_image, (list, tuple)) else pyramid(kf_image, levels, window)
    curp = image if isinstance(image, (list, tuple)) else pyramid(image, levels, window)
    kfp, curp = kfp[:levels + 1], curp[:levels + 1]
    if isinstance(templates, LkTemplates):
        templates = [templates]
    q, st1 = _lk_pyr(kfp, curp, p0, p1, window, templates)
    h, w = curp[0].shape[:2]
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] <= h - 1)
    if fb_px is None:
        return q, st1 & inside
    # the backward pass only for the points the forward pass kept (the others fail anyway)
    keep = np.flatnonzero(st1 & inside)
    ok = np.zeros(len(p0), bool)
    if len(keep):
        p0b, st2 = _lk_pyr(curp, kfp, q[keep], p0[keep], window, None)
        fb = np.sqrt(((p0b - p0[keep]) ** 2).sum(-1))
        ok[keep] = st2 & (fb < fb_px) & np.isfinite(fb)
    return q, ok
