"""The output policy (companion.core.output) as a pure unit: every time passed in, no socket, no
sleep. The service's wiring of it over real UDP is tested in tests/test_service.py."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import Config
from companion.core.output import (LANDED_STATE_ON_GROUND, SEVERITY_INFO, SEVERITY_WARNING,
                                   OutputPolicy, on_the_ground, resolve_time_base,
                                   sanitize_covariance, select_covariance, usec_for)
from companion.core.types import Attitude, Estimate, Status

NAN3 = np.full(3, np.nan)
ATT = Attitude(0.02, -0.01, 0.3)


def cov_diag(sx, sy, sz, sa=0.02):
    c = np.zeros(21)
    c[0], c[6], c[11] = sx * sx, sy * sy, sz * sz
    c[15] = c[18] = c[20] = sa * sa
    return c


def estimate(t, *, status=Status.OK, x=None, cov=None, reset=0, vel=(1.0, 0.0, 0.0), parts=None,
             yaw=0.5, inlier_ratio=0.8, message=""):
    """A VO result like the service tests' stand-in: x = t (moving north at 1 m/s), y = 2,
    z = -20, sigma 0.3 / 0.3 / 0.4 m."""
    if not status.has_position:
        return Estimate(t, NAN3, math.nan, np.full(21, np.nan), status, message=message)
    pos = np.array([t if x is None else x, 2.0, -20.0])
    return Estimate(t, pos, yaw, cov_diag(0.3, 0.3, 0.4) if cov is None else cov, status,
                    features=800, threshold=400.0, inliers=300, inlier_ratio=inlier_ratio,
                    reset_counter=reset, velocity=None if vel is None else np.array(vel, float),
                    variance_parts=parts or {}, message=message)


def policy(**output):
    """An OutputPolicy on the companion's clock (time base 'companion': usec = t_local)."""
    output.setdefault("time_base", "companion")
    return OutputPolicy.from_config(Config().replace(output=output))


def step(p, est, t, **kw):
    """One result captured at t, handled at t + 10 ms."""
    kw.setdefault("attitude", ATT)
    kw.setdefault("altitude", 20.0)
    return p.on_estimate(est, now=t + 0.01, t_local=t, t_ap=kw.pop("t_ap", None), **kw)


def frames(t0, n, fps=30.0):
    return [t0 + i / fps for i in range(n)]


# --------------------------------------------------------------------------- covariance
def test_sanitize_covariance():
    c, rep = sanitize_covariance(cov_diag(0.01, 0.3, 0.3), 30.0, 1.5, 0.05, 2.0)
    assert not rep and c[0] == pytest.approx(0.05 ** 2) and c[6] == pytest.approx(0.09)
    c, rep = sanitize_covariance(None, 30.0, 1.5, 0.05, 2.0)
    assert rep and c[0] == pytest.approx(4 + (30 * math.radians(1.5)) ** 2) and all(map(math.isfinite, c))
    bad = cov_diag(0.3, 0.3, 0.3)
    bad[6] = -1.0
    c, rep = sanitize_covariance(bad, 10.0, 1.5, 0.05, 2.0)
    assert rep and c[6] > 0


def test_select_covariance_drops_the_parts_the_mode_leaves_out():
    cov = cov_diag(math.sqrt(5.0), math.sqrt(5.0), 0.4)
    parts = dict(hold=4.0, chain=0.3, rel=0.01, tilt=0.69)
    want = {"absolute": 5.0, "no-hold": 1.0, "local": 0.7, "fit": 0.01}
    for mode, v in want.items():
        c = select_covariance(cov, parts, mode)
        assert c[0] == pytest.approx(v) and c[6] == pytest.approx(v), mode
        assert c[11] == pytest.approx(0.16) and c[15] == pytest.approx(cov[15])
    assert np.array_equal(select_covariance(cov, {}, "local"), cov)       # not our VO: as is
    with pytest.raises(ValueError, match="vision_covariance"):
        select_covariance(cov, parts, "relative")


