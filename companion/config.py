"""The one typed configuration object of companion.

Every tunable of the on-board package lives here, in a section dataclass, declared with
:func:`param`: its default, its unit and what it does stand beside it, and its allowed range is
checked by :meth:`Config.validate`. A TOML file (``companion.toml``) maps one table to one section::

    [surf]
    octaves = 4

    [adaptive]
    range_min = 700

Unknown tables or keys, wrong types, out-of-range values and impossible combinations raise
:class:`ConfigError` with the file, the key and what is allowed. ``companion check-config FILE``
prints the effective configuration (defaults filled in).

Pure: no I/O here except :func:`load_config`, which reads one file.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

__all__ = [
    "ConfigError",
    "param",
    "subsection",
    "RENAMED",
    "REMOVED",
    "CameraConfig",
    "RectifyConfig",
    "AttitudeConfig",
    "SurfConfig",
    "AdaptiveConfig",
    "OdometryConfig",
    "KeyframeConfig",
    "KltConfig",
    "MatchConfig",
    "TiltConfig",
    "AltitudeFilterConfig",
    "LowAltitudeConfig",
    "ReliefConfig",
    "CovarianceConfig",
    "MavlinkConfig",
    "FramesConfig",
    "OutputConfig",
    "LogConfig",
    "TelemetryConfig",
    "MapConfig",
    "Config",
    "load_config",
]


class ConfigError(ValueError):
    """A configuration value is wrong. The message names the source, the key and what is allowed."""


def param(default: Any, doc: str, unit: str = "", *, min: float | None = None,
          max: float | None = None, choices: tuple | None = None,
          min_open: bool = False, max_open: bool = False):
    """Declare one tunable: default, documentation, unit and allowed range.

    ``min``/``max`` are inclusive unless ``min_open``/``max_open``. ``choices`` lists the allowed
    values of a string or enumerated field. Lists/tuples are stored as tuples (immutable).
    """
    meta = dict(doc=doc, unit=unit, min=min, max=max, choices=choices,
                min_open=min_open, max_open=max_open)
    if isinstance(default, list):
        default = tuple(default)
    return field(default=default, metadata=meta)


def subsection(cls, doc: str):
    """Declare a nested section: a TOML sub-table ``[parent.name]`` holding the dataclass ``cls``
    (whose fields are declared with :func:`param`, and which may nest further)."""
    return field(default_factory=cls, metadata=dict(doc=doc, section=cls))


def _is_section(f) -> bool:
    return f.metadata.get("section") is not None


# Keys that were renamed or removed: (section path, old key) -> the new place ("section.sub key")
# or, for a removed key, a sentence saying why and what to do. A config that still uses one gets a
# ConfigError that says so instead of "unknown key".
RENAMED: dict[tuple[str, str], str] = {}
REMOVED: dict[tuple[str, str], str] = {}


# --------------------------------------------------------------------------------------------
# Sections. Each field: default, unit and meaning beside it.
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraConfig:
    """Intrinsics and mount of the downward camera (see :class:`companion.core.geometry.Camera`)."""
    width: int = param(640, "image width", "px", min=16, max=8192)
    height: int = param(480, "image height", "px", min=16, max=8192)
    fx: float = param(500.0, "focal length along x", "px", min=0.0, min_open=True)
    fy: float = param(500.0, "focal length along y", "px", min=0.0, min_open=True)
    cx: float = param(319.5, "principal point x (pixel centres at integer coordinates)", "px")
    cy: float = param(239.5, "principal point y", "px")
    dist: tuple = param((0.0, 0.0, 0.0, 0.0, 0.0),
                        "OpenCV distortion coefficients k1, k2, p1, p2, k3", "")
    mount: tuple = param((0.0, 0.0, 0.0),
                         "camera rotation relative to the default nadir mount (image top toward "
                         "the nose), roll/pitch/yaw", "deg")


@dataclass(frozen=True)
class RectifyConfig:
    """Perspective correction to a virtual nadir camera."""
    method: str = param("exact", "homography: 'exact' rotation homography or the paper's eqs. 3-5",
                        choices=("exact", "paper"))
    derotate_yaw: bool = param(False, "also de-rotate by yaw so the virtual image is north-up")
    canvas_scale: float = param(1.0, "virtual camera focal length as a fraction of the real one "
                                "(< 1 keeps more of a tilted view on the canvas)", "",
                                min=0.1, max=4.0)
    cache_tol_deg: float = param(0.01, "reuse the cached remap while attitude changes less "
                                 "than this", "deg", min=0.0)
    mask_erode_px: int = param(1, "erode the validity mask by this much so interpolated border "
                               "pixels do not count as valid", "px", min=0, max=16)
    map_step: int = param(4, "with lens distortion: evaluate the remap exactly every map_step px and "
                          "interpolate between (1 = every pixel; 4 = within ~0.01 px)", "px",
                          choices=(1, 2, 4, 8, 16))


@dataclass(frozen=True)
class AttitudeConfig:
    """Timestamped attitude buffer, interpolated to each frame's capture time."""
    capacity: int = param(512, "attitude samples kept", "samples", min=2)
    tolerance_s: float = param(0.1, "how far outside the buffered span a frame may be before it "
                               "gets a 'no attitude' error instead of a value", "s", min=0.0)
    wait_s: float = param(0.05, "a frame newer than the newest attitude sample (beyond "
                          "tolerance_s) waits up to this long for it: the ATTITUDE datagram sent "
                          "before the frame may still be unread when the frame arrives", "s",
                          min=0.0, max=1.0)
    source: str = param("ATTITUDE", "attitude used to rectify: the autopilot's ATTITUDE, AHRS2, "
                        "or the companion's own filter on SCALED_IMU", choices=("ATTITUDE", "AHRS2", "IMU"))
    sigma_deg: float = param(1.5, "1-sigma attitude error assumed in the position covariance "
                             "(altitude x sigma)", "deg", min=0.0)
    max_rate_dps: float = param(500.0, "a sample whose roll/pitch differs from the last one "
                                "taken by more than this rate is a glitch (a 20 deg jump in one "
                                "20 ms sample is 1000 deg/s) and dropped, until the new values "
                                "have lasted step_confirm_s (then taken: a real step); 0 = off",
                                "deg/s", min=0.0)
    step_confirm_s: float = param(2.0, "how long a jumped attitude must last to be taken (a "
                                  "real step: an estimator reset); the frames meanwhile get no "
                                  "attitude (no position)", "s", min=0.0)


@dataclass(frozen=True)
class SurfConfig:
    """SURF detector/descriptor (Bay et al. 2008 as OpenCV's xfeatures2d implements it)."""
    octaves: int = param(4, "number of octaves (nOctaves)", "", min=1, max=8)
    layers: int = param(3, "layers per octave (nOctaveLayers)", "", min=1, max=8)
    extended: bool = param(False, "128-d descriptor instead of 64-d")
    upright: bool = param(False, "U-SURF: skip orientation (angle 270 as OpenCV sets it)")
    exact_descriptor: bool = param(False, "describe with OpenCV's exact resampling (slower, cost "
                                   "grows with scale) instead of the fast constant-cost patch")
    mask_radius: float = param(14.2, "with a validity mask, drop keypoints whose descriptor region "
                               "(this radius x SURF scale s = 1.2 size/9; 14.2 = corner of the "
                               "20s x 20s region) reaches an invalid pixel; 0 = OpenCV's test only",
                               "s", min=0.0)


