"""Keyframes: what is kept of one (points, descriptors, pose, tilt regression), how one is made,
and when the next one is due. Pure."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .estimators import Fit, apply
from .features import Features, shi_tomasi
from .klt import KltImages, KltTracker, min_eigenvalue, snap_to_corners, spread
from .tilt import TiltRegression

__all__ = ["KeyFrame", "make_keyframe", "keyframe_due", "SNAP_SCALE"]

# KLT on SURF keypoints: each point moves to the best-conditioned pixel within this many SURF
# scales s of it (a blob's rim is ~1 s from its centre; 2 s also reaches the structure around it)
SNAP_SCALE = 2.0
_DETECT_TRIES = 4


@dataclass
class KeyFrame:
    index: int                  # keyframe number (0 = first)
    t: float
    image: np.ndarray           # virtual nadir view (north-up, nominal scale)
    pts: np.ndarray             # (N, 2) float32 points tracked / matched (nominal px)
    des: np.ndarray | None      # descriptors of pts (SURF matching)
    binary: bool                # des are bit strings
    n_features: int             # keypoints detected
    threshold: float            # the detector threshold used
    pos: np.ndarray             # (2,) north, east of the camera (m)
    alt: float                  # its height above the ground (m)
    tilt: TiltRegression        # its residual tilt (rho_prior: as made) and the slope regression
    var_chain: float            # accumulated horizontal position variance, m^2
    klt: KltImages | None       # the KLT passes' keyframe images (KLT tracker)


def make_keyframe(index: int, image: np.ndarray, vmask: np.ndarray, t: float, pos, alt: float,
                  rho_prior, var_rho: float, var_chain: float, oc, detector,
                  klt: KltTracker | None, lap=None) -> tuple[KeyFrame | None, Features]:
    """A keyframe of the virtual nadir view ``image`` (no view homography) with validity mask
    ``vmask``, or None (and the features found) when fewer than ``oc.min_inliers`` points are
    found. The mask is eroded by the KLT window's half plus 2 px.

    KLT tracker: the detector's keypoints (adaptive SURF, ``oc.klt.points = "surf"``), each
    moved within its scale to the best-conditioned pixel for LK (:func:`.klt.snap_to_corners`),
    or Shi-Tomasi corners; up to ``klt.max_points`` of them, grid-spread, the best-conditioned
    first in each cell. SURF matching: the detector's keypoints with descriptors. ``lap``: a
    ``Stopwatch.lap`` (stages "detect", "describe")."""
    margin = oc.klt.window // 2 + 2
    mask = cv2.erode(vmask, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    if klt is not None and oc.klt.points == "shi-tomasi":
        feats = shi_tomasi(image, mask, oc.klt.max_points)
        if lap is not None:
            lap("detect")
    else:
        # an adaptive detection that ended below its band (its threshold still set for another
        # view: the first keyframe after a take-off at 2 m, blurred and magnified) detects
        # again from the threshold it adapted to, a few times (the keyframe's points are tracked
        # for many frames: too few of them lose the track)
        for _ in range(_DETECT_TRIES):
            feats = detector.detect_and_describe(image, mask, describe=klt is None, lap=lap)
            if not detector.short(feats):
                break
    if feats.n < oc.min_inliers:
        return None, feats
    if klt is not None:
        pts, rank = feats.pts, feats.response
        if feats.size is not None:
            # SURF scale s = 1.2 size / 9 (the blob's radius is ~s): search within it
            radius = np.maximum(1, np.rint(SNAP_SCALE * 1.2 * feats.size / 9.0)).astype(np.int64)
            pts, rank = snap_to_corners(min_eigenvalue(image, oc.klt.fine_window), pts, radius)
            # two blobs may snap to one pixel: keep it once
            _, first = np.unique(np.rint(pts).astype(np.int64) @ np.array([1, 1 << 20]),
                                 return_index=True)
            first = np.sort(first)
            pts, rank = pts[first], rank[first]
        sel = spread(pts, rank, mask, oc.klt.max_points)
        pts, des, kfi = np.ascontiguousarray(pts[sel], np.float32), None, klt.keyframe_images(image)
    else:
        pts, des, kfi = feats.pts, feats.descriptors, None
    reg = TiltRegression(rho_prior, var_rho, oc.tilt.relief)
    return KeyFrame(index, t, image, pts, des, feats.binary, feats.n, feats.threshold,
                    np.array(pos, float), float(alt), reg, float(var_chain), kfi), feats


def keyframe_due(kc, fit: Fit, n_inliers: int, n_points: int, since_kf: int, c: np.ndarray,
                 width: int, klt: bool) -> bool:
    """``kc``: the [odometry.keyframe] config. Policy 'overlap': a new keyframe when the view
    centre moved more than ``max_shift`` of the width, |log scale| > ``max_scale``, rotation >
    ``max_rot_deg``, inliers < ``min_inliers``, or (KLT) inliers < ``min_frac`` of the
    keyframe's ``n_points`` once the view moved more than ``frac_shift`` x ``max_shift``; never
    on a fixed step. 'fixed': every ``fixed_step``-th frame (``since_kf`` frames tracked on this
    keyframe)."""
    if kc.policy == "fixed":
        return since_kf >= kc.fixed_step
    shift = float(np.linalg.norm(apply(fit.M, c[None])[0] - c)) / width
    return (shift > kc.max_shift
            or abs(math.log(max(fit.scale, 1e-6))) > kc.max_scale
            or abs(fit.angle) > math.radians(kc.max_rot_deg)
            or n_inliers < kc.min_inliers
            or (klt and n_inliers < kc.min_frac * n_points
                and shift > kc.frac_shift * kc.max_shift))
