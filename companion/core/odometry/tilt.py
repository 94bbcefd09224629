"""Residual tilt from the images, weighed against the telemetry (the hover problem). Pure.

The plane homography keyframe -> frame, decomposed with the level-ground normal, has a tilt part
``rv_xy``: the residual rotation that the telemetry got wrong (0.25 deg at f = 500 moves edge
points by ~1 px relative to the centre). A climb over sloped ground mimics tilt (``(t_z/d)
slope`` enters the same projective terms), so per keyframe a small Bayesian regression
``rv_xy = rho_kf + eps (t_z/d)`` learns the slope term eps (prior sigma ``tilt_relief``) from all
frames of the keyframe. The image's relative tilt (slope removed) is then fused with the
telemetry's (which says: no residual tilt in the frame, the keyframe's tilt as assigned) by their
variances. Hovering -> image tilt (precise); fast flight -> telemetry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TiltRegression", "Tilt", "fuse_tilt", "telemetry_tilt"]


class TiltRegression:
    """Per keyframe: information ``Lam`` (2, 2) and vector ``b`` (2, 2) of the regression
    ``rv_xy = rho_kf + eps tau`` (rows: rho_kf, eps; columns: x, y), from the prior tilt
    ``rho_prior`` (2,) rad with variance ``var_rho`` and the slope prior sigma ``relief``."""

    def __init__(self, rho_prior: np.ndarray, var_rho: float, relief: float):
        self.rho_prior = np.array(rho_prior, float)
        Lam0 = np.diag([1.0 / var_rho, 1.0 / max(relief, 1e-4) ** 2])
        self.Lam = Lam0
        self.b = Lam0 @ np.stack([self.rho_prior, np.zeros(2)])

    def add(self, tau: float, rv_xy: np.ndarray, var_obs: float) -> tuple[np.ndarray, np.ndarray]:
        """One frame's observation; returns (P = Lam^-1, theta = P b) after it."""
        x = np.array([1.0, tau])
        # new arrays, not in place: a caller that rejects the frame afterwards puts the old
        # (Lam, b) back (VisualOdometry's tilt cross-check)
        self.Lam = self.Lam + np.outer(x, x) / var_obs
        self.b = self.b + np.outer(x, rv_xy) / var_obs
        P = np.linalg.inv(self.Lam)
        return P, P @ self.b


@dataclass
class Tilt:
    """The fused tilt of one frame (rad). rel: residual tilt keyframe -> frame; rho: the frame's
    own residual tilt (keyframe tilt as made, minus rel); var: its variance; rho_kf_best: the
    regression's estimate of the keyframe's tilt; frac: the share of the telemetry's tilt
    variance left (1 = telemetry only); disagree: |the image's relative tilt - the
    telemetry's| (rad; 0 without an image tilt): how far off the attitude the frame was
    rectified with is."""
    rel: np.ndarray
    rho: np.ndarray
    var: float
    rho_kf_best: np.ndarray
    frac: float
    disagree: float = 0.0


def telemetry_tilt(reg: TiltRegression, var_tel: float) -> Tilt:
    """No image tilt (switched off, or a similarity fit): the telemetry's."""
    rho_k = reg.rho_prior
    return Tilt(rho_k, rho_k - rho_k, var_tel, rho_k, 1.0)


def fuse_tilt(reg: TiltRegression, rv: np.ndarray, tt: np.ndarray, si: np.ndarray, rms: float,
              n_inl: int, c: np.ndarray, f: float, sigma_deg: float, relief: float) -> Tilt:
    """rv: (3,) rotation vector of the decomposition keyframe -> frame; tt: (3,) its translation
    over depth; si: (N, 2) the inliers in the keyframe view; rms, n_inl: the fit's residual and
    inlier count; c, f: principal point and focal length of the virtual view; sigma_deg: the
    telemetry's frame-to-frame tilt noise; relief: the image tilt's model error per unit of
    translation/depth."""
    var_tel = math.radians(sigma_deg) ** 2
    q = float(np.mean(((si - c) ** 2).sum(1))) / (f * f)
    var_fit = (2.0 * max(rms, 0.05) / f / (math.sqrt(n_inl) * max(q, 1e-3))) ** 2
    var_xy = (relief * float(np.linalg.norm(tt[:2]))) ** 2
    tau = float(tt[2])
    P, theta = reg.add(tau, rv[:2], var_tel + var_fit + var_xy)
    # rows of theta: 0 rho_kf (nuisance), 1 eps (x, y). Relative tilt keyframe -> frame: the
    # image's (slope term removed) against the telemetry's (the keyframe's tilt as assigned
    # when it was made, the frame's = 0)
    rel_img = rv[:2] - theta[1] * tau
    var_img = P[1, 1] * tau * tau + var_fit + var_xy
    g = var_tel / (var_tel + var_img)
    rho_k = reg.rho_prior
    rel = g * rel_img + (1.0 - g) * rho_k
    var = var_tel * var_img / (var_tel + var_img)
    return Tilt(rel, rho_k - rel, var, theta[0], var / var_tel,
                float(np.linalg.norm(rel_img - rho_k)))