@dataclass(frozen=True)
class AdaptiveConfig:
    """The paper's adaptive Hessian threshold (eq. 2)."""
    mode: str = param("in-frame", "'fixed', 'per-frame' (paper: one detection, adapts over "
                      "frames), 'in-frame' (re-threshold cached responses until N in band), "
                      "'one-pass' (threshold from the response distribution)",
                      choices=("fixed", "per-frame", "in-frame", "one-pass"))
    initial: float = param(400.0, "starting Hessian threshold (OpenCV hessianThreshold units)", "",
                           min=0.0)
    range_min: int = param(700, "lower end of the wanted keypoint count band", "keypoints", min=0)
    range_max: int = param(1300, "upper end of the wanted keypoint count band", "keypoints", min=1)
    h_min: float = param(0.1, "threshold floor (OpenCV hessianThreshold units; the paper's 0.1 read "
                         "in these units, see docs/surf.md)", "", min=0.0)
    k: float = param(0.8, "adaptation factor", "", min=0.0, max=1.0, min_open=True, max_open=True)
    max_iterations: int = param(8, "in-frame mode: re-threshold passes at most", "", min=1)
    grid: tuple = param((0, 0), "even spatial spread: grid buckets (cols, rows); (0, 0) = off", "")
    grid_relax: float = param(0.5, "grid spread: candidates are taken down to grid_relax x h "
                              "before the per-bucket selection", "", min=0.0, max=1.0, min_open=True)

    def check(self) -> list[str]:
        errors = []
        if self.range_min > self.range_max:
            errors.append(f"range_min ({self.range_min}) must not exceed range_max ({self.range_max})")
        g = tuple(self.grid)
        if (len(g) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in g)
                or (g[0] == 0) != (g[1] == 0)):
            errors.append(f"grid ({self.grid!r}) must be (cols, rows): two integers >= 0, both 0 (off) "
                          "or both > 0")
        return errors


@dataclass(frozen=True)
class KeyframeConfig:
    """When a new keyframe is made (companion.core.odometry.keyframe)."""
    policy: str = param("overlap", "'overlap' (new keyframe when overlap or inliers fall) or "
                        "'fixed' step (the paper's frame-to-frame baseline with fixed_step 1)",
                        choices=("overlap", "fixed"))
    fixed_step: int = param(1, "fixed-step policy: frames between keyframes", "frames", min=1)
    max_shift: float = param(0.2, "new keyframe when the view moved more than this fraction of "
                             "the image width", "", min=0.0, max=1.0)
    max_scale: float = param(0.45, "new keyframe when |log altitude ratio| exceeds this", "",
                             min=0.0)
    max_rot_deg: float = param(30.0, "new keyframe after this much yaw change", "deg", min=0.0)
    min_inliers: int = param(40, "new keyframe when inliers fall below this", "", min=3)
    min_frac: float = param(0.5, "KLT: new keyframe when the inliers fall below this fraction "
                            "of the keyframe's points and the view moved over frac_shift x "
                            "max_shift", "", min=0.0, max=1.0)
    frac_shift: float = param(0.2, "KLT: the min_frac rule applies once the view moved over "
                              "this share of max_shift (0 = always)", "", min=0.0, max=1.0)


@dataclass(frozen=True)
class KltConfig:
    """The KLT tracker (companion.core.odometry.klt)."""
    points: str = param("surf", "keyframe points: the keyframe's adaptive 'surf' keypoints (the "
                        "paper's detector; each moved within its scale to the pixel best "
                        "conditioned for LK) or 'shi-tomasi' corners", choices=("surf", "shi-tomasi"))
    max_points: int = param(300, "keyframe points tracked at most (spread on a grid)", "", min=8)
    window: int = param(15, "window side of the full-pyramid passes (images must be larger)",
                        "px", min=5, max=63)
    levels: int = param(3, "pyramid levels above the base of the full-pyramid passes", "",
                        min=0, max=6)
    fb_px: float = param(0.5, "forward-backward error limit of the fine pass", "px", min=0.0,
                         min_open=True)
    coarse_points: int = param(32, "this many keyframe points are first tracked with the full "
                               "pyramid to refine the predicted motion", "", min=8)
    coarse_fb_px: float = param(0.5, "forward-backward error limit of the full-pyramid passes "
                                "(coarse pass, retry), which only refine the prediction", "px",
                                min=0.0, min_open=True)
    fine_levels: int = param(0, "pyramid levels of the fine pass (all points, from the refined "
                             "prediction): few levels keep coarse-level windows off the moving "
                             "black border of the rectified view", "", min=0, max=6)
    fine_window: int = param(9, "window side of the fine pass", "px", min=5, max=63)
    lk: str = param("cv2", "LK of the fine pass: 'numba' (the same LK as OpenCV's, in float32, "
                    "derivatives only in the windows, the keyframe's templates kept per "
                    "keyframe: companion.core.odometry.lk) or 'cv2' (cv2.calcOpticalFlowPyrLK, "
                    "which the coarse pass, the retry and the all-points fallback always use; "
                    "the default until 'numba' is judged on the SITL flights: docs/results.md, "
                    "issue 17, session 8)",
                    choices=("numba", "cv2"))
    highpass_px: int = param(9, "the fine pass tracks on 128 + 2 (image - box mean of this "
                             "side), insensitive to exposure steps/drift", "px", min=3)
    coarse_highpass_px: int = param(31, "the full-pyramid passes track on 128 + 2 (image - box "
                                    "mean of this side)", "px", min=3)
    retry_frac: float = param(0.25, "when the fine pass tracks fewer than this fraction of the "
                              "keyframe's points, all points are tracked again with the full "
                              "pyramid from the motion prediction", "", min=0.0, max=1.0)


@dataclass(frozen=True)
class MatchConfig:
    """Descriptor matching keyframe -> frame (the SURF tracker)."""
    ratio: float = param(0.8, "Lowe ratio test", "", min=0.0, max=1.0, min_open=True)
    guided_radius_px: float = param(0.0, "match only within this radius of the predicted "
                                    "position; 0 = unguided", "px", min=0.0)


@dataclass(frozen=True)
class TiltConfig:
    """The residual tilt from the images (companion.core.odometry.tilt)."""
    from_image: bool = param(True, "measure the residual tilt keyframe -> frame from the images "
                             "(plane homography) and weigh it against the telemetry")
    sigma_deg: float = param(0.25, "1-sigma noise of the attitude telemetry frame to frame, "
                             "weighs telemetry against the image tilt", "deg", min=0.0,
                             min_open=True)
    relief: float = param(0.05, "model error of the image tilt per unit of translation/altitude "
                          "(relief, slopes)", "rad", min=0.0)
    gain: float = param(0.05, "per keyframe, pull of the chained tilt estimate toward the "
                        "telemetry", "", min=0.0, max=1.0)
    max_disagree_deg: float = param(5.0, "a frame whose image tilt (keyframe -> frame) differs "
                                    "from the telemetry's by more than this gets no position "
                                    "(status no_attitude, the keyframe kept): an attitude that "
                                    "far off de-tilts the view wrongly (issue 13: a 20 deg jump "
                                    "sent positions outside 3 sigma); 0 = off", "deg", min=0.0)


