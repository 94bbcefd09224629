"""Motion fit keyframe -> frame on the tracked/matched points: a robust similarity
(:mod:`.estimators`), then a least-squares plane homography re-gated on all matches, decomposed
with the level-ground normal. Pure."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .estimators import Fit, apply, estimate, fit_homography_ls
from .geometry2d import decompose_plane_homography, rotvec

__all__ = ["Motion", "fit_motion"]

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class Motion:
    """sim: the robust similarity (its inliers, residual); H: the map used for the metric step
    (the plane homography, or sim.M); inliers, n_inliers, rms: H's; si, di: H's inliers in the
    keyframe / current view; rv: (3,) rotation vector of the residual rotation keyframe -> frame
    (the yaw change from the image in rv[2]); tt: (3,) camera translation over depth; rv_h: the
    rotation vector of a plane homography dropped for an implausible tilt (None: none was),
    what the image says of an attitude that far off (VisualOdometry's tilt cross-check)."""
    sim: Fit
    H: np.ndarray
    inliers: np.ndarray
    n_inliers: int
    rms: float
    si: np.ndarray
    di: np.ndarray
    rv: np.ndarray
    tt: np.ndarray
    rv_h: np.ndarray | None = None

    @property
    def projective(self) -> bool:
        return self.H is not self.sim.M


def fit_motion(src: np.ndarray, dst: np.ndarray, prior: np.ndarray, oc, Kv: np.ndarray,
               Kv_inv: np.ndarray) -> tuple[Motion | None, Fit]:
    """src, dst: (N, 2) float64 keyframe / current-view points; prior: (3, 3) the predicted map;
    oc: the [odometry] config (estimator, inlier_px, min_inliers, tilt.from_image, tilt.sigma_deg).
    (the Motion or None, the robust similarity)."""
    fit = estimate(oc.estimator, src, dst, oc.inlier_px, prior, oc.min_inliers)
    if not fit.ok or fit.n_inliers < oc.min_inliers:
        return None, fit
    inl, n_inl, H, rms = fit.inliers, fit.n_inliers, fit.M, fit.residual_px
    if oc.tilt.from_image and n_inl >= 30:
        Hh = fit_homography_ls(src[inl], dst[inl])
        if Hh is not None:
            # re-gate all matches on the homography: a residual tilt of the telemetry moves the
            # edge points by pixels off the similarity, and those are the very points that
            # measure the tilt
            inl_h = inl
            cand = np.sqrt(((apply(Hh, src) - dst) ** 2).sum(1)) < oc.inlier_px
            if np.count_nonzero(cand) >= 30:
                H2 = fit_homography_ls(src[cand], dst[cand])
                if H2 is not None:
                    Hh, inl_h = H2, cand
            rh = np.sqrt(((apply(Hh, src[inl_h]) - dst[inl_h]) ** 2).sum(1))
            rms_h = float(np.sqrt(np.mean(rh ** 2)))
            n_h = int(np.count_nonzero(inl_h))
            if (n_h >= n_inl and rms_h <= rms * 1.5 + 1e-9) or rms_h <= rms * 1.05 + 1e-9:
                H, rms, inl, n_inl = Hh, rms_h, inl_h, n_h
    R_img, tt, _ = decompose_plane_homography(Kv_inv @ H @ Kv, _E3)  # level ground, keyframe view
    rv = rotvec(R_img)
    rv_h = None
    if H is not fit.M:
        # an implausible tilt (beyond 6 sigma of the telemetry) means a bad homography fit --
        # or an attitude that far off: kept as rv_h for the caller to judge
        if float(np.linalg.norm(rv[:2])) > 6.0 * math.radians(oc.tilt.sigma_deg) * 1.42:
            R_s, tt, _ = decompose_plane_homography(Kv_inv @ fit.M @ Kv, _E3)
            H, rms, inl, n_inl = fit.M, fit.residual_px, fit.inliers, fit.n_inliers
            rv_h, rv = rv, rotvec(R_s)
    return Motion(fit, H, inl, n_inl, rms, src[inl], dst[inl], rv, tt, rv_h), fit
