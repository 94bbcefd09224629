"""The autopilot's attitude and altitude, kept in its boot time for the frames to look up.

:class:`AttitudeFeed` takes ATTITUDE, AHRS2 or SCALED_IMU (``[attitude] source``; the IMU through
the companion's own filter, companion.core.imu_filter) into an
:class:`~companion.core.attitude.AttitudeBuffer`; :func:`attitude_at` looks a frame's attitude up,
waiting briefly for a sample still on its way. :class:`AltitudeFeed` takes the altitude message
(``[mavlink] altitude_source``) into an :class:`~companion.service.altitude.AltitudeSource` and
gives a frame its height, the rangefinder's slant range de-tilted. Both are fed by
:class:`companion.service.autopilot.AutopilotSession` (messages of the autopilot only, boot time
already extracted) and emptied on an autopilot reboot. No sockets here.
"""
from __future__ import annotations

import asyncio
import math

from companion.core.attitude import AttitudeBuffer, AttitudeUnavailable
from companion.core.imu_filter import MahonyFilter, imu_from_scaled

from .altitude import AltitudeSource, AltitudeUnavailable, slant_to_height

__all__ = ["AttitudeFeed", "AltitudeFeed", "attitude_at"]


async def attitude_at(buf, t: float, wait_s: float, poll_s: float = 0.002):
    """``buf.at(t)``; if t is beyond the newest sample (by more than the buffer's tolerance),
    yield to the event loop for up to ``wait_s`` (s) so that an ATTITUDE datagram already on the
    socket is read, then ask again. Raises AttitudeUnavailable as ``buf.at`` does."""
    loop = asyncio.get_running_loop()
    t_end = loop.time() + max(0.0, wait_s)
    while True:
        try:
            return buf.at(t)
        except AttitudeUnavailable:
            span = getattr(buf, "span", None)
            newer = span is None or t > span[1] + getattr(buf, "tolerance_s", 0.0)
            if not newer or loop.time() >= t_end:
                raise
        await asyncio.sleep(poll_s)


