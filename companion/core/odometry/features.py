"""Keypoint detector/descriptor adapter for the odometry.

The odometry uses the project's own adaptive SURF (:mod:`companion.core.surf`) when it is importable.
Until then -- and as a documented option (``[odometry] detector = "orb"``) -- a thin adapter over
OpenCV's ORB with the same interface stands in: ``detect_and_describe(image, mask)`` returns a
:class:`Features` with ``pts`` (N, 2) float32 pixel coordinates, ``descriptors`` (N, D) and the
detector ``threshold`` used. Pure (no I/O, no clocks).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Features", "make_detector", "OrbDetector", "SurfAdapter"]


@dataclass
class Features:
    """Keypoints of one image. pts: (N, 2) float32 px; descriptors: (N, D) (float32 or uint8);
    response: (N,) detector response; threshold: the detector threshold used (NaN if none);
    binary: descriptors are bit strings (Hamming distance) rather than float vectors; size: (N,)
    the keypoints' diameter in px (SURF: the box-filter side, s = 1.2 size / 9), None if none."""
    pts: np.ndarray
    descriptors: np.ndarray | None
    response: np.ndarray
    threshold: float
    binary: bool
    size: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(len(self.pts))


def _empty(binary: bool, threshold: float = float("nan")) -> Features:
    """No keypoints; ``threshold``: the one that found none (the adaptive one keeps adapting)."""
    return Features(np.zeros((0, 2), np.float32), None, np.zeros(0, np.float32), threshold, binary)


class OrbDetector:
    """Fallback/alternative detector: cv2.ORB with ``n_features`` points (not SURF; says so)."""
    name = "orb"

    def __init__(self, n_features: int = 1000, fast_threshold: int = 20):
        self._orb = cv2.ORB_create(nfeatures=int(n_features), fastThreshold=int(fast_threshold))
        self.threshold = float(fast_threshold)

    def short(self, feats: Features) -> bool:
        """ORB's threshold does not adapt: detecting again finds the same."""
        return False

    def detect_and_describe(self, image: np.ndarray, mask: np.ndarray | None = None,
                            describe: bool = True, lap=None) -> Features:
        if describe:
            kps, des = self._orb.detectAndCompute(image, mask)
        else:
            kps, des = self._orb.detect(image, mask), None
        if lap is not None:
            lap("detect")
        if not kps:
            return _empty(True, self.threshold)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        resp = np.array([k.response for k in kps], np.float32)
        return Features(pts, des, resp, self.threshold, True)


class SurfAdapter:
    """The project's adaptive SURF (companion.core.surf.SurfDetector) behind the same interface."""
    name = "surf"

    def __init__(self, surf_cfg, adaptive_cfg):
        from companion.core.surf import SurfDetector  # noqa: WPS433 (import only when present)
        self._det = SurfDetector(surf_cfg, adaptive_cfg)
        self._surf = surf_cfg
        self._adaptive = adaptive_cfg

    def short(self, feats: Features) -> bool:
        """True when an adaptive detection ended below its band (``[adaptive] range_min``) with
        its threshold still above the floor: its in-frame passes ran out on a view unlike the
        last one (the first keyframe after a take-off, blurred and magnified), and detecting
        again, from the threshold it adapted to, finds more."""
        ad = self._adaptive
        return (ad.mode != "fixed" and feats.n < ad.range_min
                and not feats.threshold <= ad.h_min)

    def detect_and_describe(self, image: np.ndarray, mask: np.ndarray | None = None,
                            describe: bool = True, lap=None) -> Features:
        """``lap``: a ``Stopwatch.lap`` called with "detect" after the adaptive detection and
        "describe" after the descriptors."""
        kp, thr, _, pyr = self._det.detect_pyramid(image, mask, orient=describe)
        thr = float(thr)
        if lap is not None:
            lap("detect")
        des = None
        if describe:
            from companion.core.surf import describe as surf_describe
            sc = self._surf
            des = surf_describe(pyr.image, kp, upright=sc.upright, extended=sc.extended,
                                exact=sc.exact_descriptor, sum_image=pyr.sum)
            if lap is not None:
                lap("describe")
        pts = np.asarray(kp.pts, np.float32).reshape(-1, 2)
        if len(pts) == 0:
            return _empty(False, thr)
        resp = np.asarray(kp.response, np.float32)
        if des is not None:
            des = np.ascontiguousarray(des, np.float32)
        return Features(pts, des, resp, thr, False, np.asarray(kp.size, np.float32))


def surf_available() -> bool:
    try:
        from companion.core.surf import SurfDetector  # noqa: F401
        return True
    except Exception:
        return False


# A SURF keypoint's Hessian box filters (side = its size L = 7.5 s) reach L/2 = 3.75 s from it
HESSIAN_SUPPORT_S = 3.75


def make_detector(config):
    """The detector named by ``config.odometry.detector``: 'surf' (companion.core.surf; falls back to
    ORB, with ``.fallback = True``, while companion.core.surf is not importable) or 'orb'.

    For the KLT tracker the keypoints get no descriptor (nor orientation), so a keypoint near the
    edge of the valid view only needs its Hessian filters' support inside it (``[surf]
    mask_radius`` capped at :data:`HESSIAN_SUPPORT_S`): the descriptor's 14.2 s margin would leave
    a band of 17-50 px along the border without points, the very points that measure the tilt."""
    oc = config.odometry
    if oc.detector == "surf" and surf_available():
        try:
            sc = config.surf
            if oc.tracker == "klt" and sc.mask_radius > HESSIAN_SUPPORT_S:
                sc = dataclasses.replace(sc, mask_radius=HESSIAN_SUPPORT_S)
            det = SurfAdapter(sc, config.adaptive)
            det.fallback = False
            return det
        except Exception:  # noqa: BLE001 - companion.core.surf not usable yet: ORB stands in (said)
            pass
    det = OrbDetector(n_features=config.adaptive.range_max)
    det.fallback = oc.detector == "surf"
    return det


def shi_tomasi(image: np.ndarray, mask: np.ndarray | None, n: int, quality: float = 0.005,
               min_distance: float = 0.0) -> Features:
    """Up to ``n`` Shi-Tomasi corners (cv2.goodFeaturesToTrack), spread by a minimum distance of
    ``sqrt(area / n) / 2`` unless given; threshold = the quality level used."""
    h, w = image.shape[:2]
    md = min_distance or max(3.0, 0.5 * (h * w / max(n, 1)) ** 0.5)
    c = cv2.goodFeaturesToTrack(image, int(n), quality, md, mask=mask, blockSize=5)
    if c is None:
        return _empty(False, float(quality))
    pts = c.reshape(-1, 2).astype(np.float32)
    return Features(pts, None, np.arange(len(pts), 0, -1, dtype=np.float32), float(quality), False)
