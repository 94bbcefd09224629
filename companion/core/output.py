"""The output policy: what the autopilot is sent for each VO result (pure).

:class:`OutputPolicy` turns one :class:`~companion.core.types.Estimate` into at most one
:class:`Send` (a VISION_POSITION_ESTIMATE and its SPEED / ODOMETRY companions, not yet encoded)
and says what happened (:class:`Decision`: what was sent, why nothing, events, STATUSTEXT). It
holds the little state the rules need (the last good estimate, lost or tracking, the held pose,
the service's own reset_counter increments, the last timestamp sent). Every time is passed in:
no clock, no socket, no asyncio, no logging here; the service (companion.service) wires it.

The rules (docs/service.md, "Output"):

* **covariance**: :func:`select_covariance` (``[output] vision_covariance``), then
  :func:`sanitize_covariance` (finite, floored at ``min_sigma_m``, a conservative fallback when
  the VO's is missing), then the rate scaling (``cov_rate_ref_hz``);
* **landed hold** (``landed_hold``): while the autopilot says disarmed / on the ground (see
  :func:`on_the_ground`), the held pose with ``landed_sigma_m``, whatever the VO has -- reached
  from the sigma last sent at ``landed_settle_mps`` (the autopilot's estimate is pulled to the
  pose, not made to jump: a jump made PX4's land detector see a take-off);
* **near the ground** the pose is held (the VO's low-altitude hold, which the rangefinder
  reading below its minimum keeps going): its horizontal sigma grows by ``hold_drift_mps`` per
  second since the hold began or the autopilot last said on the ground, so the autopilot keeps
  getting a position (PX4 goes into a blind-land failsafe after EKF2_NOAID_TOUT without one)
  that says how little it knows (issue 16: the vehicle drifted 6 m in a climb under a tight hold);
* **lost** (``when_lost``): nothing ('silent') or the last good position with ``lost_sigma_m``
  ('inflate');
* **jump**: a position further than ``jump_m`` from the prediction (last position + velocity x
  dt, on the frames' own clock) without a VO reset bumps reset_counter; so does a reboot of the
  autopilot (:meth:`OutputPolicy.on_reboot`);
* **fill** (``fill = "extrapolate"``): :meth:`OutputPolicy.fill` keeps ``rate_hz`` between
  VO results with the last good estimate extrapolated, for at most ``hold_s``;
* **time base** (``time_base``, :func:`resolve_time_base`, :func:`usec_for`); timestamps sent
  never go back (a later-stamped estimate sent first wins; the other is counted ``out_of_order``).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.core.types import Estimate

__all__ = ["OutputPolicy", "Send", "Decision", "sanitize_covariance", "select_covariance",
           "on_the_ground", "resolve_time_base", "usec_for", "LANDED_STATE_ON_GROUND",
           "SEVERITY_WARNING", "SEVERITY_INFO"]

_POS_BLOCK = (0, 1, 2, 6, 7, 11)        # the position 3x3 block of the upper triangle
_POS_OFF = (1, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14)   # position-position and position-angle terms
LANDED_STATE_ON_GROUND = 1              # MAV_LANDED_STATE_ON_GROUND (EXTENDED_SYS_STATE)
SEVERITY_WARNING = 4                    # MAV_SEVERITY_WARNING (STATUSTEXT)
SEVERITY_INFO = 6                       # MAV_SEVERITY_INFO
_YAW_SIGMA_RAD = math.radians(5.0)      # yaw 1-sigma where the VO gives none


def sanitize_covariance(cov, altitude: float, sigma_att_deg: float, min_sigma_m: float,
                        fallback_sigma_m: float) -> tuple[list[float], bool]:
    """The 21-element pose covariance to send: finite, positive diagonal, position variance
    at least ``min_sigma_m**2``. Returns (covariance, replaced) where replaced is True when the
    VO's position part was missing/not finite/not positive and the conservative fallback
    ``fallback_sigma_m**2 + (altitude * sigma_att)**2`` was used instead."""
    c = np.full(21, np.nan) if cov is None else np.asarray(cov, dtype=float).reshape(-1)
    if c.shape != (21,):
        c = np.full(21, np.nan)
    c = c.copy()
    att = math.radians(sigma_att_deg)
    alt = altitude if math.isfinite(altitude) and altitude > 0 else 0.0
    pos = c[[0, 6, 11]]
    replaced = not (np.all(np.isfinite(pos)) and np.all(pos > 0))
    if replaced:
        v = fallback_sigma_m ** 2 + (alt * att) ** 2
        c[0] = c[6] = c[11] = v
        c[[1, 2, 7]] = 0.0
    for i in (0, 6, 11):
        c[i] = max(c[i], min_sigma_m ** 2)
    for i, default in ((15, att ** 2), (18, att ** 2), (20, _YAW_SIGMA_RAD ** 2)):
        if not (math.isfinite(c[i]) and c[i] > 0):
            c[i] = max(default, 1e-8)
    c[~np.isfinite(c)] = 0.0
    return [float(x) for x in c], bool(replaced)


def select_covariance(cov, parts: dict, mode: str) -> np.ndarray:
    """The (21,) covariance to send for ``[output] vision_covariance`` = ``mode``: the
    Estimate's ``cov`` (absolute) with the horizontal variance (elements 0 and 6) lowered by the
    parts of ``parts`` (:attr:`companion.core.types.Estimate.variance_parts`, m^2) the mode leaves
    out: 'absolute' none, 'no-hold' "hold" (a past hold: a constant shift of the VO frame),
    'local' also "chain", 'fit' also "tilt"; "held" (a hold in progress) and "rel" are always
    sent. The other elements unchanged. Without parts (another estimator) ``cov`` as it is."""
    c = np.full(21, np.nan) if cov is None else np.array(cov, dtype=float).reshape(-1)
    drop = {"absolute": (), "no-hold": ("hold",), "local": ("hold", "chain"),
            "fit": ("hold", "chain", "tilt")}.get(mode)
    if drop is None:
        raise ValueError(f"[output] vision_covariance = {mode!r}: want absolute, no-hold, local or fit")
    if not drop or not parts or c.shape != (21,):
        return c
    d = sum(float(parts.get(k, 0.0)) for k in drop)
    if math.isfinite(d) and d > 0:
        for i in (0, 6):
            if math.isfinite(c[i]):
                c[i] = max(c[i] - d, 0.0)    # 0 -> floored at min_sigma_m by sanitize_covariance
    return c


def on_the_ground(armed: bool | None, t_armed: float, landed_state: int | None, t_landed: float,
                  now: float, fresh_s: float) -> bool:
    """The autopilot says the vehicle is disarmed (HEARTBEAT, received at ``t_armed``) or on the
    ground (EXTENDED_SYS_STATE landed_state, received at ``t_landed``), in a report younger than
    ``fresh_s`` (s, all on one clock): a state older than that is unknown (a stream that stopped
    must not keep an in-flight vehicle "on the ground"). None = never reported."""
    disarmed = armed is False and now - t_armed <= fresh_s
    on_ground = landed_state == LANDED_STATE_ON_GROUND and now - t_landed <= fresh_s
    return disarmed or on_ground


def resolve_time_base(time_base: str, autopilot: str) -> str:
    """``[output] time_base`` with 'auto' resolved: ArduPilot -> 'autopilot' (its boot time),
    PX4 -> 'companion' (our monotonic clock, which PX4 maps with its own TIMESYNC)."""
    if time_base != "auto":
        return time_base
    return "autopilot" if autopilot == "ardupilot" else "companion"


def usec_for(time_base: str, t_local: float, t_ap: float | None) -> int | None:
    """The ``usec`` of an estimate captured at ``t_local`` (the companion's monotonic clock, s)
    = ``t_ap`` in autopilot boot time (None: not mapped): the companion time, or the autopilot
    time (None when unmapped or before the autopilot's boot)."""
    if time_base == "companion":
        return int(round(t_local * 1e6))
    if t_ap is None:
        return None
    return int(round(t_ap * 1e6)) if t_ap >= 0 else None


def _finite3(v) -> bool:
    try:
        a = np.asarray(v, dtype=float).reshape(3)
    except Exception:
        return False
    return bool(np.all(np.isfinite(a)))


@dataclass(frozen=True)
class Send:
    """One estimate to put on the wire: VISION_POSITION_ESTIMATE (and, as configured,
    VISION_SPEED_ESTIMATE when ``velocity`` is set, and ODOMETRY). ``kind``: 'vpe' (a VO result),
    'landed' (the held pose), 'inflated' (lost: the last good position, huge sigma) or 'fill'
    (extrapolated between VO results)."""
    kind: str
    usec: int
    position: np.ndarray                # (3,) NED, m
    roll: float                         # rad: the attitude the frame was de-tilted with
    pitch: float
    yaw: float
    covariance: list                    # 21: pose covariance upper triangle, m^2 / rad^2
    reset_counter: int
    velocity: np.ndarray | None = None  # (3,) NED m/s, or None
    velocity_covariance: list = field(default_factory=lambda: [float("nan")] * 9)
    quality: int = 0                    # 0-100: the VO's inlier ratio


@dataclass
class Decision:
    """What :meth:`OutputPolicy.on_estimate` made of one VO result."""
    send: Send | None = None            # what to encode and send (None: nothing)
    sent: str | None = None             # send.kind, or None
    has_position: bool = False          # the VO's own position was usable (and sent as 'vpe')
    reason: str = ""                    # why no VO position, besides est.message ("" with one)
    position: list = field(default_factory=lambda: [None] * 3)   # the position reported
    variances: list | None = None       # x, y, z variance sent, m^2
    reset: int = 0                      # reset_counter of this result
    events: list = field(default_factory=list)      # (level, text): log and flight log
    warnings: list = field(default_factory=list)    # text: log only
    statustext: tuple | None = None     # (severity, text) to queue


@dataclass
class _Good:
    """The last good VO estimate sent (for 'inflate', the jump check and the fill)."""
    pos: np.ndarray
    vel: np.ndarray | None
    cov: list
    t_local: float
    t_vo: float
    roll: float
    pitch: float
    yaw: float
    reset: int
    vo_reset: int
    velcov: list
    quality: int


class OutputPolicy:
    """The output rules with their state. ``OutputPolicy.from_config(cfg)`` or with the
    ``[output]`` section (:class:`companion.config.OutputConfig`), the attitude sigma (deg,
    ``[attitude] sigma_deg``) and the autopilot ('ardupilot' | 'px4', for the time base).

    Per VO result: :meth:`on_estimate`; between results: :meth:`fill`; after an autopilot
    reboot: :meth:`on_reboot`. Counters in :attr:`stats`."""

    def __init__(self, output, sigma_att_deg: float, autopilot: str = "ardupilot"):
        self.oc = output
        self.sigma_att_deg = float(sigma_att_deg)
        self.time_base = resolve_time_base(output.time_base, autopilot)
        self.reset_offset = 0               # the service's own reset_counter increments
        self.lost = True
        self.ever_tracked = False
        self.last_good: _Good | None = None
        self.last_usec_sent = -1
        self.last_send_t = -1e9             # when the last Send was made (the caller's clock)
        self.last_reason = ""               # why the last result had no position
        self._landed_pose: dict | None = None
        self._t_ground: float | None = None     # t_vo when the autopilot last said on the ground
        self._t_held0: float | None = None      # t_vo of the first result of the current VO hold
        self._last_t_vo: float | None = None
        self._frame_dts: deque = deque(maxlen=15)   # frame intervals on the frames' clock, s
        self.stats = dict(estimates=0, vpe_sent=0, vpe_inflated=0, vpe_fill=0, vpe_declined=0,
                          cov_replaced=0, jump_resets=0, out_of_order=0, vpe_landed=0)

    @classmethod
    def from_config(cls, cfg) -> "OutputPolicy":
        return cls(cfg.output, cfg.attitude.sigma_deg, cfg.mavlink.autopilot)

    # ------------------------------------------------------------------ helpers
    def usec(self, t_local: float, t_ap: float | None) -> int | None:
        """``usec`` in this policy's time base (:func:`usec_for`)."""
        return usec_for(self.time_base, t_local, t_ap)

    def cov_rate_factor(self) -> float:
        """``[output] cov_rate_ref_hz``: max(1, frame rate / ref), the frame rate from the median
        interval of the last results (the frames' own clock); 1 when off or unknown."""
        ref = self.oc.cov_rate_ref_hz
        if ref <= 0 or len(self._frame_dts) < 3:
            return 1.0
        return max(1.0, (1.0 / float(np.median(self._frame_dts))) / ref)

    def _reset(self, vo_reset) -> int:
        return (int(vo_reset) + self.reset_offset) & 0xFF

    def _emit(self, send: Send, now: float) -> bool:
        """Take ``send`` unless its timestamp is not after the last one sent."""
        if send.usec <= self.last_usec_sent:
            self.stats["out_of_order"] += 1
            return False
        self.last_usec_sent = send.usec
        self.last_send_t = now
        return True

    def _note_frame_time(self, t_vo: float) -> None:
        last = self._last_t_vo
        if last is not None and 0.0 < t_vo - last < 1.0:
            self._frame_dts.append(t_vo - last)
        self._last_t_vo = t_vo if last is None else max(last, t_vo)

    # ------------------------------------------------------------------ events
    def on_reboot(self) -> None:
        """The autopilot rebooted: its clock restarted (timestamps may go back), the estimates
        after it are a new series (reset_counter + 1), the last good one is forgotten."""
        self.reset_offset += 1
        self.last_good = None
        self.last_usec_sent = -1

    def on_estimate(self, est: Estimate, *, now: float, t_local: float, t_ap: float | None,
                    t_vo: float | None = None, attitude=None, altitude: float = float("nan"),
                    on_ground: bool = False, attitude_yaw: float = float("nan"),
                    why: str = "", clock_variance: float = 0.0) -> Decision:
        """One VO result. ``now``: the caller's clock (s, the same as ``t_local`` and
        :meth:`fill`'s); ``t_local``/``t_ap``: the frame's capture time on the companion's clock
        and in autopilot boot time (None: unmapped; used for ``usec``); ``t_vo``: the time the VO
        was given (the frames' own clock; default ``t_local``); ``attitude``: the attitude used
        (or None); ``altitude``: the height given to the VO (m, for the fallback covariance);
        ``on_ground``: the autopilot says disarmed / landed (:func:`on_the_ground`);
        ``attitude_yaw``: the autopilot's latest yaw (the held pose's yaw before any VO
        position); ``why``: why the VO could not have a position (no attitude, ...);
        ``clock_variance``: m^2 added to the horizontal variances sent, the clock mapping's error
        (companion.service.clock.TimeSync.variance)."""
        t_vo = t_local if t_vo is None else t_vo
        self.stats["estimates"] += 1
        self._note_frame_time(t_vo)
        if on_ground:
            self._t_ground = t_vo
        d = Decision()
        st = est.status
        has_pos = st.has_position and _finite3(est.position) and math.isfinite(est.yaw)
        d.reset = self._reset(est.reset_counter)
        usec = self.usec(t_local, t_ap)
        if has_pos and usec is None:
            has_pos = False
            why = "no clock mapping to the autopilot for the timestamp"
        roll = attitude.roll if attitude is not None else 0.0
        pitch = attitude.pitch if attitude is not None else 0.0
        landed = None
        if self.oc.landed_hold and on_ground and usec is not None:
            landed = self._landed_output(est, attitude_yaw, d, t_vo)
        else:
            self._landed_pose = None
        if landed is not None:
            # the held pose with a tight sigma, whatever the VO has; the VO's own state is
            # untouched. The sigma settles from the one last sent (no jump of the autopilot's
            # estimate).
            v = self._landed_variance(t_vo)
            cov = [0.0] * 21
            cov[0] = cov[6] = cov[11] = v
            a = math.radians(self.sigma_att_deg) ** 2
            cov[15] = cov[18] = a
            cov[20] = _YAW_SIGMA_RAD ** 2
            s = Send("landed", usec, landed["pos"], roll, pitch, landed["yaw"], cov, landed["reset"])
            if self._emit(s, now):
                d.send, d.sent, d.variances = s, "landed", [v, v, v]
                d.position = [float(x) for x in landed["pos"]]
                self.stats["vpe_landed"] += 1
            has_pos = False
            why = why or "landed: held pose sent"
        elif has_pos:
            held = bool(est.variance_parts) and float(est.variance_parts.get("held", 0.0)) > 0.0
            if held and self._t_held0 is None:
                self._t_held0 = t_vo
            elif not held:
                self._t_held0 = None
            extra = clock_variance + (self._drift_variance(t_vo, self._t_held0) if held else 0.0)
            self._tracked(est, d, now, t_local, t_vo, usec, roll, pitch, altitude, extra)
        else:
            self._no_position(est, d, now, why, usec, attitude, roll, pitch)
        d.has_position = has_pos
        if has_pos:
            d.position = [float(v) for v in np.asarray(est.position, dtype=float).reshape(-1)[:3]]
        else:
            d.reason = why
        return d

    def _drift_variance(self, t_vo: float, t_since: float | None) -> float:
        """(hold_drift_mps x the time since ``t_since`` or the last on-ground report, the later
        of the two)^2: how far a vehicle near the ground may have moved unobserved (m^2)."""
        refs = [t for t in (t_since, self._t_ground) if t is not None]
        if not refs:
            return 0.0
        dt = max(0.0, t_vo - max(refs))
        return (self.oc.hold_drift_mps * dt) ** 2

    def _landed_variance(self, t_vo: float) -> float:
        """The landed hold's horizontal variance at ``t_vo``: landed_sigma_m, reached from the
        sigma last sent when the hold began at landed_settle_mps."""
        p = self._landed_pose
        s_l = self.oc.landed_sigma_m
        s0 = p.get("sigma0", s_l)
        rate = self.oc.landed_settle_mps
        s = max(s_l, s0 - rate * max(0.0, t_vo - p["t0"])) if rate > 0 else s_l
        return s * s

    def _landed_output(self, est: Estimate, attitude_yaw: float, d: Decision,
                       t_vo: float = 0.0) -> dict:
        """The pose held while landed: the last VO position sent (the origin before the first),
        fixed when the vehicle was first reported landed; z = that position's (0 before the
        first: the camera is about on the ground). Approximation: a disarmed vehicle is not moved
        (carried by hand it would be, unseen: the VO's re-start above min_altitude_m then sees
        the new place, not the way there)."""
        if self._landed_pose is None:
            g = self.last_good
            if g is not None:
                pose = dict(pos=np.array(g.pos, float), yaw=g.yaw, reset=g.reset,
                            sigma0=math.sqrt(max(float(g.cov[0]), float(g.cov[6]), 0.0)))
            else:
                pose = dict(pos=np.zeros(3), yaw=0.0, reset=self._reset(est.reset_counter),
                            follow_yaw=True)
            pose["t0"] = t_vo
            self._landed_pose = pose
            d.events.append(("info", f"vehicle landed/disarmed: holding the pose "
                                     f"{np.round(pose['pos'], 2).tolist()} "
                                     f"(sigma {self.oc.landed_sigma_m:g} m)"))
        if self._landed_pose.get("follow_yaw") and math.isfinite(attitude_yaw):
            # before any VO heading: the autopilot's own, at every message (an autopilot that
            # fuses our yaw, PX4 EKF2_EV_CTRL yaw, is not pulled anywhere; a yaw of 0 fixed at
            # the first message, before any ATTITUDE, turned its heading to 0)
            self._landed_pose["yaw"] = attitude_yaw
        return self._landed_pose

    def _tracked(self, est, d, now, t_local, t_vo, usec, roll, pitch, altitude,
                 extra_variance: float = 0.0) -> None:
        oc = self.oc
        pos = np.asarray(est.position, dtype=float).reshape(3)
        vel = None
        if est.velocity is not None and _finite3(est.velocity):
            vel = np.asarray(est.velocity, dtype=float).reshape(3)
        cov_send = select_covariance(est.covariance, getattr(est, "variance_parts", None),
                                     oc.vision_covariance)
        cov, replaced = sanitize_covariance(cov_send, altitude, self.sigma_att_deg,
                                            oc.min_sigma_m, oc.fallback_sigma_m)
        k = self.cov_rate_factor()
        if k > 1.0:
            for i in _POS_BLOCK:
                cov[i] *= k
        if extra_variance > 0.0 and math.isfinite(extra_variance):
            # horizontal: the clock mapping's error, and a held pose's unobserved drift
            cov[0] += extra_variance
            cov[6] += extra_variance
        if replaced:
            self.stats["cov_replaced"] += 1
            n = self.stats["cov_replaced"]
            if n in (1, 10, 100, 1000):
                d.warnings.append(f"VO covariance missing or not finite: sent a conservative one "
                                  f"({n} times)")
        g = self.last_good
        if g is not None and g.vo_reset == est.reset_counter:
            dt = max(0.0, t_vo - g.t_vo)        # the frames' own clock (sim time in lockstep)
            pred = g.pos + (g.vel if g.vel is not None else 0.0) * dt
            jump = float(np.linalg.norm(pos - pred))
            if jump > oc.jump_m:
                self.reset_offset += 1
                self.stats["jump_resets"] += 1
                d.reset = self._reset(est.reset_counter)
                d.events.append(("warning", f"estimate jumped {jump:.1f} m without a VO reset: "
                                            f"reset_counter -> {d.reset}"))
        sv = [cov[0], cov[6], cov[11]]
        velcov = [float("nan")] * 9
        if vel is not None:
            # Approximation: the VO gives no velocity covariance; take the variance of a
            # position difference over 1 s (2 sigma_pos^2 per s^2).
            vv = 2.0 * max(sv)
            velcov = [vv, 0, 0, 0, vv, 0, 0, 0, vv]
        quality = int(max(0, min(100, 100 * est.inlier_ratio))) if math.isfinite(est.inlier_ratio) else 0
        s = Send("vpe", usec, pos, roll, pitch, float(est.yaw), cov, d.reset, vel, velcov, quality)
        if self._emit(s, now):
            d.send, d.sent, d.variances = s, "vpe", sv
            self.stats["vpe_sent"] += 1
        self.last_good = _Good(pos, vel, cov, t_local, t_vo, roll, pitch, float(est.yaw), d.reset,
                               est.reset_counter, velcov, quality)
        if self.lost:
            self.lost = False
            d.statustext = (SEVERITY_INFO, "companion: VO regained" if self.ever_tracked
                            else "companion: VO tracking")
            self.ever_tracked = True

    def _no_position(self, est, d, now, why, usec, attitude, roll, pitch) -> None:
        st = est.status
        self.last_reason = est.message or why or st.value
        if not self.lost:
            self.lost = True
            d.events.append(("warning", f"VO lost: {st.value}: {self.last_reason}"))
            d.statustext = (SEVERITY_WARNING, f"companion: VO lost ({st.value})")
        g = self.last_good
        if self.oc.when_lost == "inflate" and g is not None and usec is not None:
            cov = list(g.cov)
            big = self.oc.lost_sigma_m ** 2
            for i in (0, 6, 11):
                cov[i] = big
            for i in _POS_OFF:
                cov[i] = 0.0
            if attitude is None:
                roll, pitch = g.roll, g.pitch
            s = Send("inflated", usec, g.pos, roll, pitch, g.yaw, cov, g.reset)
            if self._emit(s, now):
                d.send, d.sent, d.variances = s, "inflated", [big] * 3
                self.stats["vpe_inflated"] += 1
        else:
            self.stats["vpe_declined"] += 1

    def fill(self, now: float, latency_s: float,
             t_ap_of: Callable[[float], float | None] = lambda t: None) -> Send | None:
        """``[output] fill = "extrapolate"``, asked at ``now`` (the caller's clock): the last good
        estimate extrapolated with its velocity (its variance grown by (0.5 |v| dt + 0.1 dt)^2),
        stamped like a frame captured at now - ``latency_s`` (the recent capture -> wire
        latency, so that the next real estimate is normally later), when nothing was sent for
        1.05 / rate_hz and the last result is between 0.5 / rate_hz and ``hold_s`` old; else
        None. ``t_ap_of(t_local)``: that time in autopilot boot time (None: unmapped), for the
        'autopilot' time base."""
        oc = self.oc
        if oc.fill == "none":
            return None
        period = 1.0 / oc.rate_hz
        g = self.last_good
        if g is None or self.lost or now - self.last_send_t < 1.05 * period:
            return None
        t_v = now - latency_s
        dt = t_v - g.t_local
        if dt > oc.hold_s or dt < 0.5 * period:
            return None
        vel = g.vel if g.vel is not None else np.zeros(3)
        pos = g.pos + vel * dt
        cov = list(g.cov)
        grow = (0.5 * float(np.linalg.norm(vel)) * dt + 0.1 * dt) ** 2
        for i in (0, 6, 11):
            cov[i] += grow
        usec = self.usec(t_v, None if self.time_base == "companion" else t_ap_of(t_v))
        if usec is None:
            return None
        s = Send("fill", usec, pos, g.roll, g.pitch, g.yaw, cov, g.reset, g.vel, g.velcov, g.quality)
        if not self._emit(s, now):
            return None
        self.stats["vpe_fill"] += 1
        return s
