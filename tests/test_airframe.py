"""JSBSim F450 + our cascaded controller, flown on the TRUE state (no estimator)."""
import functools
import math

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from sim.airframe import F450, CascadedController, nav_from_truth
from sim.missions import Mission, MissionRunner, Waypoint, get_mission, scurve_profile, waypoints_reached


def _fly(mission, t_max=200.0):
    """(mission, runner, t, position, attitude) of a mission (a name or a Mission) flown on the
    truth; cached: the flights are what costs here, several tests read the same one (the key
    made here: lru_cache alone keys ``_fly("urban", t_max=250.0)``, ``_fly("urban", 250.0)``
    and ``_fly("square")`` / ``_fly("square", 200.0)`` apart and flew them twice)."""
    return _fly_cached(mission, float(t_max))


@functools.lru_cache(maxsize=None)
def _fly_cached(mission, t_max):
    m = get_mission(mission) if isinstance(mission, str) else mission
    a = F450()
    c = CascadedController(dt=a.dt)
    r = MissionRunner(m)
    ts, pos, att = [], [], []
    while not r.done and a.t < t_max:
        s = a.state()
        sp, ff, yaw, idle = r.update(a.t, s.position, s.velocity[2])
        a.set_motors(*c.update(nav_from_truth(s), sp, yaw, ff, idle))
        a.step()
        ts.append(s.t), pos.append(s.position), att.append(s.attitude)
    return m, r, np.array(ts), np.array(pos), np.array(att)


def test_mixer_signs_match_body_rates():
    for axis, cmd in enumerate([(0.02, 0, 0), (0, 0.02, 0), (0, 0, 0.05)]):
        a = F450(start_agl=20.0)
        a.set_motors(0.45, *cmd)
        for _ in range(60):
            a.step()
        rates = a.state().rates
        assert rates[axis] > 0.05, (axis, rates)
        others = np.delete(np.abs(rates), axis)
        assert np.all(others < 0.1 * rates[axis]), (axis, rates)


def test_bad_physics_step_is_refused():
    with pytest.raises(ValueError, match="dt"):
        F450(dt=1 / 120)


def test_hover_is_stable_and_accelerometer_reads_gravity():
    a = F450()
    c = CascadedController(dt=a.dt)
    sp = np.array([0.0, 0.0, -10.0])
    f, p = [], []
    for k in range(int(20 / a.dt)):
        s = a.state()
        a.set_motors(*c.update(nav_from_truth(s), sp, 0.0))
        a.step()
        if s.t > 12:
            f.append(s.specific_force), p.append(s.position)
    p, f = np.array(p), np.array(f)
    assert np.max(np.abs(p - sp)) < 0.1
    assert abs(np.mean(f[:, 2]) + 9.81) < 0.05      # hover: accelerometer reads -g on body z
    assert np.max(np.abs(f[:, :2])) < 0.2


def test_square_mission_on_truth_reaches_all_waypoints_and_lands_home():
    m, r, t, pos, att = _fly("square")
    assert r.done
    assert all(waypoints_reached(m, t, pos, radius=1.0))
    assert np.linalg.norm(pos[-1, :2]) < 0.3
    # 40 m cruise altitude held within 1 m along the square's legs
    legs = (t > t[np.argmax(-pos[:, 2] > 39.5)] + 3) & (r.reached[-1][1] > t)
    assert np.max(np.abs(pos[legs, 2] + 40.0)) < 1.0
    # the legs' S-curve (WPNAV_ACCEL 2.5 m/s^2) keeps the tilt near atan(2.5 / g) = 14.3 deg,
    # well below the controller's 25 deg limit that hard stops run into
    assert np.degrees(np.hypot(att[:, 0], att[:, 1])).max() < 17.0


def test_scurve_profile_keeps_its_limits_and_covers_the_leg():
    for L, v in ((60.0, 5.0), (3.0, 5.0), (200.0, 8.0)):
        t, d, sp = scurve_profile(L, v, 2.5, 1.0)
        dt = t[1] - t[0]
        acc = np.diff(sp) / dt
        jerk = np.diff(acc) / dt
        assert d[0] == 0.0 and d[-1] == pytest.approx(L) and np.all(np.diff(d) >= 0)
        assert sp[0] == pytest.approx(0.0) and sp[-1] == pytest.approx(0.0, abs=1e-6)
        assert sp.max() <= v + 1e-9 and np.abs(acc).max() <= 2.5 + 1e-6
        assert np.abs(jerk).max() <= 1.0 + 1e-3
        # distance is the integral of the speed (self-consistent to the 5 ms sampling)
        assert np.sum(0.5 * (sp[1:] + sp[:-1]) * dt) == pytest.approx(L, rel=5e-3)
    t, d, sp = scurve_profile(60.0, 5.0, 2.5, 1.0)
    assert sp.max() == pytest.approx(5.0)                  # a 60 m leg reaches its speed
    assert scurve_profile(3.0, 5.0, 2.5, 1.0)[2].max() < 5.0  # a 3 m leg cannot


def test_urban_route_turns_heading_and_climbs():
    m, r, t, pos, att = _fly("urban", t_max=250.0)
    assert all(waypoints_reached(m, t, pos))
    yaw = np.unwrap(att[:, 2])
    assert np.ptp(yaw) > math.radians(300)            # turns plus the 1.5-turn spiral
    assert -pos[:, 2].min() > 49.0


def test_estimated_duration_follows_the_vehicle_not_the_nominal_speeds():
    """The estimate (the mission's own runner with a point mass obeying the controller's gains
    and limits) against JSBSim flights: within 4 %. The saturated cases are the ones the
    nominal arithmetic gets wrong: legs asked at 8 m/s (the controller flies 5), a 2.5 m/s climb
    (2) and a 2 m/s descent (1.5) -- the map missions (issue 14) ran out of time on them."""
    z = -40.0
    lawn = Mission("lawn", (Waypoint((0.0, 0.0, z), 8.0, hold=2.0), Waypoint((0.0, 120.0, z), 8.0, yaw=None, radius=2.0),
                            Waypoint((40.0, 120.0, z), 8.0, yaw=None, radius=2.0),
                            Waypoint((40.0, 0.0, z), 8.0, hold=2.0, yaw=None)),
                   climb_rate=2.5, land_rate=0.8, land_rate_high=2.0, land_alt_low=10.0,
                   wp_accel=2.5, wp_jerk=1.0)
    for m, t_max in ((get_mission("square"), 200.0), (get_mission("urban"), 250.0),
                     (get_mission("tilt"), 200.0), (lawn, 300.0)):
        _, r, t, _, _ = _fly(m.name if m is not lawn else m, t_max)
        assert r.done, m.name
        est = m.estimated_duration()
        assert abs(est - t[-1]) <= 0.04 * t[-1], (m.name, est, t[-1])
        if m.name in ("tilt", "lawn"):
            assert m.nominal_duration() < 0.85 * t[-1], (m.name, m.nominal_duration(), t[-1])
    assert get_mission("square").estimated_duration(arm_delay=5.0) == pytest.approx(
        get_mission("square").estimated_duration() + 5.0, abs=0.1)