@dataclass(frozen=True)
class AltitudeFilterConfig:
    """The rangefinder reading gated against and fused with the altitude the
    images predict (companion.core.odometry.altitude)."""
    gate: float = param(0.15, "reject a range reading further than this fraction from the "
                        "image-predicted altitude (rangefinder glitch)", "", min=0.0,
                        min_open=True)
    gate_sigma: float = param(5.0, "also reject a range reading further than this many "
                              "innovation sigmas from the prediction (0 = only gate)", "",
                              min=0.0)
    max_rejects: int = param(8, "accept the rangefinder again after this many rejections in a "
                             "row (a real step of the ground)", "samples", min=1)
    noise_m: float = param(0.05, "rangefinder 1-sigma noise, constant part", "m", min=0.0)
    noise_frac: float = param(0.01, "rangefinder 1-sigma noise, proportional part", "", min=0.0)
    relief: float = param(0.3, "process noise: 1-sigma change of the height above ground per "
                          "metre of horizontal motion that the plane model does not predict "
                          "(relief, slopes)", "", min=0.0)
    scale_noise: float = param(0.002, "process noise per frame: 1-sigma relative error of the "
                               "image depth ratio", "", min=0.0)
    drift_tau_s: float = param(10.0, "the rangefinder cross-checked against the image scale: "
                               "the innovations (reading - image prediction) summed with this "
                               "forgetting time; the square of the sum is added to the height's "
                               "sent variance (a stuck or slowly biased rangefinder adds up, "
                               "noise does not); 0 = off", "s", min=0.0)


@dataclass(frozen=True)
class LowAltitudeConfig:
    """No tracking near the ground (companion.core.odometry.low_altitude)."""
    min_m: float = param(2.0, "below this height above ground (rangefinder) the image is too "
                         "magnified and blurred to track (and the climb changes its scale too "
                         "fast): no tracking, the last good pose (the origin before the first) "
                         "is held with its altitude from the rangefinder, and tracking restarts "
                         "above it at that pose without a jump; 0 = off", "m", min=0.0)
    hold_sigma_m: float = param(2.0, "1-sigma horizontal uncertainty added to a held pose (the "
                                "vehicle's unobserved motion during the take-off climb, ~1 m at "
                                "30 fps in the SITL: a tight hold made the EKF ignore it)", "m",
                                min=0.0)


@dataclass(frozen=True)
class ReliefConfig:
    """The relief parallax at the nadir (companion.core.odometry.metric)."""
    parallax_radius_px: float = param(40.0, "the position uses where the ground under the camera "
                                      "really is in the keyframe: the plane homography's estimate "
                                      "+ the mean parallax of the inliers within about this "
                                      "radius of the nadir (Gaussian sigma); 0 = the plane's "
                                      "estimate only", "px", min=0.0)
    parallax_min_points: int = param(8, "fewer inliers near the nadir than this = no correction",
                                     "", min=1)


@dataclass(frozen=True)
class CovarianceConfig:
    """Floors of the position covariance (companion.core.odometry.covariance)."""
    sigma_px: float = param(0.5, "floor of the image-fit 1-sigma", "px", min=0.0)
    sigma_yaw_deg: float = param(0.5, "1-sigma yaw error of a keyframe", "deg", min=0.0)


@dataclass(frozen=True)
class OdometryConfig:
    """Keyframe visual odometry (companion.core.odometry); one sub-table per stage."""
    tracker: str = param("klt", "how each frame finds its keyframe's adaptive SURF keypoints: "
                         "'klt' (Lucas-Kanade from the keyframe image) or 'surf' (SURF detected, "
                         "described and matched on every frame: ~4x the time)",
                         choices=("surf", "klt"))
    detector: str = param("surf", "keypoints on keyframes: 'surf' (companion.core.surf; ORB stands in "
                          "while it is not importable) or 'orb'", choices=("surf", "orb"))
    estimator: str = param("clustered", "robust 2-D fit: 'clustered' RANSAC, 'ransac' "
                           "(cv2.estimateAffinePartial2D), 'magsac' (USAC_MAGSAC)",
                           choices=("clustered", "ransac", "magsac"))
    inlier_px: float = param(3.0, "inlier threshold on the rectified image", "px", min=0.0,
                             min_open=True)
    min_inliers: int = param(25, "fewer inliers than this is a lost frame", "", min=3)
    velocity_smoothing: float = param(0.5, "weight of the previous image velocity in the "
                                      "motion prediction (exponential smoothing)", "", min=0.0,
                                      max=0.95)
    blank_std: float = param(3.0, "a frame whose grey-level standard deviation is below this is "
                             "blank", "grey levels", min=0.0)
    min_view_ncc: float = param(0.5, "the motion fitted keyframe -> frame must explain the image: "
                                "the frame warped back into the keyframe by it, both at 1/4 "
                                "resolution, correlate (NCC over the common view) at least this "
                                "much, else the frame is lost (true fits: 0.94-0.99 on the "
                                "synthetic flights; a frame of noise, LK staying at its guesses: "
                                "0.0); 0 = off", "", min=0.0, max=1.0)
    frozen_mad: float = param(0.5, "a frame whose 1/4-subsampled grey levels differ from the "
                              "previous frame's by at most this on average is the same image "
                              "again (a camera or driver repeating its buffer: status frozen, no "
                              "position); a real sensor's noise alone moves every pixel by about "
                              "a grey level or more", "grey levels", min=0.0)
    gap_accel_mps2: float = param(2.5, "re-initialising after frames without a position (lost, "
                                  "frozen, a stall) for T s: the pose is the last one dead-reckoned "
                                  "with the last velocity, its horizontal sigma grown by "
                                  "(0.5 m/s + 0.2 |v|) T + a T^2 / 2 with this a (ArduCopter's "
                                  "WPNAV_ACCEL default)", "m/s^2", min=0.0)
    gap_speed_mps: float = param(5.0, "the speed the vehicle may have flown in such a gap when "
                                 "the VO had no velocity yet (a resumed pose, a loss right after "
                                 "the first keyframe): this x T in place of (0.5 m/s + 0.2 |v|) T, "
                                 "the gap_accel_mps2 term added as well", "m/s", min=0.0)
    timings: bool = param(True, "measure per-stage times (the only clock use of the core)")
    heading: str = param("telemetry", "the heading the views are de-rotated with and the VO's "
                         "steps are turned by: 'telemetry' (the autopilot's yaw at every frame) "
                         "or 'own' (the autopilot's yaw at the first keyframe, then the rotation "
                         "the images measure from keyframe to keyframe, added to the telemetry's: "
                         "a compass whose error changes in flight no longer turns the track; "
                         "send it as the yaw an autopilot fuses, PX4 EKF2_EV_CTRL yaw bit, "
                         "docs/setup-px4.md)", choices=("telemetry", "own"))
    keyframe: KeyframeConfig = subsection(KeyframeConfig, "keyframe policy")
    klt: KltConfig = subsection(KltConfig, "KLT tracker")
    match: MatchConfig = subsection(MatchConfig, "descriptor matching (SURF tracker)")
    tilt: TiltConfig = subsection(TiltConfig, "residual tilt from the images")
    altitude: AltitudeFilterConfig = subsection(AltitudeFilterConfig, "altitude filter")
    low_altitude: LowAltitudeConfig = subsection(LowAltitudeConfig, "low-altitude hold")
    relief: ReliefConfig = subsection(ReliefConfig, "relief parallax at the nadir")
    covariance: CovarianceConfig = subsection(CovarianceConfig, "position covariance floors")