def test_the_covariance_sent_is_the_vos_floored_and_never_nan():
    p = policy()
    d = step(p, estimate(1.0), 1.0)
    assert d.sent == "vpe" and d.send.covariance[0] == pytest.approx(0.09)
    assert d.send.covariance[11] == pytest.approx(0.16) and d.variances == pytest.approx([0.09, 0.09, 0.16])
    d = step(p, estimate(1.1, cov=cov_diag(0.01, 0.01, 0.4)), 1.1)         # below min_sigma_m
    assert d.send.covariance[0] == pytest.approx(0.05 ** 2)
    # NaN covariance (every other frame): the conservative fallback, counted, warned at 1, 10, ...
    want = 2.0 ** 2 + (20.0 * math.radians(1.5)) ** 2
    warned = []
    for i, t in enumerate(frames(2.0, 24)):
        d = step(p, estimate(t, cov=np.full(21, np.nan) if i % 2 else None), t)
        assert all(math.isfinite(c) for c in d.send.covariance)
        if i % 2:
            assert d.send.covariance[0] == pytest.approx(want, rel=1e-6)
        warned += d.warnings
    assert p.stats["cov_replaced"] == 12
    assert len(warned) == 2 and "(1 times)" in warned[0] and "(10 times)" in warned[1]


def test_vision_covariance_local_sends_the_local_part_absolute_stays_in_the_estimate():
    """[output] vision_covariance = 'local': x/y variance = the Estimate's minus its hold and chain
    parts (z and angles as the VO's); the default, 'absolute', the Estimate's."""
    parts = dict(hold=3.5, chain=0.3, rel=0.01, tilt=0.19)
    for mode, v in (("local", 0.2), ("absolute", 4.0)):
        p = policy(vision_covariance=mode) if mode != "absolute" else policy()
        est = estimate(1.0, cov=cov_diag(2.0, 2.0, 0.4), parts=parts)
        c = step(p, est, 1.0).send.covariance
        assert c[0] == pytest.approx(v) and c[6] == pytest.approx(v) and c[11] == pytest.approx(0.16), mode
        assert est.covariance[0] == pytest.approx(4.0)                     # the Estimate's unchanged


def test_vo_variance_parts_sum_to_its_covariance_and_carry_the_hold():
    """The real VO: held below min_altitude_m the pose gets hold_sigma_m^2 as "hold"; the parts
    add up to covariance[0] while held and after take-off (synthetic textured frames)."""
    import cv2
    from companion.core.odometry import VisualOdometry
    cfg = Config()
    vo = VisualOdometry(cfg)
    w, h = cfg.camera.width, cfg.camera.height
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (h + 64, w + 64)).astype(np.uint8), (0, 0), 2.0)
    att = Attitude(0.0, 0.0, 0.0)
    est = vo.process(tex[:h, :w], 1.0, att, 1.0)                      # 1 m: held
    p = est.variance_parts
    assert p["held"] == pytest.approx(cfg.odometry.low_altitude.hold_sigma_m ** 2) and p["hold"] == 0.0
    assert sum(p.values()) == pytest.approx(est.covariance[0], rel=1e-9)
    for k in range(1, 6):                                              # above: tracked
        est = vo.process(tex[k:k + h, 2 * k:2 * k + w], 1.0 + 0.1 * k, att, 20.0)
    p = est.variance_parts
    assert est.status.has_position and p["hold"] == pytest.approx(cfg.odometry.low_altitude.hold_sigma_m ** 2)
    assert "held" not in p
    # while held the hold's variance is sent in every mode (the vehicle may drift meanwhile)
    held = vo.process(tex[:h, :w], 2.0, att, 1.0)
    assert select_covariance(held.covariance, held.variance_parts, "no-hold")[0] == pytest.approx(
        held.covariance[0] - cfg.odometry.low_altitude.hold_sigma_m ** 2)
    assert held.variance_parts["hold"] == pytest.approx(cfg.odometry.low_altitude.hold_sigma_m ** 2)
    assert sum(p.values()) == pytest.approx(est.covariance[0], rel=1e-9)
    assert p["tilt"] > 0 and p["rel"] > 0


