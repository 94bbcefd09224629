"""Run every SURF kernel a configuration can reach once, on a synthetic frame (pure: the results
are thrown away), so that numba compiles (or loads from its cache) all of them before the first
real frame -- including the ones a short VO warm-up may never hit: the unfused NMS the in-frame
loop runs when it lowers the threshold below the cached maxima, the whole-layer fallback of the
lazy outer layers at very low thresholds, the mask tests, and (``describe=True``) the orientation
and the configured descriptor variant (fast levels, exact, extended, upright). The default VO
(KLT on the keyframes' SURF points) detects without orientation or descriptors: only those
kernels are warmed for it (the others would be loaded into the service for nothing; ~1 MB)."""
from __future__ import annotations

import cv2
import numpy as np

from companion.config import AdaptiveConfig, SurfConfig

from .adaptive import SurfDetector
from .describe import describe as describe_keypoints
from .detect import HessianPyramid

__all__ = ["warm_kernels"]


def _texture(h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def warm_kernels(surf: SurfConfig | None = None, adaptive: AdaptiveConfig | None = None,
                 shape: tuple[int, int] = (480, 640), describe: bool = True) -> int:
    """Exercise the SURF kernels for ``surf``/``adaptive`` (defaults if None) on a synthetic
    ``shape`` frame; returns the number of keypoints described (``describe=False``: detected
    without orientation, as the KLT tracker's keyframes are), > 0 when all ran."""
    surf = surf if surf is not None else SurfConfig()
    adaptive = adaptive if adaptive is not None else AdaptiveConfig()
    img = _texture(*shape)
    mask = np.full(shape, 255, np.uint8)
    mask[: shape[0] // 8] = 0                       # an invalid band: mask test, distance map
    n = 0
    # the configured mode twice (the second frame starts from the adapted threshold), with and
    # without a mask; then the unfused NMS below the cached maxima and the whole-layer fallback
    det = SurfDetector(surf, adaptive)
    for m in (mask, None):
        n += det.detect_and_describe(img, m).n if describe else len(det.detect(img, m, orient=False)[0])
    pyr = HessianPyramid(img, surf.octaves, surf.layers, threshold=3000.0)
    pyr.count(300.0, mask)                          # find_maxima (unfused), mask test
    kp = pyr.keypoints(50.0, upright=surf.upright or not describe)  # low: lazy layers whole
    if not describe:
        return n + len(kp)
    sub = kp.subset(np.arange(min(len(kp), 200)))
    n += len(describe_keypoints(img, sub, upright=surf.upright, extended=surf.extended,
                                  exact=surf.exact_descriptor, sum_image=pyr.sum))
    return n
