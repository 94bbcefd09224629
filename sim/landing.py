"""PX4's multicopter land detector, simplified, for the autopilot stand-in in PX4 mode.

PX4 (``src/modules/land_detector/MulticopterLandDetector.cpp``, read in its source) goes through
three states, each a hysteresis that turns true only after its condition has held for
LNDMC_TRIG_TIME / 3 (three times that while a rangefinder is fitted but reads out of range, as on
the ground below its minimum) and false at once:

* **ground contact** -- low thrust while a descent is commanded (or already landed), no vertical movement (the EKF's
  |vz| below min(LNDMC_Z_VEL_MAX, 0.45 MPC_LAND_SPEED)) and no horizontal movement (the EKF's
  |v_xy| below LNDMC_XY_VEL_MAX, checked only while its horizontal velocity is valid);
* **maybe landed** -- ground contact and no rotation (roll/pitch rate below LNDMC_ROT_MAX);
* **landed** -- maybe landed.

Disarmed counts as landed. The commander disarms COM_DISARM_LAND after a landing. Because the
detector reads the EKF's velocities, what the vision does to the EKF near the ground shows in it:
a vision position that makes the EKF jump on the ground reads as movement, i.e. a take-off.

Simplifications: PX4 compares the thrust with MPC_THR_MIN and MPC_THR_HOVER (or its hover-thrust
estimate); here "low thrust" is the collective below ``low_thrust`` times its mean over the
flight's level legs (the stand-in's hover-thrust estimate), for maybe-landed as for ground
contact. PX4's position controller (``limit_thrust_during_landing``) zeroes the horizontal thrust
on ground contact and all thrust once maybe-landed; the stand-in's controller does the same
(:attr:`LandDetector.ground_contact`: level, :attr:`LandDetector.maybe_landed`: idle).
No free-fall or ground-effect states. Pure: time is passed in (s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LandDetectorParams", "LandDetector"]


@dataclass(frozen=True)
class LandDetectorParams:
    trig_time_s: float = 1.0           # LNDMC_TRIG_TIME (all three stages)
    z_vel_max: float = 0.25            # LNDMC_Z_VEL_MAX, m/s
    xy_vel_max: float = 1.5            # LNDMC_XY_VEL_MAX, m/s
    rot_max_deg: float = 20.0          # LNDMC_ROT_MAX, deg/s
    land_speed: float = 0.7            # MPC_LAND_SPEED, m/s
    low_thrust: float = 0.8            # collective / hover collective below which thrust is "low"
    disarm_after_s: float = 2.0        # COM_DISARM_LAND


class _Hysteresis:
    """True only after the condition held for ``delay`` s; false at once."""

    def __init__(self, state: bool = True):
        self.state = state
        self._since: float | None = None

    def update(self, cond: bool, t: float, delay: float) -> bool:
        if not cond:
            self.state, self._since = False, None
        elif not self.state:
            if self._since is None:
                self._since = t
            if t - self._since >= delay - 1e-9:
                self.state = True
        return self.state


class LandDetector:
    """:meth:`update` once per physics step -> landed (bool). ``landings`` / ``takeoffs`` count the
    armed transitions (a normal flight: 1 / 1); :attr:`disarm` turns true ``disarm_after_s``
    after a landing in a commanded descent."""

    def __init__(self, params: LandDetectorParams = LandDetectorParams(), hover0: float = 0.5):
        self.p = params
        self.hover0 = hover0            # the hover collective before any level flight (MPC_THR_HOVER)
        self._contact = _Hysteresis(True)
        self._maybe = _Hysteresis(True)
        self._landed = _Hysteresis(True)
        self.landed = True
        self.landings = 0
        self.takeoffs = 0
        self.events: list[tuple[float, str]] = []   # (t, 'takeoff' | 'landed')
        self._hover_sum = 0.0
        self._hover_n = 0
        self._landed_since: float | None = None
        self.disarm = False

    def learn_hover(self, collective: float) -> None:
        """One collective sample in level unaccelerated flight (the hover-thrust estimate)."""
        self._hover_sum += float(collective)
        self._hover_n += 1

    @property
    def ground_contact(self) -> bool:
        """PX4's position controller zeroes the horizontal thrust from here on."""
        return self._contact.state

    @property
    def maybe_landed(self) -> bool:
        """PX4's position controller zeroes the thrust from here on (the vehicle sits down)."""
        return self._maybe.state

    @property
    def hover(self) -> float:
        return self._hover_sum / self._hover_n if self._hover_n else self.hover0

    def update(self, t: float, armed: bool, collective: float, descending: bool, vel, vel_xy_valid: bool,
               rates, range_valid: bool | None) -> bool:
        """``vel``: the EKF's NED velocity (m/s); ``rates``: body rates (rad/s); ``descending``: a
        descent is commanded (the land phase); ``range_valid``: the rangefinder's reading is in
        range (None: no rangefinder)."""
        p = self.p
        factor = 3.0 if range_valid is False else 1.0
        delay = p.trig_time_s / 3.0 * factor
        if not armed:                       # disarmed = landed
            self._contact.state = self._maybe.state = self._landed.state = True
            landed_now = True
        else:
            low = collective <= p.low_thrust * self.hover
            vz_max = min(0.45 * max(p.land_speed, 0.1), p.z_vel_max)
            if self._landed_since is not None and t - self._landed_since < 2.0:
                vz_max = p.z_vel_max * 2.5      # wider right after landing (PX4: LAND_PHASE_TIME)
            v = np.asarray(vel, float)
            vertical = abs(float(v[2])) > vz_max
            horizontal = vel_xy_valid and math.hypot(float(v[0]), float(v[1])) > p.xy_vel_max
            # a commanded descent is needed to get ground contact, not to keep it
            descent_ok = descending or self._maybe.state or self._landed.state
            contact = self._contact.update(low and descent_ok and not vertical and not horizontal, t, delay)
            w = np.asarray(rates, float)
            still = math.hypot(float(w[0]), float(w[1])) <= math.radians(p.rot_max_deg)
            maybe = self._maybe.update(contact and low and still, t, delay)
            landed_now = self._landed.update(maybe, t, delay)
        if armed and landed_now != self.landed:
            if landed_now:
                self.landings += 1
                self.events.append((round(t, 3), "landed"))
            else:
                self.takeoffs += 1
                self.events.append((round(t, 3), "takeoff"))
        if landed_now and armed:
            if self._landed_since is None:
                self._landed_since = t
            self.disarm = descending and t - self._landed_since >= p.disarm_after_s
        else:
            self._landed_since = None
            self.disarm = False
        self.landed = landed_now
        return landed_now
