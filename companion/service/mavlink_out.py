"""What the companion says on MAVLink: estimates, STATUSTEXT and its HEARTBEAT.

:class:`MavlinkOut` encodes a :class:`companion.core.output.Send` (decided by the output policy)
as VISION_POSITION_ESTIMATE, plus VISION_SPEED_ESTIMATE (``[output] speed``, when the estimate has
a velocity) and ODOMETRY (``[output] odometry``), all with the same ``usec``; sends STATUSTEXT at
most one per ``[output] statustext_interval_s`` (pending texts wait in a queue with one place per
topic, the text's first two words: a newer "companion: VO …" replaces an older one still waiting,
but never a waiting "companion: clock …"); and sends our
HEARTBEAT as an onboard controller. ``send(msg) -> bool`` is the link's.
"""
from __future__ import annotations

import time

import numpy as np

from companion.core.attitude import quat_from_euler
from companion.core.output import Send

from .link import mavlink2 as M

__all__ = ["MavlinkOut"]

_NAN = float("nan")


class MavlinkOut:
    def __init__(self, output, send, event=lambda text, level=None: None):
        self.speed = output.speed
        self.odometry = output.odometry
        self.statustext_interval_s = output.statustext_interval_s
        self._send = send
        self._event = event
        self._status_pending: dict[str, tuple[int, str]] = {}     # topic -> (severity, text)
        self._status_last = -1e9
        self.stats = dict(statustext=0)

    def estimate(self, s: Send) -> None:
        """VISION_POSITION_ESTIMATE (+ SPEED, ODOMETRY as configured) for ``s``."""
        x, y, z = (float(v) for v in s.position)
        self._send(M.MAVLink_vision_position_estimate_message(
            s.usec, x, y, z, s.roll, s.pitch, float(s.yaw), s.covariance, s.reset_counter))
        vel = s.velocity
        if self.speed and vel is not None:
            self._send(M.MAVLink_vision_speed_estimate_message(
                s.usec, *map(float, vel), s.velocity_covariance, s.reset_counter))
        if self.odometry:
            q = [float(v) for v in quat_from_euler(s.roll, s.pitch, float(s.yaw))]
            v = vel if vel is not None else np.full(3, np.nan)
            vc = [_NAN] * 21
            if vel is not None:
                vc = [0.0] * 21
                vc[0], vc[6], vc[11] = (s.velocity_covariance[i] for i in (0, 4, 8))
                vc[15] = vc[18] = vc[20] = _NAN
            self._send(M.MAVLink_odometry_message(
                s.usec, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, x, y, z, q,
                *map(float, v), _NAN, _NAN, _NAN, s.covariance, vc, s.reset_counter,
                M.MAV_ESTIMATOR_TYPE_VISION, int(s.quality)))

    def heartbeat(self, active: bool) -> None:
        """Our HEARTBEAT: onboard controller, no autopilot; ACTIVE while tracking, else STANDBY."""
        state = M.MAV_STATE_ACTIVE if active else M.MAV_STATE_STANDBY
        self._send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                               0, 0, state, 3))

    def statustext(self, severity: int, text: str, force: bool = False) -> None:
        """Queue a STATUSTEXT (50 characters at most) and send the oldest waiting one unless one
        went out less than ``statustext_interval_s`` ago (then :meth:`flush_status` sends it
        later). A text replaces a waiting one of its topic (its first two words) only: a burst of
        VO state changes cannot push a clock or camera warning out."""
        topic = " ".join(text.split()[:2])
        self._status_pending[topic] = (severity, text[:50])     # keeps the topic's place in line
        self.flush_status(force)

    def flush_status(self, force: bool = False) -> None:
        """Send the oldest waiting text if the interval allows (``force``: regardless)."""
        if not self._status_pending:
            return
        now = time.monotonic()
        if not force and now - self._status_last < self.statustext_interval_s:
            return
        topic, (sev, text) = next(iter(self._status_pending.items()))
        if self._send(M.MAVLink_statustext_message(sev, text.encode())):
            del self._status_pending[topic]
            self._status_last = now
            self.stats["statustext"] += 1
            self._event(f"STATUSTEXT: {text}")