# [odometry] keys that moved into its sub-tables (issue 12)
RENAMED.update({("odometry", f"keyframe_{k}"): f"odometry.keyframe {k}" for k in (
    "max_shift", "max_scale", "max_rot_deg", "min_inliers")})
RENAMED.update({("odometry", "keyframe_policy"): "odometry.keyframe policy",
                ("odometry", "fixed_step"): "odometry.keyframe fixed_step",
                ("odometry", "klt_keyframe_min_frac"): "odometry.keyframe min_frac",
                ("odometry", "klt_keyframe_frac_shift"): "odometry.keyframe frac_shift",
                ("odometry", "klt_highpass"): "odometry.klt highpass_px",
                ("odometry", "klt_coarse_highpass"): "odometry.klt coarse_highpass_px",
                ("odometry", "ratio"): "odometry.match ratio",
                ("odometry", "guided_radius_px"): "odometry.match guided_radius_px",
                ("odometry", "tilt_from_image"): "odometry.tilt from_image",
                ("odometry", "min_altitude_m"): "odometry.low_altitude min_m",
                ("odometry", "hold_sigma_m"): "odometry.low_altitude hold_sigma_m",
                ("odometry", "sigma_px"): "odometry.covariance sigma_px",
                ("odometry", "sigma_yaw_deg"): "odometry.covariance sigma_yaw_deg"})
RENAMED.update({("odometry", f"klt_{k}"): f"odometry.klt {k}" for k in (
    "points", "max_points", "window", "levels", "fb_px", "coarse_points", "coarse_fb_px",
    "fine_levels", "fine_window", "retry_frac")})
RENAMED.update({("odometry", f"tilt_{k}"): f"odometry.tilt {k}" for k in (
    "sigma_deg", "relief", "gain")})
RENAMED.update({("odometry", f"alt_{k}"): f"odometry.altitude {k}" for k in (
    "gate", "gate_sigma", "max_rejects", "noise_m", "noise_frac", "relief", "scale_noise")})
RENAMED.update({("odometry", f"parallax_{k}"): f"odometry.relief parallax_{k}" for k in (
    "radius_px", "min_points")})
# experiment switches whose results are written up in docs/results.md (issue 12)
REMOVED.update({("odometry", k): why for k, why in {
    "klt_impl": "KLT is cv2.calcOpticalFlowPyrLK (the own LK drifted more on tilt30, "
                "docs/results.md); delete the key",
    "klt_coarse_half": "the coarse KLT pass always runs on the halved images; delete the key",
    "depth_ratio": "the depth ratio is always the Euclidean one; delete the key",
    "yaw_fusion": "a keyframe's yaw is the telemetry's; delete the key",
    "yaw_leak": "a keyframe's yaw is the telemetry's; delete the key",
    "yaw_gain": "a keyframe's yaw is the telemetry's (as yaw_gain = 1); delete the key",
    "yaw_from_similarity": "the yaw change is the plane homography's; delete the key",
    "alt_filter": "the range readings are always Kalman-filtered; delete the key",
    "alt_prior_weight": "it had no effect; delete the key",
    "scale_prediction": "the zoom is predicted from the image's scale rate ('image'); delete "
                        "the key",
    "range_scale_max": "fixed at 1.3; delete the key",
    "model": "the motion is a similarity refined to a plane homography with [odometry.tilt] "
             "from_image; delete the key",
    "homography_regate": "the homography is re-gated once; delete the key",
}.items()})


