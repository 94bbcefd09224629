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
_MAX_LEVEL = 4      # full-resolution box levels 1..4 px
_MAX_HALF = 16      # half-resolution box levels 1..16 (= 2..32 px); larger cells: integral image


_UV = np.stack([np.tile(np.arange(21) - 10, 21), np.repeat(np.arange(21) - 10, 21)]).astype(np.float32)


def level_choice(sizes: np.ndarray, upright: bool, half: bool = True) -> np.ndarray:
    """Box level the fast descriptor samples per keypoint: b > 0 = box side b px of the full
    image (1 .. ``_MAX_LEVEL``), b < 0 = box side -b px of the half-resolution image (2x2 means;
    1 .. ``_MAX_HALF``), 0 = patch cell too large (integral-image path).

    The variance model: OpenCV's rotated kernel has c**2/12 + 1/6 (c = window/patch ratio ~
    1.2 size/9), a full-resolution box b sampled bilinearly (b**2 - 1)/12 + 1/6, so b**2 should
    be t = c**2 + 1 (upright, sampled by nearest pixel as OpenCV's upright window: c**2 - 2);
    a half-resolution box b' is a full box 2b' and its bilinear tent has twice the width:
    (4b'**2 - 1)/12 + 4/6, so 4b'**2 should be t - 6. The level whose variance is nearest is
    taken (an approximation: off by at most half a level step)."""
    s32 = np.asarray(sizes, np.float32) * np.float32(1.2) / np.float32(9.0)
    c = np.maximum(np.floor(21 * s32.astype(np.float64)), 1) / 21
    t = np.maximum(c * c + (-2.0 if upright else 1.0), 1.0)
    lo = np.floor(np.sqrt(t))
    lev = np.where(t <= lo * lo + lo + 0.5, lo, lo + 1).astype(np.int64)
    big = lev > _MAX_LEVEL
    if not half:
        lev[big] = 0
        return lev
    th = np.maximum(t[big] - 6.0, 4.0) / 4.0
    lo = np.floor(np.sqrt(th))
    bh = np.where(th <= lo * lo + lo + 0.5, lo, lo + 1).astype(np.int64)
    lev[big] = np.where(bh <= _MAX_HALF, -bh, 0)
    return lev


def box_levels(img: np.ndarray, lev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box-filtered copies of ``img`` for the fast descriptor (cv2.blur, border replicated):
    (B, H, W) full resolution, box side 1 .. B = max(lev), and (B2, H//2, W//2) of the
    half-resolution image (exact 2x2 means), B2 = max(-lev); only the levels in ``lev`` are
    computed (the others stay unset)."""
    nb = int(max(1, lev.max() if len(lev) else 1))
    L = np.empty((nb,) + img.shape, img.dtype)
    L[0] = img
    for b in np.unique(lev):
        if b >= 2:
            cv2.blur(img, (int(b), int(b)), dst=L[b - 1], borderType=cv2.BORDER_REPLICATE)
    nh = int(-lev.min()) if len(lev) and lev.min() < 0 else 0
    if nh == 0:
        return L, np.zeros((1, 2, 2), img.dtype)
    H2, W2 = img.shape[0] // 2, img.shape[1] // 2
    h = cv2.resize(img[:2 * H2, :2 * W2], (W2, H2), interpolation=cv2.INTER_AREA)
    L2 = np.empty((nh, H2, W2), img.dtype)
    for b in np.unique(-lev[lev < 0]):
        if b == 1:
            L2[0] = h
        else:
            cv2.blur(h, (int(b), int(b)), dst=L2[b - 1], borderType=cv2.BORDER_REPLICATE)
    return L, L2


def describe(image, keypoints: Keypoints, upright: bool = False, extended: bool = False, *,
             exact: bool = False, sum_image: np.ndarray | None = None) -> np.ndarray:
    """(N, 64) or (N, 128) float32 unit-length SURF descriptors, row i for keypoint i.

    Uses ``keypoints.angle`` (computed by :func:`companion.surf.detect`) unless ``upright``; then
    the axis-aligned window OpenCV's U-SURF uses. ``image`` as for detect (uint8, or float32 on
    the 0-255 scale).

    ``exact=False`` (default, fast): each patch pixel is a bilinear sample of a box-filtered
    copy of the image (full or half resolution) whose kernel has OpenCV's second moment
    (constant cost per keypoint; an approximation of OpenCV's resampling, see docs/surf.md). ``exact=True``: OpenCV's procedure (rotated bilinear window of 21s x 21s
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
    elif min(img.shape) < 2 or img.size >= 2 ** 31:     # (the level sampler's int32 offsets)
        K.describe_fast_kernel(S, *args, _DW, out)
    else:
        # process keypoints grouped by box level and by row: better cache locality
        lev = level_choice(keypoints.size, upright, half=min(img.shape) >= 4)
        order = np.lexsort((keypoints.y, lev))
        x, y, size, angle = (a[order] for a in args[:4])
        tmp = np.empty_like(out)
        L, L2 = box_levels(img, lev)
        K.describe_levels_kernel(L, L2, S, x, y, size, angle, lev[order],
                                 bool(upright), bool(extended), _DW, _UV, tmp)
        out[order] = tmp
    return out
