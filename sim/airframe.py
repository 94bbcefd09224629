"""The simulated airframe: JSBSim's bundled F450 quadcopter, and our cascaded flight controller.

Frames (see :mod:`companion.core.geometry`): local NED in metres with the origin on the ground below
the start point (flat-earth projection of JSBSim's geodetic position around the start; good to
millimetres over the few hundred metres a mission covers), body FRD, Z-Y-X Euler angles in rad.

The F450 model is JSBSim's ``F450`` (release ALPHA). Its FCS has a rate loop (``fcs/ScasEngage``)
with a pilot-rate range of only 0.75 rad/s and a yaw loop that reads a sensor property; we keep
the SCAS off and drive the four ESCs through the FCS's own external inputs
``fcs/cmd{FR,AL,FL,AR}_ext_nd`` added to ``fcs/throttle-cmd-norm``, with the model's mixer signs.
So the physics (motors, props, inertia, drag, gear) is JSBSim's; the rate, attitude, velocity and
position loops are ours (:class:`CascadedController`). The model diverges at dt = 1/120 s and is
stable at 0.002-0.004 s: the default physics rate is 400 Hz.
"""
from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass

import numpy as np

from companion.core.geometry import rotation_ned_body, wrap_pi

__all__ = ["TrueState", "F450", "ControllerGains", "CascadedController", "NavState", "nav_from_truth",
           "JsbsimBody", "quiet_fds"]

FT = 0.3048
G = 9.80665
_A_WGS84 = 6378137.0
_E2_WGS84 = 6.69437999014e-3


@dataclass
class TrueState:
    """The true vehicle state at sim time ``t`` (s).

    position, velocity: (3,) NED m, m/s. attitude: (roll, pitch, yaw) rad. rates: (3,) body FRD
    rad/s. specific_force: (3,) body FRD m/s^2 (what an ideal accelerometer reads; -g on z in
    hover). agl: height of the body origin above the flat ground plane z = 0, m. on_ground: gear
    weight-on-wheels.
    """
    t: float
    position: np.ndarray
    velocity: np.ndarray
    attitude: tuple
    rates: np.ndarray
    specific_force: np.ndarray
    on_ground: bool

    @property
    def R_nb(self) -> np.ndarray:
        return rotation_ned_body(*self.attitude)


@contextlib.contextmanager
def quiet_fds():
    """Silence JSBSim's C++ start-up chatter on fds 1 and 2 ("Failed to tie property ...")."""
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved + [null]:
            os.close(fd)


