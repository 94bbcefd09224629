"""SURF descriptor (64-d, or 128-d extended; U-SURF option), as OpenCV xfeatures2d computes it.

Pure: no I/O, no clocks.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import _kernels as K
from .detect import check_image
from .keypoints import Keypoints

__all__ = ["describe"]

_PATCH = 20
_DESC_SIGMA = 3.3
_g = cv2.getGaussianKernel(_PATCH, _DESC_SIGMA, ktype=cv2.CV_32F)[:, 0]
_DW = np.outer(_g, _g).astype(np.float32)


def describe(image, keypoints: Keypoints, upright: bool = False, extended: bool = False) -> np.ndarray:
    """(N, 64) or (N, 128) float32 unit-length SURF descriptors, row i for keypoint i.

    Uses ``keypoints.angle`` (computed by :func:`companion.surf.detect`) unless ``upright``; then
    the axis-aligned window OpenCV's U-SURF uses. ``image`` as for detect (uint8, or float32 on
    the 0-255 scale; uint8 samples are rounded as OpenCV does, float ones are not).
    """
    img = check_image(image)
    if not isinstance(keypoints, Keypoints):
        raise TypeError(f"keypoints must be companion.surf.Keypoints, got {type(keypoints).__name__}")
    n = len(keypoints)
    d = 128 if extended else 64
    out = np.zeros((n, d), np.float32)
    if n == 0:
        return out
    if not upright and (keypoints.angle < 0).any():
        raise ValueError("describe: some keypoints have no orientation (angle < 0); detect them with "
                         "companion.surf.detect (which orients them) or pass upright=True")
    if (keypoints.size <= 0).any() or not np.isfinite(keypoints.size).all():
        raise ValueError("describe: keypoint sizes must be finite and > 0")
    K.describe_kernel(img, keypoints.x.astype(np.float64), keypoints.y.astype(np.float64),
                      keypoints.size.astype(np.float64), keypoints.angle.astype(np.float64),
                      bool(upright), bool(extended), img.dtype == np.uint8, _DW, out)
    return out