def test_cov_rate_ref_scales_the_sent_variance_with_the_frame_rate():
    """[output] cov_rate_ref_hz = 10 at 30 frames/s: the position block sent is 3x the VO's (the
    EKF then gets the information of 10 independent estimates per second); at 10 frames/s or
    below: x 1; off: as is."""
    p = policy(cov_rate_ref_hz=10.0)
    sent = [step(p, estimate(t), t).send.covariance for t in frames(1.0, 10)]
    assert sent[0][0] == pytest.approx(0.09)                        # rate not known yet
    assert p.cov_rate_factor() == pytest.approx(3.0)
    for c in sent[4:]:
        assert c[0] == pytest.approx(0.27) and c[6] == pytest.approx(0.27) and c[11] == pytest.approx(0.48)
        assert c[15] == pytest.approx(0.02 ** 2)                    # angles unchanged
    slow = policy(cov_rate_ref_hz=10.0)
    c = [step(slow, estimate(t), t).send.covariance for t in frames(1.0, 10, fps=5.0)][-1]
    assert slow.cov_rate_factor() == 1.0 and c[0] == pytest.approx(0.09)
    off = policy()
    c = [step(off, estimate(t), t).send.covariance for t in frames(1.0, 10)][-1]
    assert off.cov_rate_factor() == 1.0 and c[0] == pytest.approx(0.09)


# --------------------------------------------------------------------------- lost, jump, reset
def test_lost_is_silent_then_regained_with_statustext_and_reset_on_jump():
    p = policy(statustext_interval_s=0.0)
    texts, events = [], []

    def run(t, est):
        d = step(p, est, t)
        texts.append(d.statustext)
        events.extend(d.events)
        return d
    before = [run(t, estimate(t)) for t in frames(1.0, 30)]
    lost = [run(t, estimate(t, status=Status.LOST, message="12 inliers")) for t in frames(2.0, 21)]
    after = [run(t, estimate(t, x=t + 50.0)) for t in frames(2.7, 30)]      # 50 m away, no VO reset
    assert all(d.sent == "vpe" for d in before + after)
    assert all(d.send is None and d.sent is None and not d.has_position for d in lost)  # silent
    assert lost[0].reason == "" and p.last_reason == "12 inliers"
    assert p.stats["vpe_declined"] == 21
    # the jump came with a reset_counter increment, never a silent jump
    assert {d.send.reset_counter for d in before} == {0}
    assert {d.send.reset_counter for d in after} == {1}
    assert p.stats["jump_resets"] == 1
    assert [e for e in events if "jumped" in e[1]][0][0] == "warning"
    # STATUSTEXT on each change only: tracking, lost, regained
    said = [s for s in texts if s is not None]
    assert said == [(SEVERITY_INFO, "companion: VO tracking"),
                    (SEVERITY_WARNING, "companion: VO lost (lost)"),
                    (SEVERITY_INFO, "companion: VO regained")]
    assert any(level == "warning" and "VO lost: lost: 12 inliers" in text for level, text in events)


def test_a_small_step_or_a_vo_reset_is_not_a_jump():
    p = policy()
    for t in frames(1.0, 10):
        step(p, estimate(t), t)
    d = step(p, estimate(1.4, x=1.4 + 4.0), 1.4)                   # 4 m < jump_m = 5 m
    assert d.send.reset_counter == 0
    d = step(p, estimate(1.5, x=100.0, reset=1), 1.5)              # the VO says it reset
    assert d.send.reset_counter == 1 and p.stats["jump_resets"] == 0
    # the prediction follows the velocity: 1 m/s for 0.5 s gap is no jump
    d = step(p, estimate(2.0, x=100.5, reset=1), 2.0)
    assert d.send.reset_counter == 1 and p.stats["jump_resets"] == 0