@dataclass(frozen=True)
class MavlinkConfig:
    """MAVLink link to the autopilot."""
    url: str = param("udpin:127.0.0.1:14550", "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
                     "or serial:DEVICE:BAUD")
    autopilot: str = param("ardupilot", "timestamp and parameter conventions",
                           choices=("ardupilot", "px4"))
    target_system: int = param(0, "autopilot system id; 0 = the first autopilot heard", "", min=0, max=255)
    system_id: int = param(0, "our system id; 0 = the autopilot's", "", min=0, max=255)
    component_id: int = param(197, "our component id (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)", "",
                              min=1, max=255)
    attitude_hz: float = param(50.0, "requested ATTITUDE rate", "Hz", min=1.0)
    signing_key: str = param("", "MAVLink 2 signing key file (32 bytes or hex); empty = off")
    altitude_source: str = param("DISTANCE_SENSOR", "altitude above ground used for scale",
                                 choices=("DISTANCE_SENSOR", "GLOBAL_POSITION_INT", "ALTITUDE",
                                          "LOCAL_POSITION_NED"))
    origin: tuple = param((), "EKF origin (lat deg, lon deg, alt m) sent as SET_GPS_GLOBAL_ORIGIN "
                          "until the autopilot reports a position; empty = do not send", "")
    heartbeat_hz: float = param(1.0, "our HEARTBEAT rate", "Hz", min=0.2, max=10.0)
    timeout_s: float = param(3.0, "no HEARTBEAT from the autopilot for this long = link lost "
                             "(streams are re-requested when it comes back)", "s", min=0.5)
    reconnect_min_s: float = param(0.5, "first retry delay after a tcp/serial link drops", "s",
                                   min=0.05)
    reconnect_max_s: float = param(5.0, "retry delay cap (doubles from reconnect_min_s)", "s", min=0.05)
    timesync_hz: float = param(4.0, "TIMESYNC request rate (10x this for the first 2 s)", "Hz",
                               min=0.0, max=50.0)
    timesync_window: int = param(64, "TIMESYNC/arrival samples kept by the clock filter", "samples",
                                 min=4, max=4096)
    timesync_tc1: str = param("auto", "what the autopilot's TIMESYNC tc1 means: 'handled' (its "
                              "time when it handled the request: PX4), 'first-byte' (the "
                              "estimated arrival of the request's first byte, back-dated by its "
                              "transfer time at the port's baud: ArduPilot), 'auto' (first-byte "
                              "for an ArduPilot HEARTBEAT, else handled)",
                              choices=("auto", "handled", "first-byte"))
    link_baud: int = param(0, "baud rate of the autopilot's serial port, for ArduPilot's "
                           "back-dated tc1: 0 = the serial URL's baud; for a network link to a "
                           "serial port (ArduPilot SITL's tcp ports: its SERIALn_BAUD, a serial "
                           "bridge) give it, else the back-dating is estimated from the message "
                           "arrival times (within ~1 ms)", "baud", min=0)
    clock_max_rate_error: float = param(0.02, "largest rate difference between the autopilot's "
                                        "clock and ours that the clock filter believes (crystals: "
                                        "1e-4; simulators: ~1e-2); beyond it the clock fit is "
                                        "reported as 'rate' and not trusted", "", min=1e-5,
                                        max=0.2)
    clock_tolerance_ms: float = param(3.0, "how far the clock line may miss the TIMESYNC/arrival "
                                      "samples before the fit is a misfit (the older half of the "
                                      "window is then dropped until the rest fits)", "ms",
                                      min=0.1)
    clock_max_error_ms: float = param(20.0, "frames stamped on our clock are not de-tilted with "
                                      "the autopilot's attitude when the clock mapping is less "
                                      "certain than this (status no_attitude); below it the "
                                      "mapping error enters the covariance sent (altitude x tilt "
                                      "rate x error, speed x error)", "ms", min=0.1)
    stream_check_s: float = param(5.0, "re-send SET_MESSAGE_INTERVAL this often while a wanted "
                                  "stream is missing or slow", "s", min=0.5)
    distance_sensor_hz: float = param(20.0, "requested DISTANCE_SENSOR rate", "Hz", min=0.0)
    altitude_hz: float = param(20.0, "requested rate of the altitude message when it is not "
                               "DISTANCE_SENSOR", "Hz", min=0.0)
    imu_hz: float = param(100.0, "requested SCALED_IMU rate ([attitude] source = 'IMU')", "Hz", min=1.0)
    altitude_min_m: float = param(0.3, "altitudes below this are implausible (no estimate)", "m",
                                  min=0.0)
    altitude_max_m: float = param(500.0, "altitudes above this are implausible", "m", min=0.0,
                                  min_open=True)
    altitude_timeout_s: float = param(0.5, "an altitude older than this is missing", "s",
                                      min=0.0, min_open=True)
    altitude_max_rate_mps: float = param(30.0, "altitude changes faster than this are glitches",
                                         "m/s", min=0.0, min_open=True)
    range_tilt_correction: bool = param(True, "DISTANCE_SENSOR: use range x cos(roll) cos(pitch) "
                                        "(the frame's attitude; flat ground) as the height instead "
                                        "of the slant range itself (DISTANCE_SENSOR is measured "
                                        "along the sensor axis) -- needed on a fixed-wing, whose "
                                        "30 deg banks make the slant range 15 % long; false for a "
                                        "rangefinder that reports a height already")
    imu_kp: float = param(0.5, "own IMU filter: Mahony proportional gain on the accelerometer", "1/s",
                          min=0.0)
    imu_ki: float = param(0.02, "own IMU filter: Mahony integral gain (gyro bias)", "1/s^2", min=0.0)
    origin_interval_s: float = param(1.0, "SET_GPS_GLOBAL_ORIGIN re-send interval", "s", min=0.1)
    ahrs2_time: str = param("auto", "time given to AHRS2 (it has no timestamp): 'arrival' (mapped "
                            "into autopilot time by TIMESYNC), 'attitude' (the time_boot_ms of the "
                            "ATTITUDE received just before it: a SITL that sends both at one "
                            "instant), 'auto' (attitude with --lockstep, else arrival)",
                            choices=("auto", "arrival", "attitude"))

    def check(self) -> list[str]:
        errs = []
        if self.reconnect_min_s > self.reconnect_max_s:
            errs.append(f"reconnect_min_s ({self.reconnect_min_s}) must not exceed "
                        f"reconnect_max_s ({self.reconnect_max_s})")
        if self.altitude_min_m >= self.altitude_max_m:
            errs.append(f"altitude_min_m ({self.altitude_min_m}) must be below altitude_max_m "
                        f"({self.altitude_max_m})")
        if self.origin and (len(self.origin) != 3 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.origin)):
            errs.append(f"origin = {list(self.origin)!r} must be [lat_deg, lon_deg, alt_m] or []")
        elif self.origin and not (-90 <= self.origin[0] <= 90 and -180 <= self.origin[1] <= 180):
            errs.append(f"origin = {list(self.origin)!r}: latitude must be in [-90, 90] and "
                        f"longitude in [-180, 180]")
        scheme, _, rest = self.url.partition(":")
        where, _, port = rest.rpartition(":")
        if scheme not in ("udpin", "udpout", "udp", "tcp", "serial"):
            errs.append(f"url = {self.url!r}: scheme must be udpin, udpout, tcp or serial "
                        f"(e.g. 'udpin:127.0.0.1:14550', 'serial:/dev/serial0:921600')")
        elif not where or not port.isdigit():
            errs.append(f"url = {self.url!r}: expected {scheme}:" +
                        ("DEVICE:BAUD, e.g. 'serial:/dev/serial0:921600'" if scheme == "serial"
                         else "HOST:PORT, e.g. 'udpin:127.0.0.1:14550'"))
        return errs


@dataclass(frozen=True)
class FramesConfig:
    """Where frames come from."""
    source: str = param("", "camera device (/dev/video0 or an index), video file, flight/image "
                        "folder, 'zenoh:KEY', or 'picamera2'; empty = none configured")
    fps: float = param(30.0, "requested camera frame rate", "Hz", min=1.0)
    realtime: bool = param(False, "pace a folder or video by its timestamps")
    zenoh_listen: tuple = param(("tcp/127.0.0.1:0",), "Zenoh listen endpoints of the frame "
                                "subscriber (never empty; port 0 = any free port)")
    zenoh_connect: tuple = param((), "Zenoh endpoints to connect to for 'zenoh:KEY' frames, e.g. "
                                 "['tcp/127.0.0.1:7447'] (the SITL's frame publisher)")
    timeout_s: float = param(1.0, "no frame for this long = camera stalled (reported, reopened)",
                             "s", min=0.05)
    exposure: float = param(-1.0, "V4L2 exposure (cv2.CAP_PROP_EXPOSURE units); -1 = automatic", "")
    latency_s: float = param(0.0, "fixed delay from mid-exposure to when the frame is read "
                             "(subtracted from the capture time; measure it, see docs)", "s",
                             min=0.0, max=1.0)
    reopen_s: float = param(2.0, "retry delay when a camera fails to open or stalls", "s", min=0.1)


