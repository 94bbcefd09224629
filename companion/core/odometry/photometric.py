"""Does the fitted motion explain the image? A photometric check of a keyframe -> frame fit. Pure.

Points tracked by KLT (or matched) can agree on a motion that the images do not show: on a frame
without the keyframe's content (sensor noise, a lens cap, another place) LK stays near its
guesses, and guesses are consistent with each other, so the robust fit passes them as motion (in
issue 13 noise frames were "tracked" and sent 8 m off). The check: the current view warped back
into the keyframe by the fit, both reduced ``scale`` times (which averages the sensor noise out
and keeps the ground's pattern), and their normalised cross-correlation over the pixels both
views cover. A true fit of a textured ground correlates well above 0.5; unrelated images near 0.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["view_ncc", "reduce"]

_K3 = np.ones((3, 3), np.uint8)


def reduce(image: np.ndarray, scale: int = 4) -> np.ndarray:
    """``image`` (h, w) uint8 averaged over ``scale`` x ``scale`` blocks (cv2 INTER_AREA): what
    :func:`view_ncc` compares (a keyframe's can be made once and passed as ``kf_small``)."""
    h, w = image.shape[:2]
    return cv2.resize(image, (max(1, w // scale), max(1, h // scale)), interpolation=cv2.INTER_AREA)


def view_ncc(kf_image: np.ndarray, image: np.ndarray, H: np.ndarray, scale: int = 4,
             kf_small: np.ndarray | None = None) -> float:
    """NCC of ``kf_image`` and ``image`` (both (h, w) uint8 views, 0 = outside the view) after
    mapping ``image`` into the keyframe by ``H`` (3, 3: keyframe pixel -> image pixel), at
    1/``scale`` resolution; NaN when fewer than 100 pixels overlap or the overlap is flat.
    ``kf_small``: ``reduce(kf_image, scale)`` if already made."""
    a = reduce(kf_image, scale) if kf_small is None else kf_small
    sh, sw = a.shape
    b = reduce(image, scale)
    # S^-1 H S with S = diag(scale, scale, 1): the same map between the reduced views
    Hs = np.array(H, np.float64)
    Hs[:2, 2] /= scale
    Hs[2, :2] *= scale
    bw = cv2.warpPerspective(b, Hs, (sw, sh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid = cv2.erode(cv2.min(a, bw), _K3)          # both views cover the 3 x 3 around it
    n = cv2.countNonZero(valid)
    if n < 100:
        return float("nan")
    x = a.astype(np.float32)
    y = bw.astype(np.float32)
    mx, my = cv2.mean(x, valid)[0], cv2.mean(y, valid)[0]
    sxy = cv2.mean(cv2.multiply(x, y), valid)[0] - mx * my
    sxx = cv2.mean(cv2.multiply(x, x), valid)[0] - mx * mx
    syy = cv2.mean(cv2.multiply(y, y), valid)[0] - my * my
    den = float(np.sqrt(max(sxx, 0.0) * max(syy, 0.0)))
    return float(sxy / den) if den > 1e-9 else float("nan")