def test_inflate_option_sends_last_position_with_huge_covariance():
    p = policy(when_lost="inflate", lost_sigma_m=50.0)
    d = step(p, estimate(0.5, status=Status.LOST), 0.5)           # nothing good yet: nothing
    assert d.send is None and p.stats["vpe_declined"] == 1
    good = [step(p, estimate(t), t) for t in frames(1.0, 30)]
    att2 = Attitude(0.1, 0.05, 0.3)
    inflated = [step(p, estimate(t, status=Status.LOST), t, attitude=att2) for t in frames(2.0, 30)]
    last = good[-1].send
    for d in inflated:
        s = d.send
        assert d.sent == "inflated" and s.kind == "inflated" and not d.has_position
        assert s.covariance[0] == s.covariance[6] == s.covariance[11] == pytest.approx(2500.0)
        assert all(s.covariance[i] == 0.0 for i in (1, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14))
        assert s.covariance[15] == last.covariance[15]
        assert np.array_equal(s.position, last.position) and s.yaw == last.yaw    # a repeat
        assert s.reset_counter == last.reset_counter and s.velocity is None and s.quality == 0
        assert (s.roll, s.pitch) == (0.1, 0.05)                   # the frame's attitude ...
        assert d.variances == [2500.0] * 3
    d = step(p, estimate(3.1, status=Status.NO_ATTITUDE), 3.1, attitude=None)
    assert (d.send.roll, d.send.pitch) == (ATT.roll, ATT.pitch)    # ... or the last good's
    assert p.stats["vpe_inflated"] == 31
    usecs = [d.send.usec for d in good + inflated]
    assert usecs == sorted(usecs)


def test_autopilot_reboot_bumps_reset_counter_and_accepts_the_new_clock():
    p = policy(time_base="autopilot", when_lost="inflate")
    for t in frames(1.0, 10):
        d = step(p, estimate(t), t, t_ap=t + 300.0)
    assert d.send.usec == round((1.3 + 300.0) * 1e6) and d.send.reset_counter == 0
    p.on_reboot()
    d = step(p, estimate(1.4, status=Status.LOST), 1.4, t_ap=0.4)   # last good forgotten
    assert d.send is None
    d = step(p, estimate(1.5), 1.5, t_ap=0.5)                      # boot time went back: sent
    assert d.sent == "vpe" and d.send.usec == 500000 and d.send.reset_counter == 1


def test_timestamps_never_go_back():
    p = policy()
    assert step(p, estimate(1.0), 1.0).sent == "vpe"
    d = step(p, estimate(1.0), 1.0)                                # the same capture time again
    assert d.send is None and d.sent is None and d.has_position and p.stats["out_of_order"] == 1
    assert step(p, estimate(0.9), 0.9).sent is None and p.stats["out_of_order"] == 2
    assert step(p, estimate(1.1), 1.1).sent == "vpe"


def test_time_base():
    assert resolve_time_base("auto", "ardupilot") == "autopilot"
    assert resolve_time_base("auto", "px4") == "companion"
    assert resolve_time_base("autopilot", "px4") == "autopilot"
    assert usec_for("companion", 12.3456789, None) == 12345679
    assert usec_for("autopilot", 12.3, 5.25) == 5250000
    assert usec_for("autopilot", 12.3, None) is None and usec_for("autopilot", 12.3, -0.1) is None
    assert OutputPolicy.from_config(Config().replace(mavlink={"autopilot": "px4"})).time_base == "companion"
    assert OutputPolicy.from_config(Config()).time_base == "autopilot"
    p = policy(time_base="autopilot")
    d = step(p, estimate(1.0), 1.0, t_ap=None)                     # not mapped yet: nothing
    assert d.send is None and not d.has_position
    assert d.reason == "no clock mapping to the autopilot for the timestamp"
    d = step(p, estimate(1.1), 1.1, t_ap=7.5)
    assert d.sent == "vpe" and d.send.usec == 7500000