@dataclass(frozen=True)
class OutputConfig:
    """What is sent to the autopilot and when (the output policy, companion.core.output)."""
    rate_hz: float = param(30.0, "minimum VISION_POSITION_ESTIMATE rate (kept while hovering)", "Hz",
                           min=1.0)
    speed: bool = param(False, "also send VISION_SPEED_ESTIMATE")
    odometry: bool = param(False, "also send ODOMETRY (331)")
    when_lost: str = param("silent", "when VO is lost: 'silent' (send nothing) or 'inflate' "
                           "(send with a covariance that says so)", choices=("silent", "inflate"))
    lost_sigma_m: float = param(100.0, "'inflate': 1-sigma sent with the last good position "
                                "while lost", "m", min=1.0)
    min_sigma_m: float = param(0.05, "floor of the position 1-sigma sent (a VO covariance below it "
                               "is raised to it)", "m", min=0.0)
    fallback_sigma_m: float = param(2.0, "position 1-sigma used when the VO covariance is missing "
                                    "or not finite (plus altitude x [attitude] sigma_deg)", "m",
                                    min=0.01)
    fill: str = param("none", "between VO results (frames dropped, slow camera): 'extrapolate' "
                      "the last good estimate to keep rate_hz, or 'none'", choices=("extrapolate", "none"))
    hold_s: float = param(0.3, "'extrapolate' at most this long after the last VO result", "s",
                          min=0.0)
    resume_max_s: float = param(120.0, "a restarted service (a crash, a power cut) with a flight "
                                "log continues from the last position it sent when its first "
                                "frame is at most this much later (the frames' clock): that pose, "
                                "its sigma grown by the time in between ([odometry] gap_speed_mps, "
                                "gap_accel_mps2), reset_counter one past the last one sent (one "
                                "more at the VO's re-initialisation there); later, "
                                "or the autopilot's clock restarted: a new origin (reset_counter "
                                "still bumped); 0 = never", "s", min=0.0)
    jump_m: float = param(5.0, "a position jump larger than this without a VO reset is sent with "
                          "reset_counter + 1", "m", min=0.0, min_open=True)
    time_base: str = param("auto", "VISION_* usec: 'autopilot' boot time (mapped via TIMESYNC), "
                           "'companion' monotonic time, or 'auto' (ardupilot -> autopilot, px4 -> "
                           "companion; see docs/service.md)",
                           choices=("auto", "autopilot", "companion"))
    statustext_interval_s: float = param(2.0, "at most one STATUSTEXT per this interval", "s",
                                         min=0.0)
    landed_hold: bool = param(True, "while the autopilot says the vehicle is disarmed (HEARTBEAT) "
                              "or on the ground (EXTENDED_SYS_STATE landed_state ON_GROUND), send "
                              "the held pose (the last VO position, the origin before the first) "
                              "with landed_sigma_m instead of what the VO has (nothing below the "
                              "rangefinder's minimum): a landed vehicle does not translate, and "
                              "the autopilot's EKF would otherwise drift on its IMU biases. "
                              "Assumes nobody carries the vehicle while it is disarmed")
    landed_sigma_m: float = param(0.1, "position 1-sigma of the held pose sent while landed "
                                  "(landed_hold)", "m", min=0.0, min_open=True)
    landed_settle_mps: float = param(0.25, "when the landed hold begins, its sigma comes down "
                                     "from the sigma last sent to landed_sigma_m at this rate: the "
                                     "autopilot's estimate is pulled to the held pose slower than "
                                     "a land detector calls movement (PX4 LNDMC_XY_VEL_MAX 1.5 m/s, "
                                     "and its EKF's velocity must stay under it), not made to jump "
                                     "there (a jump made PX4 detect a take-off, issue 16); 0 = at once",
                                     "m/s", min=0.0)
    hold_drift_mps: float = param(1.0, "a pose the VO holds near the ground (below "
                                  "[odometry.low_altitude] min_m, and while the rangefinder reads "
                                  "below its minimum) gets this much more horizontal sigma per "
                                  "second since the hold began or the autopilot last said on the "
                                  "ground, the later: the vehicle moves unobserved there (6 m in "
                                  "a PX4 climb under a tight hold, issue 16)", "m/s", min=0.0)
    vision_covariance: str = param("absolute", "the position covariance sent in VISION_POSITION_"
                                   "ESTIMATE / ODOMETRY: 'absolute' (the VO's own, as in the "
                                   "Estimate: hold offset + keyframe chain + this keyframe's fit "
                                   "+ altitude x attitude sigma), 'no-hold' (without the variance "
                                   "a hold below [odometry] min_altitude_m added, once tracking "
                                   "resumed: a constant shift of the VO frame, not noise; while "
                                   "the pose is held it is sent), 'local' (also without the "
                                   "keyframe chain: fit + tilt), 'fit' (the keyframe fit only, "
                                   "floored at min_sigma_m); the Estimate keeps the absolute one "
                                   "(metrics, telemetry). Needs the VO's variance_parts (other "
                                   "estimators: absolute). How an autopilot's EKF fares with each: "
                                   "docs/service.md", choices=("absolute", "no-hold", "local", "fit"))
    cov_rate_ref_hz: float = param(0.0, "scale the position variance sent by max(1, frame rate / "
                                   "this): an EKF that fuses every estimate as independent gets "
                                   "the same information per second at any camera rate, although "
                                   "the VO's errors are correlated from frame to frame; 0 = off "
                                   "(the VO's covariance as it is)", "Hz", min=0.0)
    estimator: str = param("companion", "what turns frames into the positions sent: 'companion' "
                           "(companion.core.odometry.VisualOdometry) or 'baseline' (the OpenCV ORB "
                           "baseline companion.core.odometry.baseline.BaselineOdometry, for side-by-side "
                           "runs; it gives no covariance, so fallback_sigma_m applies)",
                           choices=("companion", "baseline"))


# the output policy's keys all live in [output] (companion.core.output)
RENAMED.update({("mavlink", k): f"output {k}" for k in (
    "landed_hold", "landed_sigma_m", "vision_covariance", "cov_rate_ref_hz")})


@dataclass(frozen=True)
class LogConfig:
    """Flight log on disk."""
    dir: str = param("", "flight log directory; empty = no flight log")
    max_bytes: int = param(64 << 20, "rotate the log file beyond this size", "bytes", min=1024)
    fsync_s: float = param(1.0, "fsync at least this often", "s", min=0.0, min_open=True)
    json_stderr: bool = param(False, "log JSON lines to stderr instead of human text")
    keep_files: int = param(50, "rotated log files kept (oldest deleted); 0 = keep all", "files",
                            min=0)
    frames_every: int = param(0, "also store every Nth frame as PNG beside the log (0 = none)",
                              "frames", min=0)


@dataclass(frozen=True)
class TelemetryConfig:
    """VO telemetry on Zenoh, for a dashboard."""
    enabled: bool = param(False, "publish VO telemetry on Zenoh")
    key: str = param("companion/{vehicle}/vo", "Zenoh key expression")
    vehicle: str = param("uav1", "vehicle name used in Zenoh keys")
    listen: tuple = param(("tcp/127.0.0.1:0",), "Zenoh listen endpoints (never empty)")
    connect: tuple = param((), "Zenoh connect endpoints")
    rate_hz: float = param(30.0, "at most this many telemetry samples per second", "Hz",
                           min=0.1)
    status_hz: float = param(1.0, "companion/<vehicle>/status messages per second (health; also "
                             "sent while the VO is not running)", "Hz", min=0.01, max=10.0)
    frame_hz: float = param(0.0, "companion/<vehicle>/vo/frame: JPEGs of the rectified frame with "
                            "the tracked points per second (0 = off; drawn and encoded in a thread "
                            "of their own)", "Hz", min=0.0, max=5.0)
    frame_width: int = param(320, "width of those JPEGs", "px", min=32, max=1920)
    frame_quality: int = param(70, "JPEG quality of those frames", "", min=10, max=100)
    ap_position_hz: float = param(2.0, "request the autopilot's LOCAL_POSITION_NED at this rate "
                                  "while telemetry is on, to show it beside the estimate (0 = do "
                                  "not request; it is shown whenever the autopilot sends it)", "Hz",
                                  min=0.0, max=50.0)