class JsbsimBody:
    """What the JSBSim airframes share: loading a bundled model at the start point
    (:meth:`_load`), the initial conditions (:meth:`_run_ic`), the local NED origin at the start
    (flat-earth projection of the geodetic position), the ground height under the vehicle, the
    step and the TrueState. Subclasses call :meth:`_load`, set their own initial conditions, then
    :meth:`_run_ic` and :meth:`_set_origin`, and set ``t``."""

    LAT0 = 44.725801
    LON0 = -93.075866

    def _load(self, model: str, dt: float, hint: str = "") -> None:
        """The bundled JSBSim ``model`` at physics step ``dt`` (s), placed at (LAT0, LON0) over
        flat ground at elevation 0; ``hint`` is added to the error if it does not load."""
        import jsbsim
        with quiet_fds():
            fdm = jsbsim.FGFDMExec(None)
            fdm.set_debug_level(0)
            if not fdm.load_model(model):
                raise RuntimeError(f"JSBSim could not load the bundled {model!r} model{hint}")
        self.fdm = fdm
        self.model = model
        self.dt = dt
        fdm.set_dt(dt)
        fdm["ic/lat-geod-deg"] = self.LAT0
        fdm["ic/long-gc-deg"] = self.LON0
        fdm["ic/terrain-elevation-ft"] = 0.0

    def _run_ic(self) -> None:
        with quiet_fds():
            if not self.fdm.run_ic():
                raise RuntimeError(f"JSBSim {self.model}: run_ic failed")

    def _set_origin(self) -> None:
        fdm = self.fdm
        lat0 = math.radians(fdm["position/lat-geod-deg"])
        self._lat0 = lat0
        self._lon0 = math.radians(fdm["position/long-gc-deg"])
        s2 = math.sin(lat0) ** 2
        self._rn = _A_WGS84 * (1 - _E2_WGS84) / (1 - _E2_WGS84 * s2) ** 1.5   # meridian radius
        self._re = _A_WGS84 / math.sqrt(1 - _E2_WGS84 * s2) * math.cos(lat0)  # parallel radius
        self._h0 = fdm["position/terrain-elevation-asl-ft"] * FT

    def set_ground_height(self, h: float) -> None:
        """Height (m, up) of the ground under the vehicle relative to the start point's ground,
        so the gear (and the altitude above ground) meets the terrain's relief (JSBSim's terrain
        is otherwise flat)."""
        self.fdm["position/terrain-elevation-asl-ft"] = (self._h0 + float(h)) / FT

    def step(self) -> None:
        self.fdm.run()
        self.t += self.dt

    def state(self) -> TrueState:
        f = self.fdm
        lat = math.radians(f["position/lat-geod-deg"])
        lon = math.radians(f["position/long-gc-deg"])
        pos = np.array([(lat - self._lat0) * self._rn, (lon - self._lon0) * self._re,
                        -(f["position/h-sl-meters"] - self._h0)])
        vel = np.array([f["velocities/v-north-fps"], f["velocities/v-east-fps"],
                        f["velocities/v-down-fps"]]) * FT
        att = (f["attitude/phi-rad"], f["attitude/theta-rad"], wrap_pi(f["attitude/psi-rad"]))
        rates = np.array([f["velocities/p-rad_sec"], f["velocities/q-rad_sec"], f["velocities/r-rad_sec"]])
        m = f["inertia/mass-slugs"]
        # JSBSim's forces/fb?-total-lbs (aero + propulsion + gear + external) exclude weight,
        # so total / mass is what an accelerometer measures (ft/s^2 -> m/s^2).
        fb = np.array([f["forces/fbx-total-lbs"], f["forces/fby-total-lbs"],
                       f["forces/fbz-total-lbs"]]) / m * FT
        return TrueState(self.t, pos, vel, att, rates, fb, bool(f["gear/wow"]))


class F450(JsbsimBody):
    """JSBSim F450 at a fixed physics step.

    ``dt``: physics step in s (0.002-0.004; default 1/400). Starts landed at the origin with
    heading ``yaw0`` (rad). :meth:`set_motors` takes the collective (0..1) and the roll, pitch,
    yaw differential commands (normalised, the mixer's signs); :meth:`step` advances one step.
    """

    GEAR_HEIGHT = 0.1524    # CG above the gear contact points (Gear.xml), m

    def __init__(self, dt: float = 1.0 / 400.0, yaw0: float = 0.0, start_agl: float = 0.0):
        if not (0.001 <= dt <= 0.004):
            raise ValueError(f"F450: physics step dt = {dt} s is outside 0.001-0.004 s; the model "
                             "diverges at larger steps (1/120 s) -- use 1/250 to 1/500")
        self._load("F450", dt, "; is jsbsim >= 1.3.3 installed with its aircraft data?")
        fdm = self.fdm
        fdm["ic/h-agl-ft"] = max(start_agl, self.GEAR_HEIGHT + 0.002) / FT
        fdm["ic/psi-true-deg"] = math.degrees(yaw0)
        for k in ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec"):
            fdm[k] = 0.0
        self._run_ic()
        for i in range(4):
            fdm[f"propulsion/engine[{i}]/set-running"] = 1
        fdm["fcs/ScasEngage"] = 0.0
        self._set_origin()
        self.set_motors(0.0, 0.0, 0.0, 0.0)
        if start_agl <= 0.0:
            # let the gear take the weight (the model starts with a contact transient), then
            # call that instant t = 0
            for _ in range(int(1.5 / dt)):
                fdm.run()
        self.t = 0.0

    def set_motors(self, collective: float, roll: float, pitch: float, yaw: float) -> None:
        """ESC commands through the FCS: collective 0..1, differential roll/pitch/yaw (norm)."""
        f = self.fdm
        f["fcs/throttle-cmd-norm"] = float(collective)
        # The F450 mixer's signs (FlightControl.xml: FR -r +p +y, AL +r -p +y, FL +r +p -y,
        # AR -r -p -y), checked in tests/test_airframe.py: +roll cmd -> +p.
        f["fcs/cmdFR_ext_nd"] = -roll + pitch + yaw
        f["fcs/cmdAL_ext_nd"] = roll - pitch + yaw
        f["fcs/cmdFL_ext_nd"] = roll + pitch - yaw
        f["fcs/cmdAR_ext_nd"] = -roll - pitch - yaw


