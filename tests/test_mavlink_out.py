"""companion.service.mavlink_out: what the output policy's Send becomes on the wire, through
pymavlink's real codec (packed by the service's MAVLink instance, parsed back by another), no
socket."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import Config
from companion.core.output import SEVERITY_INFO, Send
from companion.service.link import mavlink2 as M
from companion.service.mavlink_out import MavlinkOut


class Wire:
    """Packs every message as the service's link would and parses it back."""

    def __init__(self):
        self.tx = M.MAVLink(None, srcSystem=1, srcComponent=197)
        self.rx = M.MAVLink(None, srcSystem=255, srcComponent=0)
        self.msgs = []
        self.up = True

    def send(self, msg) -> bool:
        if not self.up:
            return False
        self.msgs += self.rx.parse_buffer(msg.pack(self.tx)) or []
        return True

    def of(self, typ):
        return [m for m in self.msgs if m.get_type() == typ]


def cov(sx, sz, sa=0.02):
    c = [0.0] * 21
    c[0] = c[6] = sx * sx
    c[11] = sz * sz
    c[15] = c[18] = c[20] = sa * sa
    return c


def test_speed_and_odometry_messages_with_the_estimate():
    wire = Wire()
    out = MavlinkOut(Config().replace(output={"speed": True, "odometry": True}).output, wire.send)
    vv = 2.0 * 0.16
    s = Send("vpe", 123456789, np.array([1.5, 2.0, -20.0]), 0.02, -0.01, 0.5, cov(0.3, 0.4), 3,
             np.array([1.0, 0.0, 0.0]), [vv, 0, 0, 0, vv, 0, 0, 0, vv], 80)
    out.estimate(s)
    (vpe,), (vse,), (odo,) = wire.of("VISION_POSITION_ESTIMATE"), wire.of("VISION_SPEED_ESTIMATE"), wire.of("ODOMETRY")
    assert vpe.usec == vse.usec == odo.time_usec == 123456789                # one time stamp
    assert (vpe.x, vpe.y, vpe.z) == (1.5, 2.0, -20.0) and vpe.reset_counter == 3
    assert vpe.roll == pytest.approx(0.02) and vpe.pitch == pytest.approx(-0.01) and vpe.yaw == pytest.approx(0.5)
    assert vpe.covariance[0] == pytest.approx(0.09) and vpe.covariance[11] == pytest.approx(0.16)
    assert (vse.x, vse.y, vse.z) == (1.0, 0.0, 0.0) and vse.reset_counter == 3       # m/s NED
    assert all(c == pytest.approx(vv) for c in (vse.covariance[0], vse.covariance[4], vse.covariance[8]))
    assert odo.frame_id == M.MAV_FRAME_LOCAL_NED and odo.child_frame_id == M.MAV_FRAME_LOCAL_NED
    assert (odo.x, odo.y, odo.z) == pytest.approx((1.5, 2.0, -20.0))
    assert (odo.vx, odo.vy, odo.vz) == (1.0, 0.0, 0.0)
    q = np.array(odo.q)                              # the attitude sent, as a quaternion
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5)
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    roll = math.atan2(2 * (q[0] * q[1] + q[2] * q[3]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))
    assert yaw == pytest.approx(0.5, abs=1e-4) and roll == pytest.approx(0.02, abs=1e-4)
    assert odo.pose_covariance[0] == pytest.approx(0.09)
    assert odo.velocity_covariance[0] == pytest.approx(vv) and math.isnan(odo.velocity_covariance[15])
    assert odo.estimator_type == M.MAV_ESTIMATOR_TYPE_VISION and odo.quality == 80 and odo.reset_counter == 3


def test_without_velocity_no_speed_and_odometry_has_nan_velocity():
    wire = Wire()
    out = MavlinkOut(Config().replace(output={"speed": True, "odometry": True}).output, wire.send)
    out.estimate(Send("landed", 5, np.zeros(3), 0.0, 0.0, 0.3, cov(0.1, 0.1), 0))
    assert len(wire.of("VISION_POSITION_ESTIMATE")) == 1 and not wire.of("VISION_SPEED_ESTIMATE")
    (odo,) = wire.of("ODOMETRY")
    assert all(math.isnan(v) for v in (odo.vx, odo.vy, odo.vz)) and odo.quality == 0
    assert all(math.isnan(c) for c in odo.velocity_covariance)
    wire2 = Wire()                                   # default: the VPE alone
    MavlinkOut(Config().output, wire2.send).estimate(
        Send("vpe", 6, np.zeros(3), 0.0, 0.0, 0.3, cov(0.1, 0.1), 0, np.ones(3), [0.1] * 9, 50))
    assert [m.get_type() for m in wire2.msgs] == ["VISION_POSITION_ESTIMATE"]


def test_statustext_rate_limited_newest_of_a_topic_wins_no_topic_lost_and_heartbeat():
    wire = Wire()
    events = []
    out = MavlinkOut(Config().replace(output={"statustext_interval_s": 60.0}).output, wire.send,
                     lambda text, level=None: events.append(text))
    out.statustext(SEVERITY_INFO, "companion: VO tracking and a text longer than fifty characters")
    out.statustext(4, "companion: clock rate +-7 ms")   # within the interval: waits
    out.statustext(4, "companion: VO lost (lost)")      # waits behind the clock text
    out.statustext(4, "companion: VO lost (no_attitude)")   # the newest of its topic wins
    out.flush_status()
    texts = [m.text for m in wire.of("STATUSTEXT")]
    assert texts == ["companion: VO tracking and a text longer than fift"]   # 50 characters
    out.flush_status(force=True)
    out.flush_status(force=True)
    out.flush_status(force=True)                          # nothing left: sends nothing
    assert [m.text for m in wire.of("STATUSTEXT")][1:] == ["companion: clock rate +-7 ms",
                                                          "companion: VO lost (no_attitude)"]
    assert wire.of("STATUSTEXT")[1].severity == 4 and out.stats["statustext"] == 3
    assert events == ["STATUSTEXT: companion: VO tracking and a text longer than fift",
                      "STATUSTEXT: companion: clock rate +-7 ms",
                      "STATUSTEXT: companion: VO lost (no_attitude)"]
    wire.up = False                                       # not sent: stays pending
    out.statustext(4, "companion: VO lost (lost)", force=True)
    assert out.stats["statustext"] == 3
    wire.up = True
    out.flush_status(force=True)
    assert wire.of("STATUSTEXT")[-1].text == "companion: VO lost (lost)"
    out0 = MavlinkOut(Config().replace(output={"statustext_interval_s": 0.0}).output, wire.send)
    out0.statustext(4, "a")
    out0.statustext(4, "b")                                # no limit: both sent
    assert [m.text for m in wire.of("STATUSTEXT")][-2:] == ["a", "b"]
    out.heartbeat(active=True)
    out.heartbeat(active=False)
    hb = wire.of("HEARTBEAT")
    assert [m.system_status for m in hb] == [M.MAV_STATE_ACTIVE, M.MAV_STATE_STANDBY]
    assert all(m.type == M.MAV_TYPE_ONBOARD_CONTROLLER and m.autopilot == M.MAV_AUTOPILOT_INVALID for m in hb)