@dataclass(frozen=True)
class MapConfig:
    """Map-aided fixes: register frames to a preloaded orthophoto (docs/map.md)."""
    dir: str = param("", "map package built by `companion map build` (map.yaml + tiles); empty = "
                     "no map, no fixes")
    min_interval_s: float = param(2.0, "at most one fix attempt per this interval (attempts are "
                                  "made on VO keyframes)", "s", min=0.0)
    max_interval_s: float = param(6.0, "attempt on any tracked frame when no keyframe came for "
                                  "this long (a hover)", "s", min=0.0)
    patch_max_px: int = param(128, "the frame's ground patch is matched at the finest map level "
                              "where its footprint spans at most this many map pixels", "px",
                              min=32, max=1024)
    patch_min_px: int = param(72, "below this many map pixels across the footprint no fix is "
                              "tried (the map is too coarse for the altitude: 'footprint_small')",
                              "px", min=16, max=1024)
    gsd_ratio: float = param(1.5, "the frame is used at a level at least this many frame pixels "
                             "per map pixel (no upsampling of the frame, little aliasing)", "",
                             min=1.0, max=8.0)
    search_sigma: float = param(4.0, "search radius = this x the predicted position sigma "
                                "(largest axis) + search_margin_m", "", min=1.0, max=10.0)
    search_margin_m: float = param(3.0, "added to the search radius", "m", min=0.0)
    search_min_px: int = param(12, "search radius floor at the matching level (the second-peak "
                               "test needs a ring beyond peak_exclusion_px)", "px", min=4, max=512)
    search_max_m: float = param(300.0, "search radius cap; a wider prior is searched this wide "
                                "only", "m", min=1.0)
    min_score: float = param(0.16, "minimum peak orientation correlation (0..1) of an accepted "
                             "fix", "", min=0.0, max=1.0)
    max_ratio: float = param(0.72, "second peak / best peak above this = ambiguous (repeated "
                             "texture, fields, a wrong place)", "", min=0.0, max=1.0)
    peak_exclusion_px: int = param(6, "the second peak is searched beyond this distance from the "
                                   "best one", "px", min=2, max=64)
    min_texture: float = param(0.12, "minimum RMS orientation-field magnitude (0..1) of the frame "
                               "patch: below it the ground is uniform (water, bare fields)", "",
                               min=0.0, max=1.0)
    index_max_ratio: float = param(0.92, "no attempt where the map's fixability index says its "
                                   "self-similarity ratio exceeds this ('map_ambiguous'); the "
                                   "index is built with 128 px patches, so it is a pre-check only",
                                   "", min=0.0, max=1.0)
    min_valid: float = param(0.5, "minimum share of the frame patch and of the map under it that "
                             "holds valid pixels", "", min=0.05, max=1.0)
    sigma_scale: float = param(0.25, "fix sigma = this x the peak-curvature sigma (calibrated on "
                               "NAIP 2009/2020, docs/results.md)", "", min=0.1, max=10.0)
    sigma_floor_px: float = param(0.5, "fix sigma floor per axis at the matching level", "px",
                                  min=0.0)
    map_sigma_m: float = param(1.0, "georeferencing accuracy of the map (1-sigma per axis; "
                               "the registration between two years of NAIP is ~1.5 m)", "m",
                               min=0.0)
    attitude_sigma_deg: float = param(0.5, "attitude error assumed for a fix (moves the nadir by "
                                      "altitude x sigma)", "deg", min=0.0)
    origin_sigma_m: float = param(5.0, "1-sigma of the take-off point on the map (georeference) "
                                  "before the first fix", "m", min=0.0, min_open=True)
    heading_sigma_deg: float = param(2.0, "1-sigma of the VO frame's heading error before the "
                                     "first fixes (the VO takes its heading from the compass; a "
                                     "bias turns every leg: the fusion estimates it)", "deg",
                                     min=0.0, min_open=True)
    heading_drift_deg: float = param(0.01, "random walk of that heading error", "deg/sqrt(s)",
                                     min=0.0)
    gate_chi2: float = param(13.8, "a fix whose innovation exceeds this chi-square (2 dof; "
                             "13.8 = 99.9 %) against the track is rejected ('inconsistent')", "",
                             min=1.0)
    confirm_sigma_m: float = param(3.0, "while the track's sigma is above this, a fix is held "
                                   "until a second independent fix agrees with it", "m", min=0.0)
    confirm_window_s: float = param(30.0, "a held fix expires after this long", "s", min=0.0,
                                    min_open=True)
    slew_mps: float = param(0.5, "corrections are applied smoothly at up to this speed (the "
                            "autopilot sees no step)", "m/s", min=0.0, min_open=True)
    reset_above_m: float = param(5.0, "a pending correction larger than this is applied at once "
                                 "with reset_counter + 1 (the EKF resets its position) instead "
                                 "of slewed", "m", min=0.0, min_open=True)
    workers: int = param(1, "service: threads that compute fixes off the VO's path (0 = in the "
                         "VO thread, for tests)", "", min=0, max=4)

    def check(self) -> list[str]:
        errs = []
        if self.patch_min_px > self.patch_max_px:
            errs.append(f"patch_min_px ({self.patch_min_px}) must not exceed patch_max_px "
                        f"({self.patch_max_px})")
        if self.max_interval_s and self.max_interval_s < self.min_interval_s:
            errs.append(f"max_interval_s ({self.max_interval_s}) must be 0 or >= min_interval_s "
                        f"({self.min_interval_s})")
        if self.search_min_px <= self.peak_exclusion_px:
            errs.append(f"search_min_px ({self.search_min_px}) must exceed peak_exclusion_px "
                        f"({self.peak_exclusion_px})")
        return errs


_SECTIONS = {
    "camera": CameraConfig,
    "rectify": RectifyConfig,
    "attitude": AttitudeConfig,
    "surf": SurfConfig,
    "adaptive": AdaptiveConfig,
    "odometry": OdometryConfig,
    "mavlink": MavlinkConfig,
    "frames": FramesConfig,
    "output": OutputConfig,
    "log": LogConfig,
    "telemetry": TelemetryConfig,
    "map": MapConfig,
}