def test_what_is_sent_with_a_position():
    p = policy()
    d = step(p, estimate(1.0), 1.0)
    s = d.send
    assert s.kind == "vpe" and s.usec == 1000000 and list(s.position) == [1.0, 2.0, -20.0]
    assert (s.roll, s.pitch, s.yaw) == (ATT.roll, ATT.pitch, 0.5) and s.quality == 80
    assert list(s.velocity) == [1.0, 0.0, 0.0]
    vv = 2.0 * 0.16                                               # 2 x the largest position variance
    assert s.velocity_covariance == pytest.approx([vv, 0, 0, 0, vv, 0, 0, 0, vv])
    assert d.position == [1.0, 2.0, -20.0] and d.has_position and d.reason == ""
    s = step(p, estimate(1.1, vel=(np.nan, 0, 0), inlier_ratio=math.nan), 1.1).send
    assert s.velocity is None and all(math.isnan(v) for v in s.velocity_covariance) and s.quality == 0
    s = step(p, estimate(1.2, inlier_ratio=1.7), 1.2, attitude=None).send
    assert s.quality == 100 and (s.roll, s.pitch) == (0.0, 0.0)
    # a position that is not finite, or no yaw, is no position
    bad = estimate(1.3)
    bad.position[1] = np.inf
    d = step(p, bad, 1.3)
    assert d.send is None and not d.has_position and d.position == [None] * 3
    d = step(p, estimate(1.4, yaw=math.nan), 1.4)
    assert d.send is None and p.stats["vpe_declined"] == 2


# --------------------------------------------------------------------------- landed hold
def test_on_the_ground_needs_a_fresh_report():
    assert on_the_ground(False, 10.0, None, -1e9, 12.0, 3.0)                 # disarmed
    assert not on_the_ground(False, 10.0, None, -1e9, 13.5, 3.0)             # ... stale: unknown
    assert not on_the_ground(None, -1e9, None, -1e9, 0.0, 3.0)               # never reported
    assert on_the_ground(True, 10.0, LANDED_STATE_ON_GROUND, 11.0, 12.0, 3.0)  # armed, on the ground
    assert not on_the_ground(True, 10.0, LANDED_STATE_ON_GROUND, 8.0, 12.0, 3.0)   # stale
    assert not on_the_ground(True, 10.0, 2, 11.0, 12.0, 3.0)                 # in the air