# ----------------------------------------------------------------------------------------------
@dataclass
class NavState:
    """What the controller flies on: position/velocity NED (m, m/s), attitude (rad), body rates
    (rad/s, from the gyro). Either the truth or the autopilot stand-in's estimate."""
    position: np.ndarray
    velocity: np.ndarray
    attitude: tuple
    rates: np.ndarray


@dataclass(frozen=True)
class ControllerGains:
    """Cascaded controller gains and limits (SI units, rad)."""
    kp_pos: float = 0.9           # 1/s: position error -> velocity command
    kp_pos_z: float = 1.0
    v_max_xy: float = 5.0         # m/s
    v_max_up: float = 2.0
    v_max_down: float = 1.5
    kp_vel: float = 1.8           # 1/s: velocity error -> acceleration
    ki_vel: float = 0.3
    kp_vel_z: float = 3.0
    ki_vel_z: float = 1.0
    tilt_max: float = math.radians(25.0)
    kp_att: float = 7.0           # 1/s: attitude error -> rate command
    kp_yaw: float = 2.5
    rate_max: float = 3.0         # rad/s
    yaw_rate_max: float = 1.0
    kp_rate: float = 0.09         # rate error (rad/s) -> differential ESC command
    ki_rate: float = 0.05
    kd_rate: float = 0.002
    kp_rate_yaw: float = 0.35
    ki_rate_yaw: float = 0.1
    hover_throttle: float = 0.45  # initial guess; the vertical integrator learns the rest
    acc_max_z: float = 6.0


