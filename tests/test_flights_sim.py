"""Scripted trajectories: physically consistent attitude, smoothness, the routes' promises."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry import rotation_ned_body
from sim.flights import G, ROUTES, make_trajectory


@pytest.fixture(scope="module")
def trajs():
    return {r: make_trajectory(r, seed=1, fps=100.0) for r in ROUTES}


@pytest.mark.parametrize("route", list(ROUTES))
def test_specific_force_along_body_minus_z(trajs, route):
    """Finite differences of the sampled positions (independent of the generator's own
    derivatives) give the acceleration; the specific force a - g must point along body -Z."""
    tr = trajs[route]
    dt = 1.0 / 100.0
    acc = (tr.position[2:] - 2 * tr.position[1:-1] + tr.position[:-2]) / dt ** 2
    f = acc - np.array([0.0, 0.0, G])
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    worst = 0.0
    for i in range(0, len(f), 7):
        r, p, y = tr.attitude[i + 1]
        up = rotation_ned_body(r, p, y) @ np.array([0.0, 0.0, -1.0])
        worst = max(worst, math.degrees(math.acos(min(1.0, float(up @ f[i])))))
    assert worst < 0.3, f"{route}: thrust axis off the specific force by {worst:.3f} deg"


@pytest.mark.parametrize("route", list(ROUTES))
def test_smooth(trajs, route):
    tr = trajs[route]
    dt = 1.0 / 100.0
    # C2: velocity from positions matches the generator's velocity; acceleration steps are small
    v_fd = (tr.position[2:] - tr.position[:-2]) / (2 * dt)
    assert np.abs(v_fd - tr.velocity[1:-1]).max() < 0.02
    jerk = np.linalg.norm(np.diff(tr.acceleration, axis=0), axis=1) / dt
    assert jerk.max() < 15.0, f"{route}: jerk {jerk.max():.1f} m/s^3"
    att = np.unwrap(tr.attitude, axis=0)
    rate = np.abs(np.diff(att, axis=0)).max(axis=0) / dt
    assert np.degrees(rate).max() < 90.0, f"{route}: attitude rate {np.degrees(rate)} deg/s"
    # body rates agree with the attitude's change
    r, p, y = tr.attitude[1000]
    R0, R1 = rotation_ned_body(r, p, y), rotation_ned_body(*tr.attitude[1001])
    W = (R0.T @ R1 - R1.T @ R0) / (2 * dt)
    np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], tr.rates[1000], atol=2e-3)


def _tilt(tr):
    return np.degrees(np.abs(tr.attitude[:, :2]).max(axis=0))


def test_route_promises(trajs):
    fig5 = trajs["fig5"]
    alt = -fig5.position[:, 2]
    assert fig5.path_length() >= 1500
    assert abs(alt.min() - 15) < 0.5 and abs(alt.max() - 60) < 0.5
    heading_change = np.abs(np.diff(np.unwrap(fig5.attitude[:, 2]))).sum()
    assert math.degrees(heading_change) > 3 * 360        # turns plus a 3-turn spiral

    fig3 = trajs["fig3"]
    assert 12.0 < _tilt(fig3).max() <= 15.0 and _tilt(fig3).min() > 8.0
    assert np.abs(-fig3.position[:, 2] - 15).max() < 1.5

    t30 = trajs["tilt30"]
    assert 27.0 < _tilt(t30).max() <= 30.0 and _tilt(t30).min() > 15.0

    hov = trajs["hover"]
    assert abs(hov.duration - 60) < 0.1
    h = -hov.position[:, 2]
    assert abs(h[0] - 20) < 0.1 and abs(h[-1] - 30) < 0.1
    assert 4.0 < _tilt(hov).max() <= 5.0
    assert np.linalg.norm(hov.position[:, :2] - hov.position[0, :2], axis=1).max() < 1.0
    yaw = np.degrees(hov.attitude[:, 2] - hov.attitude[0, 2])
    assert 1.0 < np.abs(yaw).max() < 7.0

    sq = trajs["square"]
    assert np.abs(-sq.position[:, 2] - 40).max() < 0.5
    assert 215 < sq.path_length() < 235              # 4 x (40 m + quarter circle of 10 m)
    xy = sq.position[::20, :2]
    diameter = np.linalg.norm(xy[:, None] - xy[None], axis=2).max()
    assert 72 < diameter < 82                         # diagonal of a 60 m square, rounded corners


def test_deterministic_from_seed():
    a = make_trajectory("fig3", seed=4, fps=30)
    b = make_trajectory("fig3", seed=4, fps=30)
    c = make_trajectory("fig3", seed=5, fps=30)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.attitude, b.attitude)
    assert np.abs(a.position[:len(c)] - c.position[:len(a)]).max() > 1.0
    assert np.allclose(np.diff(a.t), 1 / 30)


def test_unknown_route():
    with pytest.raises(ValueError, match="choose one of"):
        make_trajectory("loop-the-loop")