def test_landed_hold_sends_the_held_pose_while_disarmed_or_on_the_ground():
    """[output] landed_hold: while the autopilot says disarmed or on the ground the held pose (the
    origin before any VO position, then the last one) goes out with landed_sigma_m, whatever the
    VO has; in the air, the VO's. (Without the settling from the sigma last sent:
    tests/test_near_ground.py.)"""
    p = policy(landed_sigma_m=0.07, landed_settle_mps=0.0)
    out = []

    def run(ts, on_ground, status=Status.OK):
        ds = [step(p, estimate(t, status=status), t, on_ground=on_ground, attitude_yaw=0.3) for t in ts]
        out.extend(ds)
        return ds
    boot = run(frames(0.0, 20), True, Status.BAD_ALTITUDE)          # disarmed, below the range
    boot += run(frames(0.7, 20), True)                              # the VO has a position: held still
    fly = run(frames(1.5, 45), False)
    landed = run(frames(3.0, 30), True)
    landed += run(frames(4.0, 10), True, Status.BAD_ALTITUDE)
    v = 0.07 ** 2
    for d in boot:                                                  # the origin, ATTITUDE's yaw
        s = d.send
        assert d.sent == "landed" and s.kind == "landed" and not d.has_position
        assert list(s.position) == [0.0, 0.0, 0.0] and s.yaw == 0.3 and s.reset_counter == 0
        assert s.covariance[0] == s.covariance[6] == s.covariance[11] == pytest.approx(v)
        assert s.covariance[15] == pytest.approx(math.radians(1.5) ** 2) and s.velocity is None
        assert d.variances == [v] * 3 and d.position == [0.0, 0.0, 0.0]
        assert d.reason == "landed: held pose sent"
    assert all(d.sent == "vpe" and d.send.covariance[0] == pytest.approx(0.09) for d in fly)
    last = fly[-1].send
    for d in landed:                                               # the last VO position, not newer ones
        assert d.sent == "landed" and np.array_equal(d.send.position, last.position)
        assert d.send.yaw == last.yaw and d.send.covariance[0] == pytest.approx(v)
    assert p.stats["vpe_landed"] == len(boot) + len(landed)
    assert p.stats["vpe_sent"] == len(fly)
    held = [e for d in out for e in d.events if "holding the pose" in e[1]]
    assert len(held) == 2 and "[0.0, 0.0, 0.0]" in held[0][1] and "sigma 0.07 m" in held[0][1]
    usecs = [d.send.usec for d in out]
    assert usecs == sorted(usecs)
    # off: the VO's estimates also on the ground
    off = policy(landed_hold=False)
    ds = [step(off, estimate(t), t, on_ground=True) for t in frames(0.0, 20)]
    assert all(d.sent == "vpe" and d.send.covariance[0] == pytest.approx(0.09) for d in ds)


def test_the_landed_hold_before_any_vo_pose_carries_the_autopilots_yaw_as_it_is_now():
    """Before the VO has a heading the held origin goes out with the autopilot's yaw of each
    message (not 0 before the first ATTITUDE, nor the first one frozen): an autopilot that fuses
    our yaw (PX4 EKF2_EV_CTRL yaw) must not be pulled to another heading on the ground."""
    p = policy(landed_settle_mps=0.0)
    yaws = [float("nan")] * 3 + [0.3] * 5 + [0.35] * 5          # no ATTITUDE yet, then a slow turn
    ds = [step(p, estimate(t, status=Status.BAD_ALTITUDE), t, on_ground=True, attitude_yaw=y)
          for t, y in zip(frames(0.0, len(yaws)), yaws)]
    sent = [d.send.yaw for d in ds]
    assert sent[:3] == [0.0] * 3 and sent[3:8] == [0.3] * 5 and sent[8:] == [0.35] * 5


# --------------------------------------------------------------------------- fill
def _run_fill(p, results, until, latency_s=0.012, on_estimate_kw=None):
    """The service's fill loop in simulated time: results (capture times, handled 10 ms later)
    and fill() asked every 1/240 s. Returns the sends in order."""
    sends = []
    events = sorted([(t + 0.01, "est", t) for t in results] +
                    [(k / 240.0, "fill", None) for k in range(int(until * 240))])
    for now, kind, t in events:
        if kind == "est":
            d = p.on_estimate(estimate(t), now=now, t_local=t, t_ap=None, attitude=ATT,
                              altitude=20.0, **(on_estimate_kw or {}))
            if d.send is not None:
                sends.append(d.send)
        else:
            s = p.fill(now, latency_s)
            if s is not None:
                sends.append(s)
    return sends