@dataclass(frozen=True)
class Config:
    """Every tunable of companion, one section per subsystem."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    rectify: RectifyConfig = field(default_factory=RectifyConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    surf: SurfConfig = field(default_factory=SurfConfig)
    adaptive: AdaptiveConfig = field(default_factory=AdaptiveConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    frames: FramesConfig = field(default_factory=FramesConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    log: LogConfig = field(default_factory=LogConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    map: MapConfig = field(default_factory=MapConfig)

    # ----------------------------------------------------------------------------------------
    def validate(self, source: str = "config") -> "Config":
        """Check every value against its declared range; raise one ConfigError listing all."""
        errors = [f"{source}: {e}" for e in _check_tree(self)]
        if errors:
            raise ConfigError("\n".join(errors))
        return self

    def replace(self, **sections: Any) -> "Config":
        """A copy with whole sections, or ``section={key: value}`` updates (nested sections as
        nested dicts: ``odometry={"klt": {"window": 9}}``), replaced. Raises ConfigError."""
        unknown = [n for n in sections if n not in _SECTIONS]
        if unknown:
            raise ConfigError(f"override: unknown section(s) {', '.join(map(repr, unknown))}; "
                              f"known: {', '.join(_SECTIONS)}")
        errors: list[str] = []
        kw = {}
        for name, value in sections.items():
            if isinstance(value, dict):
                value = _updated(getattr(self, name), value, f"[{name}]", "override", errors)
            kw[name] = value
        if errors:
            raise ConfigError("\n".join(errors))
        return dataclasses.replace(self, **kw).validate("override")

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "Config":
        """Build from a TOML-like dict; unknown sections/keys, wrong types and out-of-range values
        are errors, all reported at once in one ConfigError."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a table of sections, got {type(data).__name__}")
        errors: list[str] = []
        unknown = sorted(set(data) - set(_SECTIONS))
        if unknown:
            errors.append(f"{source}: unknown section(s) {', '.join(f'[{u}]' for u in unknown)}; "
                          f"known sections: {', '.join(_SECTIONS)}")
        kw = {name: _updated(_SECTIONS[name](), value, f"[{name}]", source, errors)
              for name, value in data.items() if name in _SECTIONS}
        cfg = cls(**kw)
        # range errors of the values that did parse are reported together with the type errors
        errors += [f"{source}: {e}" for e in _check_tree(cfg)]
        if errors:
            raise ConfigError("\n".join(errors))
        return cfg

    def to_dict(self) -> dict:
        return {name: _as_dict(getattr(self, name)) for name in _SECTIONS}

    def to_toml(self, with_docs: bool = True) -> str:
        """The effective configuration as TOML, each key with its unit and meaning as a comment."""
        lines: list[str] = []
        for name in _SECTIONS:
            _toml_section(getattr(self, name), name, lines, with_docs)
        return "\n".join(lines)


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Read and validate a TOML file (None = defaults), then apply ``{section: {key: value}}``
    overrides (nested dicts for sub-sections; e.g. from ``--set``). Every error is reported at once
    in one ConfigError, labelled with where the value came from."""
    data: dict = {}
    source = "defaults"
    if path is not None:
        p = Path(path)
        source = str(p)
        if p.is_dir():
            raise ConfigError(f"{p}: is a directory; give the path of a TOML config file "
                              f"(e.g. {p / 'companion.toml'})")
        if not p.is_file():
            raise ConfigError(f"{p}: no such config file")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{p}: not a text file ({e.reason}); give a TOML config file") from None
    if overrides:
        source = "--set" if path is None else f"{source} with --set"
        _deep_update(data, overrides)
    return Config.from_dict(data, source)


def _deep_update(dst: dict, src: dict) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _deep_update(dst[k], v)
        else:
            dst[k] = v


# --------------------------------------------------------------------------------------------
def _updated(section, value, where: str, source: str, errors: list[str]):
    """``section`` with the keys of the dict ``value`` set (recursing into sub-sections); every
    problem is appended to ``errors`` and the offending key left at its current value."""
    if not isinstance(value, dict):
        errors.append(f"{source}: {where} must be a table, got {type(value).__name__}")
        return section
    cls = type(section)
    known = {f.name: f for f in fields(cls)}
    hints = get_type_hints(cls)
    path = where.strip("[]")
    kw = {}
    for key, v in value.items():
        if key not in known:
            if (path, key) in RENAMED:
                new_sec, _, new_key = RENAMED[(path, key)].rpartition(" ")
                errors.append(f"{source}: {where} {key} was renamed: write it as {new_key} in "
                              f"[{new_sec}]")
            elif (path, key) in REMOVED:
                errors.append(f"{source}: {where} {key} was removed: {REMOVED[(path, key)]}")
            else:
                errors.append(f"{source}: {where} unknown key {key!r}; known keys: "
                              f"{', '.join(known)}")
            continue
        f = known[key]
        if _is_section(f):
            kw[key] = _updated(getattr(section, key), v, f"[{path}.{key}]", source, errors)
            continue
        want = hints[key]
        try:
            kw[key] = _coerce(v, want)
        except TypeError:
            errors.append(f"{source}: {where} {key} = {v!r} has the wrong type; "
                          f"expected {getattr(want, '__name__', want)}")
    return dataclasses.replace(section, **kw)


def _check_tree(cfg) -> list[str]:
    """Range/choice errors and the sections' own ``check()`` errors of every (sub-)section."""
    errors: list[str] = []

    def walk(section, path):
        errors.extend(f"[{path}] {e}" for e in _check_section(section))
        check = getattr(section, "check", None)
        if check is not None:
            errors.extend(f"[{path}] {e}" for e in check())
        for f in fields(section):
            if _is_section(f):
                walk(getattr(section, f.name), f"{path}.{f.name}")

    for name in _SECTIONS:
        walk(getattr(cfg, name), name)
    return errors


def _as_dict(section) -> dict:
    return {f.name: (_as_dict(getattr(section, f.name)) if _is_section(f)
                     else _plain(getattr(section, f.name))) for f in fields(section)}


def _toml_section(section, path: str, lines: list[str], with_docs: bool) -> None:
    lines.append(f"[{path}]")
    if with_docs and type(section).__doc__:
        lines.append(f"# {type(section).__doc__.strip().splitlines()[0]}")
    subs = []
    for f in fields(section):
        if _is_section(f):
            subs.append(f)
            continue
        value = _toml_value(getattr(section, f.name))
        if with_docs:
            unit = f" [{f.metadata['unit']}]" if f.metadata.get("unit") else ""
            lines.append(f"{f.name} = {value}  # {f.metadata.get('doc', '')}{unit}")
        else:
            lines.append(f"{f.name} = {value}")
    lines.append("")
    for f in subs:
        _toml_section(getattr(section, f.name), f"{path}.{f.name}", lines, with_docs)


def _coerce(v, want):
    if want is bool:
        if isinstance(v, bool):
            return v
        raise TypeError
    if want is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError
        return v
    if want is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError
        return float(v)
    if want is str:
        if not isinstance(v, str):
            raise TypeError
        return v
    if want is tuple:
        if not isinstance(v, (list, tuple)):
            raise TypeError
        return tuple(v)
    return v


def _check_section(section) -> list[str]:
    errors = []
    for f in fields(section):
        if _is_section(f):
            continue
        v = getattr(section, f.name)
        m = f.metadata
        if isinstance(v, float) and not math.isfinite(v):
            errors.append(f"{f.name} = {v} must be a finite number")
            continue
        if m.get("choices") is not None and v not in m["choices"]:
            errors.append(f"{f.name} = {v!r} is not allowed; choose one of "
                          f"{', '.join(map(repr, m['choices']))}")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = m.get("min"), m.get("max")
            unit = f" {m['unit']}" if m.get("unit") else ""
            if lo is not None and (v < lo or (m.get("min_open") and v == lo)):
                op = ">" if m.get("min_open") else ">="
                errors.append(f"{f.name} = {v}{unit} is out of range; must be {op} {lo}")
            if hi is not None and (v > hi or (m.get("max_open") and v == hi)):
                op = "<" if m.get("max_open") else "<="
                errors.append(f"{f.name} = {v}{unit} is out of range; must be {op} {hi}")
    return errors


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)
