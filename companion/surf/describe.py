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


_UV = np.stack([np.tile(np.arange(21) - 10, 21), np.repeat(np.arange(21) - 10, 21)]).astype(np.float32)


def level_choice(sizes: np.ndarray, upright: bool) -> np.ndarray:
    """Box level b (side b px, 1 .. ``_MAX_LEVEL``) the fast descriptor samples per keypoint, 0 =
    patch cell too large (integral-image path). The kernel's variance model: OpenCV's rotated
    kernel has c**2/12 + 1/6 (c = window/patch ratio ~ 1.2 size/9), a box b sampled bilinearly
    (b**2 - 1)/12 + 1/6, so b**2 should be t = c**2 + 1 (upright, sampled by nearest pixel as
    OpenCV's upright window: c**2 - 2); b = the integer whose square is nearest t
    (an approximation: the second moment is off by at most half a level step)."""
    s32 = np.asarray(sizes, np.float32) * np.float32(1.2) / np.float32(9.0)
    c = np.maximum(np.floor(21 * s32.astype(np.float64)), 1) / 21
    t = np.maximum(c * c + (-2.0 if upright else 1.0), 1.0)
    lo = np.minimum(np.floor(np.sqrt(t)), _MAX_LEVEL)
    lev = np.where(t <= lo * lo + lo + 0.5, lo, lo + 1).astype(np.int64)
    lev[t > _MAX_LEVEL * _MAX_LEVEL] = 0
    return lev


def box_levels(img: np.ndarray, lev: np.ndarray) -> np.ndarray:
    """(B, H, W) box-filtered copies of ``img`` (box side 1 .. B, cv2.blur, border replicated)
    for the fast descriptor, B = max(lev); only the levels in ``lev`` are computed (the others
    stay unset)."""
    nb = int(max(1, lev.max() if len(lev) else 1))
    L = np.empty((nb,) + img.shape, img.dtype)
    L[0] = img
    for b in np.unique(lev):
        if b >= 2:
            cv2.blur(img, (int(b), int(b)), dst=L[b - 1], borderType=cv2.BORDER_REPLICATE)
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
        lev = level_choice(keypoints.size, upright)
        order = np.lexsort((keypoints.y, lev))
        x, y, size, angle = (a[order] for a in args[:4])
        tmp = np.empty_like(out)
        K.describe_levels_kernel(box_levels(img, lev), S, x, y, size, angle, lev[order],
                                 bool(upright), bool(extended), _DW, _UV, tmp)
        out[order] = tmp
    return out