class CascadedController:
    """Position -> velocity -> attitude -> rate -> ESC commands for :class:`F450`.

    Call :meth:`update` once per physics step with the navigation state, the position setpoint
    (NED m), an optional velocity feed-forward and the yaw setpoint; it returns the
    (collective, roll, pitch, yaw) ESC commands for :meth:`F450.set_motors`. ``idle=True``
    (landed, disarmed) returns zero thrust and resets integrators.
    """

    def __init__(self, gains: ControllerGains = ControllerGains(), dt: float = 1.0 / 400.0):
        self.g = gains
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self.i_vel = np.zeros(3)
        self.i_rate = np.zeros(3)
        self.prev_rate_err = np.zeros(3)
        self.att_cmd = (0.0, 0.0, 0.0)

    def update(self, nav: NavState, pos_sp: np.ndarray, yaw_sp: float,
               vel_ff: np.ndarray | None = None, idle: bool = False,
               level: bool = False) -> tuple[float, float, float, float]:
        """``level``: no horizontal control (roll and pitch held at 0, the vertical loop only), as
        PX4's blind descent without a position."""
        g, dt = self.g, self.dt
        if idle:
            self.reset()
            return 0.0, 0.0, 0.0, 0.0
        # position -> velocity
        e = np.asarray(pos_sp, float) - nav.position
        v_cmd = np.array([g.kp_pos * e[0], g.kp_pos * e[1], g.kp_pos_z * e[2]])
        if vel_ff is not None:
            v_cmd = v_cmd + vel_ff
        vxy = math.hypot(v_cmd[0], v_cmd[1])
        if vxy > g.v_max_xy:
            v_cmd[:2] *= g.v_max_xy / vxy
        v_cmd[2] = min(max(v_cmd[2], -g.v_max_up), g.v_max_down)
        # velocity -> acceleration (NED), PI with anti-windup by clamping
        ev = v_cmd - nav.velocity
        self.i_vel += ev * dt
        self.i_vel[:2] = np.clip(self.i_vel[:2], -2.0, 2.0)
        self.i_vel[2] = min(max(self.i_vel[2], -3.0), 3.0)
        a = np.array([g.kp_vel * ev[0] + g.ki_vel * self.i_vel[0],
                      g.kp_vel * ev[1] + g.ki_vel * self.i_vel[1],
                      g.kp_vel_z * ev[2] + g.ki_vel_z * self.i_vel[2]])
        a[2] = min(max(a[2], -g.acc_max_z), g.acc_max_z)
        # acceleration -> thrust direction and collective. Thrust (specific force) f = a - g_ned,
        # body -z must point along -f.
        fz = G - a[2]                                   # upward specific force wanted, m/s^2
        fz = max(fz, 0.3 * G)
        yaw = nav.attitude[2]
        cy, sy = math.cos(yaw), math.sin(yaw)
        ax_b = cy * a[0] + sy * a[1]                    # in the heading frame
        ay_b = -sy * a[0] + cy * a[1]
        pitch_d = math.atan2(-ax_b, fz)
        roll_d = math.atan2(ay_b * math.cos(pitch_d), fz)
        if level:
            roll_d = pitch_d = 0.0
            self.i_vel[:2] = 0.0
        tilt = math.hypot(roll_d, pitch_d)
        if tilt > g.tilt_max:
            roll_d *= g.tilt_max / tilt
            pitch_d *= g.tilt_max / tilt
        roll, pitch, _ = nav.attitude
        ct = max(math.cos(roll) * math.cos(pitch), 0.5)
        # thrust ~ throttle^2 for a fixed-pitch prop: collective ~ hover * sqrt(f / g / tilt)
        collective = g.hover_throttle * math.sqrt(fz / G / ct)
        collective = min(max(collective, 0.0), 1.0)
        self.att_cmd = (roll_d, pitch_d, yaw_sp)
        # attitude -> body rates (small-angle: Euler-rate ~ body-rate near level)
        e_att = np.array([roll_d - roll, pitch_d - pitch, wrap_pi(yaw_sp - yaw)])
        rate_cmd = np.array([g.kp_att * e_att[0], g.kp_att * e_att[1], g.kp_yaw * e_att[2]])
        rate_cmd[:2] = np.clip(rate_cmd[:2], -g.rate_max, g.rate_max)
        rate_cmd[2] = min(max(rate_cmd[2], -g.yaw_rate_max), g.yaw_rate_max)
        # rate loop
        er = rate_cmd - nav.rates
        self.i_rate += er * dt
        self.i_rate = np.clip(self.i_rate, -1.0, 1.0)
        der = (er - self.prev_rate_err) / dt
        self.prev_rate_err = er
        u_r = g.kp_rate * er[0] + g.ki_rate * self.i_rate[0] + g.kd_rate * der[0]
        u_p = g.kp_rate * er[1] + g.ki_rate * self.i_rate[1] + g.kd_rate * der[1]
        u_y = g.kp_rate_yaw * er[2] + g.ki_rate_yaw * self.i_rate[2]
        lim = 0.25
        return (collective, float(np.clip(u_r, -lim, lim)), float(np.clip(u_p, -lim, lim)),
                float(np.clip(u_y, -lim, lim)))


def nav_from_truth(s: TrueState) -> NavState:
    return NavState(s.position.copy(), s.velocity.copy(), tuple(s.attitude), s.rates.copy())