class AttitudeFeed:
    """The attitude samples of ``[attitude] source`` in autopilot boot time (s).

    ``buffer``: the AttitudeBuffer the frames read; ``last_yaw``: the latest ATTITUDE yaw (rad;
    the IMU filter's yaw and the landed hold's before any VO position); ``stats["att_rejected"]``:
    NaN or out-of-order samples dropped."""

    def __init__(self, cfg, lockstep: bool = False):
        self.source = cfg.attitude.source
        mode = cfg.mavlink.ahrs2_time
        self.ahrs2_time = mode if mode != "auto" else ("attitude" if lockstep else "arrival")
        self.buffer = AttitudeBuffer.from_config(cfg)
        self.imu = MahonyFilter(kp=cfg.mavlink.imu_kp, ki=cfg.mavlink.imu_ki)
        self.last_yaw = float("nan")
        self._last_att_tb: float | None = None      # time_boot_ms of the latest ATTITUDE, s
        self._last_ahrs2_tb: float | None = None
        self.max_rate = math.radians(cfg.attitude.max_rate_dps)
        self.step_confirm_s = cfg.attitude.step_confirm_s
        self._prev_rx: tuple | None = None          # (t, roll, pitch) of the last sample received
        self._step_since: float | None = None       # time of the first sample of a glitch
        self.stats = dict(att_rejected=0, att_steps=0)

    def reset(self) -> None:
        """The autopilot rebooted: its boot time restarted."""
        self.buffer.clear()
        self.imu.reset()
        self._prev_rx = self._step_since = None

    def tilt_rate(self, t_ap: float, h: float = 0.02) -> float:
        """|d(roll, pitch)/dt| (rad/s) around autopilot time ``t_ap`` (0 when unknown)."""
        for a, b in ((t_ap - h, t_ap + h), (t_ap - 2 * h, t_ap)):
            try:
                a0, a1 = self.buffer.at(a), self.buffer.at(b)
            except (AttitudeUnavailable, ValueError):
                continue
            return math.hypot(a1.roll - a0.roll, a1.pitch - a0.pitch) / (2 * h)
        return 0.0

    def on_message(self, typ: str, msg, tb: float | None, t_ap_of_arrival) -> None:
        """One message of the autopilot: ``tb`` its boot time (s) when it has one;
        ``t_ap_of_arrival()`` its arrival time mapped into boot time (None: unmapped)."""
        if typ == "ATTITUDE":
            vals = (msg.roll, msg.pitch, msg.yaw)
            if not all(math.isfinite(v) for v in vals):
                self.stats["att_rejected"] += 1
                return
            self.last_yaw = msg.yaw
            self._last_att_tb = tb
            if self.source == "ATTITUDE":
                self._push(tb, *vals)
        elif typ == "AHRS2" and self.source == "AHRS2":
            if self.ahrs2_time == "attitude":
                # AHRS2 has no timestamp: the time of the ATTITUDE sent just before it (the SITL
                # sends both at the same instant; its clock is not the wall clock in lockstep)
                if self._last_att_tb is None or self._last_att_tb == self._last_ahrs2_tb:
                    return             # no ATTITUDE yet, or a second AHRS2 for the same one
                t_ap = self._last_ahrs2_tb = self._last_att_tb
            else:
                t_ap = t_ap_of_arrival()      # AHRS2 has no timestamp: arrival time
                if t_ap is None:
                    return
            self._push(t_ap, msg.roll, msg.pitch, msg.yaw)
        elif typ == "SCALED_IMU" and self.source == "IMU":
            gyro, acc = imu_from_scaled(msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
            if self.imu.update(tb, gyro, acc) and self.imu.initialised and math.isfinite(self.last_yaw):
                a = self.imu.attitude(yaw=self.last_yaw)
                self._push(tb, a.roll, a.pitch, a.yaw)

    def _stepped(self, t: float, roll: float, pitch: float) -> bool:
        """A jump between two consecutive samples faster than ``[attitude] max_rate_dps`` (a
        20 deg step in one 20 ms sample is 1000 deg/s) starts a glitch: the samples are dropped
        until a jump back (the glitch ended) or until the jumped values have lasted
        ``step_confirm_s`` (a real step). A rectification with a glitched attitude sends a
        wrongly de-tilted position."""
        prev, self._prev_rx = self._prev_rx, (t, roll, pitch)
        if self.max_rate <= 0 or prev is None or t <= prev[0]:
            return self._step_since is not None
        d = math.hypot(math.remainder(roll - prev[1], math.tau),
                       math.remainder(pitch - prev[2], math.tau))
        jump = d > self.max_rate * (t - prev[0])
        if self._step_since is None:
            if not jump:
                return False
            self._step_since = t                    # a glitch starts
        elif jump or t - self._step_since >= self.step_confirm_s:
            self._step_since = None                 # it ended (jumped back), or it is real
            return False
        self.stats["att_steps"] += 1
        return True

    def _push(self, t, roll, pitch, yaw) -> None:
        if t is None:
            return
        if self._stepped(t, roll, pitch):
            return
        try:
            self.buffer.push(t, roll, pitch, yaw)
        except ValueError:
            self.stats["att_rejected"] += 1


class AltitudeFeed:
    """The height above ground of ``[mavlink] altitude_source`` for a frame."""

    def __init__(self, mc, near_ground_m: float = 4.0):
        self.source = AltitudeSource(mc.altitude_source, mc.altitude_min_m, mc.altitude_max_m,
                                     mc.altitude_timeout_s, mc.altitude_max_rate_mps)
        self.tilt_correction = mc.range_tilt_correction and mc.altitude_source == "DISTANCE_SENSOR"
        # a reading below the rangefinder's minimum, coming down from below this height (or on
        # the ground since boot), is given to the VO as that minimum: it keeps holding its
        # pose near the ground (which the output policy sends with a growing sigma) instead of
        # the autopilot getting nothing at touchdown (issue 16)
        self.near_ground_m = float(near_ground_m)
        self.stats = dict(below_minimum=0)

    @property
    def message(self) -> str:
        return self.source.message

    def reset(self) -> None:
        self.source.reset()

    def on_message(self, msg, tb: float) -> None:
        self.source.update(msg, tb)

    def at(self, t_ap: float | None, attitude) -> tuple[float, str]:
        """(height m, why) for a frame at ``t_ap`` (boot time, s; None: unmapped) seen with
        ``attitude`` (or None): NaN and the reason when there is none. The rangefinder looks
        along body z: with ``range_tilt_correction`` its slant range becomes a height (flat
        ground)."""
        if t_ap is None:
            return float("nan"), ""
        try:
            altitude = self.source.at(t_ap)
        except AltitudeUnavailable as e:
            bound = self.source.below_minimum(t_ap, self.near_ground_m)
            if bound is None:
                return float("nan"), str(e)
            self.stats["below_minimum"] += 1
            return bound, ""            # at most this high: the VO holds its pose there
        if self.tilt_correction and attitude is not None and math.isfinite(altitude):
            altitude = slant_to_height(altitude, attitude.roll, attitude.pitch)
        return altitude, ""
