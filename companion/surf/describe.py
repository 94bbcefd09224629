"""SURF descriptor (64-d, or 128-d extended; U-SURF option), as OpenCV xfeatures2d computes it.

Pure: no I/O, no clocks.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import _kernels as K
from .detect import check_image, integral
from .keypoints import Keypoints

__all__ = ["describe"]

_PATCH = 20
_DESC_SIGMA = 3.3
_g = cv2.getGaussianKernel(_PATCH, _DESC_SIGMA, ktype=cv2.CV_32F)[:, 0]
_DW = np.outer(_g, _g).astype(np.float32)
_MAX_LEVEL = 8      # box levels 1..8 px; larger patch cells use the integral image


def box_levels(img: np.ndarray, sizes: np.ndarray, upright: bool) -> np.ndarray:
    """(B, H, W) box-filtered copies of ``img`` (box side 1 .. B, cv2.blur) for the fast
    descriptor; B covers the keypoints' patch cells c ~ 1.2*size/9 up to ``_MAX_LEVEL``."""
    # the kernel's variance model: t = c**2 + 1 (rotated), c**2 - 2 (upright); it reads the
    # levels floor(sqrt(t)) and the next one
    s32 = np.asarray(sizes, np.float32) * np.float32(1.2) / np.float32(9.0)
    c = np.maximum(np.floor(21 * s32.astype(np.float64)), 1) / 21
    t = np.maximum(c * c + (-2.0 if upright else 1.0), 1.0)
    lo = np.floor(np.sqrt(t)).astype(np.int64)
    lo = lo[lo <= _MAX_LEVEL]
    need = np.zeros(_MAX_LEVEL + 3, np.bool_)
    for d in (-1, 0, 1, 2):        # +-1 margin against rounding differences with the kernel
        need[np.clip(lo + d, 1, _MAX_LEVEL)] = True
    need[_MAX_LEVEL + 1:] = False
    nb = int(max(1, np.flatnonzero(need).max() if need.any() else 1))
    L = np.empty((nb,) + img.shape, img.dtype)
    L[0] = img
    for b in range(2, nb + 1):
        if need[b]:               # levels no keypoint reads stay unset
            cv2.blur(img, (b, b), dst=L[b - 1], borderType=cv2.BORDER_REPLICATE)
    return L


def describe(image, keypoints: Keypoints, upright: bool = False, extended: bool = False, *,
             exact: bool = False, sum_image: np.ndarray | None = None) -> np.ndarray:
    """(N, 64) or (N, 128) float32 unit-length SURF descriptors, row i for keypoint i.

    Uses ``keypoints.angle`` (computed by :func:`companion.surf.detect`) unless ``upright``; then
    the axis-aligned window OpenCV's U-SURF uses. ``image`` as for detect (uint8, or float32 on
    the 0-255 scale).

    ``exact=False`` (default, fast): each patch pixel is an area mean read from the integral
    image (constant cost per keypoint; an approximation of OpenCV's resampling, see
    docs/surf.md). ``exact=True``: OpenCV's procedure (rotated bilinear window of 21s x 21s
    pixels, INTER_AREA to 21x21, uint8 rounding for uint8 input); cost grows with s**2.
    ``sum_image``: the integral image of ``image`` if already computed (HessianPyramid.sum).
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
    args = (keypoints.x.astype(np.float64), keypoints.y.astype(np.float64),
            keypoints.size.astype(np.float64), keypoints.angle.astype(np.float64),
            bool(upright), bool(extended))
    S = integral(img) if sum_image is None else sum_image
    if exact:
        K.describe_kernel(img, *args, img.dtype == np.uint8, _DW, out)
    elif min(img.shape) < 2:
        K.describe_fast_kernel(S, *args, _DW, out)
    else:
        # process keypoints grouped by box level and by row: better cache locality
        c = np.floor(keypoints.size * np.float32(1.2 * 21 / 9)) / 21
        order = np.lexsort((keypoints.y, np.floor(c)))
        args = tuple(a[order] if isinstance(a, np.ndarray) else a for a in args)
        tmp = np.empty_like(out)
        K.describe_levels_kernel(box_levels(img, keypoints.size, upright), S, *args, _DW, tmp)
        out[order] = tmp
    return out
