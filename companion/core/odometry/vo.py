"""Keyframe visual odometry: raw frame + attitude + altitude -> metric NED position (pure core).

:meth:`VisualOdometry.process` is a pipeline of named stages, one module each (details and what
is approximated: docs/odometry.md):

1. check the input (:mod:`.inputs`); near the ground hold the pose (:mod:`.low_altitude`);
2. predict the motion keyframe -> frame (:mod:`.prediction`);
3. rectify to the virtual nadir view and find the keyframe's points in it: KLT passes
   (:mod:`.klt`) or SURF + descriptor matching (:mod:`.matching`);
4. fit the motion: robust similarity, plane homography, decomposition (:mod:`.fit`);
5. tilt: the image's residual tilt weighed against the telemetry (:mod:`.tilt`);
6. the altitude filter (:mod:`.altitude`) and the metric position at the nadir (:mod:`.metric`),
   the covariance (:mod:`.covariance`);
7. keyframe policy and bookkeeping (:mod:`.keyframe`).

A keyframe that is due is built after the frame's estimate, in :meth:`VisualOdometry.finish`
(the detection and the points: ~2x a frame's work), which a caller runs once the estimate has
gone out (the service: after sending it); else the next :meth:`~VisualOdometry.process` runs it
first. Either way the estimates are the same: the build changes nothing of the frame that made
it, only the state the next frame starts from.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from companion.core.geometry import (R_BC_DEFAULT, Camera, Rectifier, euler_from_rotation,
                                     rotation_ned_body, wrap_pi)
from companion.core.types import Attitude, Estimate, Status

from ._timing import Stopwatch
from .altitude import AltitudeFilter
from .covariance import position_covariance
from .estimators import apply
from .features import make_detector
from .fit import Motion, fit_motion
from .geometry2d import rotmat, rotvec
from .inputs import FrameInput, Rejected, check_input
from .keyframe import KeyFrame, keyframe_due, make_keyframe
from .klt import KltTracker, view_homography
from .low_altitude import LowAltitudeHold
from .matching import match_descriptors
from .metric import locate_nadir, position
from .photometric import reduce as reduce_view, view_ncc
from .prediction import MotionPrior, range_zoom
from .tilt import Tilt, fuse_tilt, telemetry_tilt

__all__ = ["VisualOdometry", "nadir_rectifier"]


def nadir_rectifier(camera: Camera, rectify_config=None) -> Rectifier:
    """The :class:`companion.core.geometry.Rectifier` the odometry warps with: exact rotation
    homography, north-up (de-rotated by the telemetry yaw), a virtual camera with one focal
    length (the mean of fx, fy times ``[rectify] canvas_scale``) and the real principal point,
    no mask erosion (the keyframe mask is eroded by the KLT margin)."""
    scale = getattr(rectify_config, "canvas_scale", 1.0)
    f = 0.5 * (camera.fx + camera.fy) * float(scale)
    virtual = Camera(camera.width, camera.height, f, f, camera.cx, camera.cy)
    return Rectifier(camera, virtual=virtual, method="exact", derotate_yaw=True,
                     cache_tol_deg=getattr(rectify_config, "cache_tol_deg", 0.01), mask_erode_px=0,
                     map_step=getattr(rectify_config, "map_step", 4))


class _Observed:
    """The keyframe's points found in this frame: src (N, 2) keyframe px, dst (N, 2) px in the
    nominal current view, n_cand candidates, the frame's features/threshold for the Estimate;
    rf: the rectified frame (warped by the view homography V, or V None)."""
    __slots__ = ("src", "dst", "n_cand", "features", "threshold", "rf", "V", "klt")

    def __init__(self, src, dst, n_cand, features, threshold, rf, V=None, klt=None):
        self.src, self.dst, self.n_cand = src, dst, n_cand
        self.features, self.threshold, self.rf, self.V = features, threshold, rf, V
        self.klt = klt                      # the KLT path: the frame's KltImages


class _Pending:
    """A due keyframe's build (VisualOdometry.finish): the raw frame copy (None: ``rf``, the
    frame's view, is the keyframe's), the frame's input, its heading turn and measured yaw, pose, height, tilt
    prior and variances, the frame's similarity M, depth ratio s_loc, and the prior's carry."""
    __slots__ = ("frame", "rf", "inp", "turn", "yaw", "pos", "h", "rho_prior", "var_rho", "var_chain",
                 "M", "s_loc", "carry")

    def __init__(self, frame, rf, inp, turn, yaw, pos, h, rho_prior, var_rho, var_chain, M,
                 s_loc, carry):
        self.frame, self.rf, self.inp, self.turn, self.yaw = frame, rf, inp, turn, yaw
        self.pos, self.h = pos, h
        self.rho_prior, self.var_rho, self.var_chain = rho_prior, var_rho, var_chain
        self.M, self.s_loc, self.carry = M, s_loc, carry


class VisualOdometry:
    """Keyframe VO. ``VisualOdometry(config, camera=None)``; camera from ``config.camera`` if None.

    ``process(frame, t, attitude, altitude) -> Estimate``: frame (H, W) uint8 raw camera image of
    the configured size; t in s (strictly increasing); attitude :class:`companion.core.types.Attitude`
    (rad, MAVLink ATTITUDE convention) or None; altitude above ground (m). Never raises on bad
    input. ``clock``: a ``() -> seconds`` function for Estimate.timings, None = no timings.

    ``finish()``: after an estimate with ``keyframe`` True (``pending``), the new keyframe's
    detection and build, off the estimate's path (module docstring); optional: ``process`` runs
    it first when it was not called. Its stage times go into the next estimate's timings.
    """

    def __init__(self, config, camera: Camera | None = None, *, clock="default"):
        self.config = config
        self.oc = oc = config.odometry
        self.camera = camera if camera is not None else Camera.from_config(config.camera)
        self.rectifier = nadir_rectifier(self.camera, config.rectify)
        self.Kv = self.rectifier.virtual.K
        self.Kv_inv = np.linalg.inv(self.Kv)
        self.c = np.array([self.Kv[0, 2], self.Kv[1, 2]])
        self.f = float(self.Kv[0, 0])
        self.detector = make_detector(config)
        self.klt = (KltTracker(oc.klt, oc.estimator, oc.inlier_px) if oc.tracker == "klt"
                    else None)
        self.low = LowAltitudeHold(oc.low_altitude.min_m, oc.low_altitude.hold_sigma_m)
        self._var_tel = math.radians(oc.tilt.sigma_deg) ** 2
        if clock == "default":
            import time
            clock = time.perf_counter if oc.timings else None
        self._clock = clock
        self.reset_counter = 0
        # a watcher's view (telemetry vo/frame): set view_wanted and the next tracked frame leaves
        # copies of its rectified image and points in ``view`` (see _keep_view)
        self.view_wanted = False
        self.view: dict | None = None
        self._init_state()

    # ------------------------------------------------------------------ state
    def _init_state(self) -> None:
        self._kf: KeyFrame | None = None
        self._n_kf = 0                   # keyframes made
        self._frames = 0                 # frames past the input checks
        self._prev_t: float | None = None
        self._pos = np.zeros(2)          # north, east of the camera (m)
        self._alt = AltitudeFilter(self.oc.altitude)
        self._yaw = 0.0
        self._cov = np.full(21, np.nan)
        self._parts: dict = {}           # Estimate.variance_parts of _cov
        self._prior = MotionPrior(self.c, self.oc.velocity_smoothing)
        self._good = False               # a pose exists
        self._need_reset = False         # next keyframe is a re-initialisation
        self._last_good_t: float | None = None
        self._since_kf = 0               # frames tracked on the keyframe
        self._fresh = False              # the keyframe is a first/re-init one (no rates yet)
        self._s_loc = 1.0                # depth ratio keyframe / last frame at its nadir
        self._held = False               # the pose is held (low-altitude hold)
        self._hold_var = 0.0             # horizontal variance added by holds, in _cov (m^2)
        self._yaw_off = 0.0              # [odometry] heading = own: own heading - telemetry yaw
        self._finger = None              # the last accepted frame, subsampled (frozen check)
        self._kf_small = (None, None)    # (keyframe, its view reduced for the photometric check)
        self._vel = None                 # smoothed NED velocity of the last good poses (m/s)
        self._pending = None             # a due keyframe's build, for finish() (_Pending)
        self._carry: dict = {}           # finish()'s stage times, for the next estimate
        self._note = ""                  # finish()'s outcome, said in the next estimate

    @property
    def pending(self) -> bool:
        """A due keyframe waits for :meth:`finish`."""
        return self._pending is not None

    def finish(self) -> bool:
        """Build the keyframe the last estimate made due (its detection and points; the
        class docstring); False when none was due. Never raises."""
        if self._pending is None:
            return False
        sw = Stopwatch(self._clock)
        try:
            self._finish(sw)
        except Exception as e:  # noqa: BLE001 - the contract: never raise; the old keyframe stays
            self._pending = None
            self._note = f"internal error building the keyframe, the old one kept: " \
                         f"{type(e).__name__}: {e}"
        for k, v in sw.times.items():
            self._carry[k] = self._carry.get(k, 0.0) + v
        return True

    def reset(self) -> None:
        """Forget everything; the next frame starts a new origin (counted as a reset)."""
        if self._good:
            self.reset_counter += 1
        self._init_state()

    def resume(self, position, variance: float, t_last: float) -> None:
        """Continue from a pose known from before instead of a new origin at (0, 0): a
        restarted service's last position sent (north, east m; ``variance`` m^2 horizontal as
        sent; ``t_last`` its time on the frames' clock). The next keyframe is a
        re-initialisation there (a reset), dead-reckoned without a velocity over the time T since
        ``t_last`` (:meth:`_dead_reckon`: the sigma grows by ``gap_speed_mps`` T +
        ``gap_accel_mps2`` T^2 / 2)."""
        self._init_state()
        self._pos = np.array([float(position[0]), float(position[1])])
        self._hold_var = max(0.0, float(variance))
        self._cov = np.full(21, np.nan)
        self._cov[0] = self._cov[6] = self._hold_var     # carried into the re-initialisation
        self._good = True
        self._need_reset = True
        self._last_good_t = float(t_last)

    # ------------------------------------------------------------------ pipeline
    def process(self, frame, t, attitude, altitude) -> Estimate:
        """One frame -> Estimate (see class docstring). Never raises."""
        try:
            return self._process(frame, t, attitude, altitude)
        except Exception as e:  # noqa: BLE001 - the contract: never raise out of process
            return self._result(t if isinstance(t, (int, float)) else float("nan"), Status.LOST,
                                f"internal error, tracking dropped: {type(e).__name__}: {e}")

    def _process(self, frame, t, attitude, altitude) -> Estimate:
        oc = self.oc
        sw = Stopwatch(self._clock)
        if self._pending is not None:       # finish() was not called: the build comes first
            self._finish(sw)
        inp = check_input(frame, t, attitude, altitude, self.camera.width, self.camera.height,
                          oc.blank_std, self._prev_t)
        if isinstance(inp, Rejected):
            return self._result(inp.t, inp.status, inp.message, sw)
        self._prev_t = inp.t
        self._frames += 1
        if self._yaw_off:
            # [odometry] heading = own: the views are de-rotated (and the steps turned) by the
            # VO's own heading, the telemetry's plus what the images measured it to be off
            inp.att = Attitude(inp.att.roll, inp.att.pitch, wrap_pi(inp.att.yaw + self._yaw_off))
        frozen = self._same_image(inp.frame)
        sw.lap("validate")
        if self.low.applies(inp.altitude, self._kf is not None, self._alt.h):
            return self._hold_low(inp, sw)
        if frozen:
            return self._lost(inp.t, "the same image as the previous frame while time went on "
                              f"(mean |difference| <= frozen_mad {oc.frozen_mad:g}): a camera or "
                              "driver repeating its buffer, no position", sw, status=Status.FROZEN)
        if self._kf is None:
            return self._start(inp, sw)
        kf = self._kf
        M_pred = self._predict(inp.altitude)
        obs = self._observe(kf, inp, M_pred, sw)
        if len(obs.src) < oc.min_inliers:
            return self._lost(inp.t, f"only {len(obs.src)} tracked/matched points (need "
                              f"{oc.min_inliers})", sw, features=obs.features,
                              threshold=obs.threshold)
        mo, sim = fit_motion(obs.src, obs.dst, M_pred, oc, self.Kv, self.Kv_inv)
        sw.lap("fit")
        if mo is None:
            return self._lost(inp.t, f"{sim.n_inliers} inliers of {len(obs.src)} (need "
                              f"{oc.min_inliers})", sw, features=obs.features,
                              threshold=obs.threshold, inliers=sim.n_inliers)
        if oc.min_view_ncc > 0:
            trim = 0
            if obs.klt is not None:               # both views by two pyrDown (photometric.py)
                small, kf_small, trim = obs.klt.quarter, kf.klt.quarter, 2
            else:
                if self._kf_small[0] is not kf:   # the keyframe's reduced view, once
                    self._kf_small = (kf, reduce_view(kf.image))
                small, kf_small = None, self._kf_small[1]
            ncc = view_ncc(kf.image, obs.rf.image, mo.H if obs.V is None else obs.V @ mo.H,
                           kf_small=kf_small, small=small, border_px=trim)
            if ncc < oc.min_view_ncc:       # NaN (flat or too small an overlap): not judged
                return self._lost(inp.t, f"the fitted motion does not explain the image (view "
                                  f"NCC {ncc:.2f} < min_view_ncc {oc.min_view_ncc:g}): the points "
                                  "agree on a motion the image does not show", sw,
                                  features=obs.features, threshold=obs.threshold,
                                  inliers=mo.n_inliers)
        reg0 = (kf.tilt.Lam, kf.tilt.b)
        tilt = self._tilt(kf, mo)
        lim = oc.tilt.max_disagree_deg
        off = tilt.disagree
        if mo.rv_h is not None:
            # the homography was dropped for its tilt (beyond 6 sigma of the telemetry, ~2 deg
            # by default) and the similarity used, whose tilt is the telemetry's: judge the
            # dropped one, else no attitude error beyond that bound could ever be seen here
            off = max(off, float(np.linalg.norm(mo.rv_h[:2] - kf.tilt.rho_prior)))
        if lim > 0 and off > math.radians(lim):
            # the attitude this frame was rectified with is off (a glitch, a jump): its position
            # would be de-tilted wrongly; the keyframe (made with a good one) is kept, and so is
            # its tilt regression, without this frame's observation
            kf.tilt.Lam, kf.tilt.b = reg0
            return self._result(inp.t, Status.NO_ATTITUDE, f"the image tilt disagrees with the "
                                f"attitude by {math.degrees(off):.1f} deg (> [odometry.tilt] "
                                f"max_disagree_deg {lim:g}): attitude not used, no position", sw,
                                features=obs.features, threshold=obs.threshold,
                                inliers=mo.n_inliers)
        h_last = self._alt.h
        h, glitch, pos, s_loc = self._locate(kf, inp, mo, tilt)
        D_cur = rotmat([tilt.rho[0], tilt.rho[1], 0.0 - mo.rv[2]])
        R_nb = (R_BC_DEFAULT @ D_cur @ R_BC_DEFAULT.T
                @ rotation_ned_body(inp.att.roll, inp.att.pitch, inp.att.yaw))
        yaw = euler_from_rotation(R_nb)[2]
        vel = self._velocity(inp.t, pos, h, h_last)
        if vel is not None:
            self._vel = vel if self._vel is None else 0.7 * self._vel + 0.3 * vel
        dist = float(np.linalg.norm(pos - kf.pos))
        cov, var_rel, parts = position_covariance(
            h, tilt.frac, mo.rms, mo.n_inliers, dist, h - kf.alt, kf.var_chain, self._hold_var,
            self.f, self.config.attitude.sigma_deg, oc.covariance.sigma_px,
            oc.covariance.sigma_yaw_deg)
        cov[11] += self._alt.drift ** 2        # the rangefinder against the image scale
        sw.lap("motion")
        made_kf = self._keyframe_bookkeeping(kf, inp, mo, obs, pos, h, D_cur, tilt,
                                             kf.var_chain + var_rel, s_loc, sw, yaw)
        self._pos, self._yaw, self._cov, self._parts = pos, yaw, cov, parts
        self._last_good_t = inp.t
        self._keep_view(obs.rf.image, obs.dst, mo.inliers, obs.V)
        msg = "rangefinder reading rejected (glitch)" if glitch else ""
        return self._result(inp.t, Status.OK, msg, sw, keyframe=made_kf, features=obs.features,
                            threshold=obs.threshold, inliers=mo.n_inliers,
                            inlier_ratio=mo.n_inliers / max(obs.n_cand, 1), residual_px=mo.rms,
                            velocity=vel)

    # ------------------------------------------------------------------ stages
    def _hold_low(self, inp: FrameInput, sw) -> Estimate:
        """Below ``[odometry.low_altitude] min_m`` (:mod:`.low_altitude`): no tracking; hold the last good pose
        (the origin before the first), its altitude from the rangefinder; the keyframe is
        dropped. A LOST before the hold stays pending (``_need_reset``): the held pose is then
        the last good pose from before the loss, and the vehicle may have moved since, so the
        restart above it counts as a reset. A hold after good tracking restarts
        without one."""
        self._kf = None
        if not self._held:
            base, parts = self._cov, self._parts
            if not np.all(np.isfinite(base)):
                # no pose yet (the origin), or a resumed one (:meth:`resume`: only its
                # horizontal variance known), which must not shrink to the origin's: carried,
                # grown over the time since it was sent as a re-initialisation would
                var0 = float(base[0]) if np.isfinite(base[0]) else 0.0
                if self._need_reset and self._last_good_t is not None:
                    self._pos, var_gap = self._dead_reckon(inp.t - self._last_good_t)
                    self._hold_var += var_gap
                    var0 += var_gap
                base, _, parts = self._covariance0(inp.altitude, var0)
            self._cov, self._parts, v = self.low.inflate(base, parts)
            self._hold_var += v
            self._held = True
        self._good = True
        self._yaw = inp.att.yaw          # no rotation measured while held: the telemetry's (+ own offset)
        self._alt.restart(inp.altitude)
        self._alt.rejects = 0
        self._prior.reset()
        self._s_loc = 1.0
        self._last_good_t = inp.t
        return self._result(inp.t, Status.INIT, self.low.message(inp.altitude), sw)

    def _start(self, inp: FrameInput, sw) -> Estimate:
        """First keyframe, a re-initialisation after a loss (at the last good pose, counted as
        a reset), or the first keyframe after a low-altitude hold (at the held pose, no reset)."""
        rf = self.rectifier.rectify(inp.frame, inp.att)
        sw.lap("rectify")
        reinit, held = self._need_reset, self._held
        carry = reinit or held
        pos0, var_gap = (self._dead_reckon(inp.t - self._last_good_t)
                         if reinit and self._last_good_t is not None else (self._pos, 0.0))
        var0 = (float(self._cov[0]) if carry and np.isfinite(self._cov[0]) else 0.0) + var_gap
        kf, feats = self._make_keyframe(rf.image, rf.mask, inp.t,
                                        pos0.copy() if carry else np.zeros(2),
                                        inp.altitude, np.zeros(2), self._var_tel, var0, sw)
        sw.lap("keyframe")
        if kf is None:
            # nothing committed: the next try dead-reckons from the last good pose again (the
            # gap measured from it), not from this frame's carried-on pose
            return self._result(inp.t, Status.BLANK, f"only {feats.n} keypoints, need "
                                f"{self.oc.min_inliers}: textureless view", sw,
                                features=feats.n, threshold=feats.threshold)
        self._pos = pos0
        self._hold_var += var_gap      # booked like a hold's: a constant shift of the VO frame
        self._kf = kf
        self._held = False
        if reinit:
            self.reset_counter += 1
            self._need_reset = False
        self._alt.restart(inp.altitude)
        self._yaw = inp.att.yaw
        self._prior.reset()
        self._fresh = True
        self._s_loc = 1.0
        self._good = True
        self._since_kf = 0
        self._last_good_t = inp.t
        self._cov, _, self._parts = self._covariance0(inp.altitude, kf.var_chain)
        msg = ("re-initialised at the last good pose" if reinit else
               "first keyframe after the low-altitude hold, at the held pose" if held else
               "first keyframe: origin")
        self._keep_view(rf.image, kf.pts)
        return self._result(inp.t, Status.INIT, msg, sw, keyframe=True, features=feats.n,
                            threshold=feats.threshold)

    def _predict(self, reading: float) -> np.ndarray:
        """The predicted map keyframe -> this frame; on a fresh keyframe's first frame (no image
        rates yet) its zoom from the rangefinder."""
        r = None
        if self._since_kf == 0 and self._fresh:
            r = range_zoom(self._alt.h, reading, self._alt.range_var)
            if r is None:
                r = 1.0
        return self._prior.predict(r)

    def _observe(self, kf: KeyFrame, inp: FrameInput, M_pred: np.ndarray, sw) -> _Observed:
        """Rectify, then find the keyframe's points in this frame: KLT from the keyframe image
        (in a view warped to the keyframe's predicted scale/rotation) or SURF + matching."""
        if self.klt is not None:
            V = view_homography(M_pred, self.c)
            rf = self.rectifier.rectify(inp.frame, inp.att, V)
            sw.lap("rectify")
            Mp = M_pred if V is None else V @ M_pred
            cur = self.klt.keyframe_images(rf.image)   # the frame's versions, kept for the NCC
            tracked, ok = self.klt.track(kf.klt, kf.pts, cur, Mp)
            src = kf.pts[ok].astype(np.float64)
            dst = tracked[ok].astype(np.float64)
            if V is not None:
                dst = apply(np.linalg.inv(V), dst)
            sw.lap("track")
            return _Observed(src, dst, len(kf.pts), kf.n_features, kf.threshold, rf, V, cur)
        rf = self.rectifier.rectify(inp.frame, inp.att)
        sw.lap("rectify")
        feats = self.detector.detect_and_describe(rf.image, None, describe=True, lap=sw.lap)
        mc = self.oc.match
        pairs = match_descriptors(kf.des, feats.descriptors, mc.ratio, kf.binary, kf.pts, feats.pts,
                                  M_pred if mc.guided_radius_px > 0 else None, mc.guided_radius_px)
        sw.lap("match")
        return _Observed(kf.pts[pairs[:, 0]].astype(np.float64),
                         feats.pts[pairs[:, 1]].astype(np.float64), len(pairs), feats.n,
                         feats.threshold, rf)

    def _tilt(self, kf: KeyFrame, mo: Motion) -> Tilt:
        tc = self.oc.tilt
        if tc.from_image and mo.H[2, 0] != 0.0:
            return fuse_tilt(kf.tilt, mo.rv, mo.tt, mo.si, mo.rms, mo.n_inliers, self.c, self.f,
                             tc.sigma_deg, tc.relief)
        return telemetry_tilt(kf.tilt, self._var_tel)

    def _locate(self, kf: KeyFrame, inp: FrameInput, mo: Motion, tilt: Tilt):
        """(h, glitch, position (2,), depth ratio at the nadir): the nadir point, the altitude
        filter (prediction: the last height through the image's depth ratio), the metric step."""
        rc = self.oc.relief
        nadir = locate_nadir(mo.H, tilt.rho, mo.si, mo.di, self.c, self.f, self.Kv, self.Kv_inv,
                             rc.parallax_radius_px, rc.parallax_min_points)
        last = self._alt.h
        pred = last * self._s_loc / nadir.s if math.isfinite(last) else inp.altitude
        step_px = float(np.linalg.norm(self._prior.step_px(mo.sim.M)))
        dt = inp.t - self._last_good_t if self._last_good_t is not None else 0.0
        h, glitch = self._alt.update(inp.altitude, pred, step_px * pred / self.f, dt)
        pos = position(kf.pos, nadir, h, kf.tilt.rho_prior, tilt.rho_kf_best, self.c, self.f)
        return h, glitch, pos, nadir.s

    def _velocity(self, t: float, pos: np.ndarray, h: float, h_last: float) -> np.ndarray | None:
        """Finite difference of the last two good poses (m/s, NED)."""
        dt = t - self._last_good_t if self._last_good_t is not None else float("nan")
        if math.isfinite(dt) and dt > 0 and math.isfinite(h_last):
            return np.array([(pos[0] - self._pos[0]) / dt, (pos[1] - self._pos[1]) / dt,
                             -(h - h_last) / dt])
        return None

    def _keyframe_bookkeeping(self, kf: KeyFrame, inp: FrameInput, mo: Motion, obs: _Observed,
                              pos, h: float, D_cur, tilt: Tilt, var_chain: float, s_loc: float,
                              sw, yaw: float = float("nan")) -> bool:
        """The keyframe policy (:func:`.keyframe.keyframe_due`). A due keyframe is left for
        :meth:`finish` (made at this frame's pose, its tilt prior pulled toward the telemetry by
        ``[odometry.tilt] gain``); else the motion prior is advanced here. With ``[odometry]
        heading = own`` the new keyframe's view is de-rotated by this frame's measured heading
        ``yaw``, which the next frames' telemetry yaw is offset to. Returns whether a keyframe
        is due."""
        self._since_kf += 1
        if keyframe_due(self.oc.keyframe, mo.sim, mo.n_inliers, len(kf.pts), self._since_kf, self.c,
                        self.camera.width, self.klt is not None):
            turn = wrap_pi(yaw - inp.att.yaw) if self.oc.heading == "own" and math.isfinite(yaw) else 0.0
            # the raw frame is copied only when the keyframe view must be drawn again (the
            # caller's buffer may be reused before finish() runs)
            again = obs.V is not None or turn != 0.0
            self._pending = _Pending(inp.frame.copy() if again else None, obs.rf, inp, turn, yaw, pos,
                                     h, rotvec(D_cur)[:2] * (1.0 - self.oc.tilt.gain),
                                     max(tilt.var, 1e-12), var_chain, mo.sim.M, s_loc,
                                     self._frames > 2)
            return True
        self._prior.advance(mo.sim.M, False, carry=self._frames > 2)
        self._fresh = False
        self._s_loc = s_loc
        return False

    def _finish(self, sw) -> None:
        """The due keyframe's build (:meth:`finish`); a view with too few points keeps the old
        keyframe (said in the next estimate)."""
        p, self._pending = self._pending, None
        inp = p.inp
        rf = p.rf
        if p.frame is not None:             # the keyframe is the plain nadir view
            att = inp.att if p.turn == 0.0 else Attitude(inp.att.roll, inp.att.pitch, p.yaw)
            rf = self.rectifier.rectify(p.frame, att)
            sw.lap("rectify")
        nk, feats = self._make_keyframe(rf.image, rf.mask, inp.t, p.pos, p.h, p.rho_prior,
                                        p.var_rho, p.var_chain, sw)
        sw.lap("keyframe")
        made = nk is not None
        if made:
            self._kf = nk
            self._since_kf = 0
            self._yaw_off = wrap_pi(self._yaw_off + p.turn)
        else:
            self._note = (f"the keyframe due at t={inp.t:.3f} s found only {feats.n} points "
                          f"(need {self.oc.min_inliers}): the old keyframe kept")
        self._prior.advance(p.M, made, carry=p.carry)
        self._fresh = False
        self._s_loc = 1.0 if made else p.s_loc

    # ------------------------------------------------------------------ helpers
    def _keep_view(self, image, pts=None, inliers=None, V=None) -> None:
        """Only when ``view_wanted``: ``view`` = copies of the rectified ``image``, the points
        (N, 2) in its pixels (``pts`` are mapped by ``V`` when given: the KLT path's points are
        in the un-warped view) and the inlier mask (N,) or None; view_wanted is cleared."""
        if not self.view_wanted:
            return
        self.view_wanted = False
        p = None if pts is None else np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if p is not None and V is not None and len(p):
            p = apply(V, p)
        self.view = dict(image=np.array(image, copy=True), pts=None if p is None else p.copy(),
                         inliers=None if inliers is None else np.array(inliers, dtype=bool))

    def _make_keyframe(self, image, vmask, t, pos, alt, rho_prior, var_rho, var_chain, sw):
        kf, feats = make_keyframe(self._n_kf, image, vmask, t, pos, alt, rho_prior, var_rho,
                                  var_chain, self.oc, self.detector, self.klt, sw.lap)
        if kf is not None:
            self._n_kf += 1
        return kf, feats

    def _covariance0(self, h: float, var_chain: float):
        """The covariance of a pose without an image fit (first keyframe, hold)."""
        return position_covariance(h, 1.0, float("nan"), 0, 0.0, 0.0, var_chain, self._hold_var,
                                   self.f, self.config.attitude.sigma_deg,
                                   self.oc.covariance.sigma_px, self.oc.covariance.sigma_yaw_deg)

    def _lost(self, t, msg, sw, status=Status.LOST, **kw) -> Estimate:
        self._kf = None
        self._need_reset = self._good
        return self._result(t, status, msg, sw, **kw)

    def _same_image(self, frame) -> bool:
        """This frame is the last accepted one again (mean |difference| of a 1/4 subsample at
        most ``frozen_mad``): a stuck camera or driver re-sending its buffer with a new time.
        Such a frame looks like a perfect hover to a keyframe VO; a real sensor's noise alone
        changes every pixel by about a grey level (a perfectly still, noise-free rendering would
        be taken for a frozen camera, and rightly: it brings no new information)."""
        fp = np.ascontiguousarray(frame[::4, ::4])
        prev, self._finger = self._finger, fp
        return (prev is not None and prev.shape == fp.shape
                and cv2.norm(fp, prev, cv2.NORM_L1) <= self.oc.frozen_mad * fp.size)

    def _dead_reckon(self, gap: float) -> tuple[np.ndarray, float]:
        """Re-initialising after ``gap`` s without a position: the vehicle flew on unobserved.
        Returns (the last good pose carried forward with the last (smoothed) velocity, the
        horizontal variance to add: ((0.5 m/s + 0.2 |v|) gap + gap_accel_mps2 gap^2 / 2)^2 -- or
        (gap_speed_mps gap + ...)^2 without a velocity). Changes nothing: :meth:`_start` keeps
        them only when the keyframe is made (a failed try would else carry the pose on twice)."""
        if not (math.isfinite(gap) and gap > 0):
            return self._pos, 0.0
        oc = self.oc
        pos = self._pos
        if self._vel is not None and np.all(np.isfinite(self._vel)):
            v = self._vel[:2]
            pos = pos + v * gap
            s_v = 0.5 + 0.2 * float(np.linalg.norm(v))
        else:
            s_v = oc.gap_speed_mps
        s = s_v * gap + 0.5 * oc.gap_accel_mps2 * gap * gap
        return pos, s * s

    def _result(self, t, status, msg="", sw=None, **kw) -> Estimate:
        if self._note:
            msg = f"{msg}; {self._note}" if msg else self._note
            self._note = ""
        timings = sw.total() if sw else {}
        if self._carry:
            for k, v in self._carry.items():
                timings[k] = timings.get(k, 0.0) + v
            self._carry = {}
        h = self._alt.h
        pos = np.array([self._pos[0], self._pos[1], -h if math.isfinite(h) else 0.0])
        return Estimate(t=float(t) if t is not None and np.isfinite(t) else float("nan"),
                        position=pos, yaw=float(self._yaw), covariance=self._cov.copy(),
                        status=status, reset_counter=self.reset_counter, message=msg,
                        timings=timings, variance_parts=dict(self._parts), **kw)