def test_extrapolated_fill_keeps_the_rate_when_frames_are_slow():
    """[output] fill = 'extrapolate' with results at 10 Hz: the sends keep rate_hz (30 Hz), the
    extrapolated ones move with the velocity (1 m/s north) and their variance grows; at most
    hold_s after the last result."""
    p = policy(fill="extrapolate", hold_s=0.3, rate_hz=30.0)
    sends = _run_fill(p, frames(1.0, 20, fps=10.0), until=4.0)
    in_flow = [s for s in sends if 1.5 <= s.usec / 1e6 <= 2.9]
    assert 25.0 <= len(in_flow) / 1.4 <= 35.0
    assert p.stats["vpe_fill"] > p.stats["vpe_sent"]
    usecs = [s.usec for s in sends]
    assert usecs == sorted(usecs) and len(set(usecs)) == len(usecs)
    for s in sends:                                  # x = t: the VO's and the extrapolated alike
        assert s.position[0] == pytest.approx(s.usec / 1e6, abs=1e-6)
    fills = [s for s in sends if s.kind == "fill"]
    assert all(s.covariance[0] > 0.09 and s.velocity is not None for s in fills)
    grow = [(s.usec, s.covariance[0]) for s in fills]
    # the variance grows with the time since the result it extrapolates
    assert any(b[1] > a[1] for a, b in zip(grow, grow[1:]) if b[0] - a[0] < 40000)
    # results stop at 2.9 s: fills until ~hold_s after the last one, then nothing
    assert max(s.usec for s in fills) / 1e6 <= 2.9 + 0.3 + 1e-6
    assert max(s.usec for s in fills) / 1e6 > 2.9 + 0.2


def test_fill_off_lost_or_unmapped_sends_nothing():
    off = policy()
    _run_fill(off, frames(1.0, 10, fps=10.0), until=2.0)
    assert off.stats["vpe_fill"] == 0
    p = policy(fill="extrapolate")
    step(p, estimate(1.0), 1.0)
    step(p, estimate(1.1, status=Status.LOST), 1.1)
    assert p.fill(1.15, 0.0) is None                                 # lost: nothing
    ap = policy(fill="extrapolate", time_base="autopilot")
    step(ap, estimate(1.0), 1.0, t_ap=101.0)
    assert ap.fill(1.06, 0.0) is None                                # no clock mapping
    s = ap.fill(1.07, 0.0, t_ap_of=lambda t: t + 100.0)
    assert s.kind == "fill" and s.usec == round(101.07 * 1e6)


def test_a_real_estimate_stamped_before_the_last_fill_is_dropped():
    """Fills are stamped now - latency; a real estimate whose capture time is not after the last
    fill's stamp (a VO result later than that latency) is not sent: counted out_of_order."""
    p = policy(fill="extrapolate", rate_hz=30.0)
    step(p, estimate(1.0), 1.0)
    s = p.fill(1.06, 0.0)
    assert s.kind == "fill" and s.usec == 1060000
    d = step(p, estimate(1.05), 1.05)
    assert d.send is None and d.has_position and p.stats["out_of_order"] == 1


def test_the_policy_keys_live_in_output_and_the_old_place_says_so(tmp_path):
    from companion.config import ConfigError, load_config
    cfg = load_config(overrides={"output": {"landed_hold": False, "landed_sigma_m": 0.2,
                                            "vision_covariance": "no-hold", "cov_rate_ref_hz": 10.0}})
    p = OutputPolicy.from_config(cfg)
    assert (p.oc.landed_hold, p.oc.landed_sigma_m, p.oc.vision_covariance, p.oc.cov_rate_ref_hz) == \
        (False, 0.2, "no-hold", 10.0)
    f = tmp_path / "old.toml"
    f.write_text('[mavlink]\nlanded_hold = false\nvision_covariance = "local"\n')
    with pytest.raises(ConfigError) as e:
        load_config(f)
    msg = str(e.value)
    assert "[mavlink] landed_hold was renamed: write it as landed_hold in [output]" in msg
    assert "[mavlink] vision_covariance was renamed: write it as vision_covariance in [output]" in msg
    with pytest.raises(ConfigError, match=r"cov_rate_ref_hz was renamed: write it as cov_rate_ref_hz in \[output\]"):
        Config().replace(mavlink={"cov_rate_ref_hz": 10.0})
