"""The SITL world's synchronous part (no I/O, no clocks): :class:`SimCore`.

JSBSim at the physics rate, the controller flying on the stand-in's EKF (or on the truth with
``nav='truth'``, the open-loop mode), IMU / rangefinder / compass / barometer, the EKF and the
AHRS2 filter, the EKF failsafe, and an outbox of timestamped telemetry samples for the MAVLink
side. Time is sim time in seconds since boot; the autopilot's ``time_boot_ms`` is sim time *
1000. :mod:`sim.world` drives it (frames, MAVLink, Zenoh); :mod:`sim.fixedwing` subclasses it for
the fixed-wing; :mod:`sim.budget` flies it on synthetic vision.

One physics step (:meth:`SimCore.step`) is, in this order: compass + barometer (10 Hz), IMU
(boot alignment, then EKF prediction, zero-velocity fusion on the ground, AHRS2), rangefinder
(20 Hz), the ATTITUDE / AHRS2 samples due, open-loop GPS aiding, the ground height under the
gear, the EKF failsafe, then the controller and JSBSim.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from companion.core.geometry import wrap_pi
from sim.airframe import CascadedController, F450, NavState, TrueState, nav_from_truth
from sim.ekf import EK3_PROCESS_NOISE, AttitudeFilter, EkfParams, InsEkf, vision_sigma
from sim.landing import LandDetector, LandDetectorParams
from sim.missions import MissionRunner, get_mission, prewarm_poses, waypoints_reached
from sim.sensors import Baro, CameraClock, Compass, Gps, Imu, ImuSpec, Rangefinder

__all__ = ["SimSettings", "Sample", "SimCore"]


@dataclass
class SimSettings:
    """Every tunable of the SITL world (sim-side; the companion's live in companion.config)."""
    mission: str = "square"
    physics_hz: float = 400.0
    imu_hz: float = 200.0              # EKF prediction / SCALED_IMU sample rate
    fps: float = 30.0
    seed: int = 0
    nav: str = "ekf"                   # 'ekf' (closed loop) or 'truth' (open loop: log the VO only)
    vision_floor_m: float = 0.2        # VISO_POS_M_NSE
    cov_mode: str = "ardupilot"        # how the stand-in reads the vision covariance
    t_max: float = 300.0
    autopilot: str = "ardupilot"       # 'ardupilot' or 'px4': the HEARTBEAT flavour and, for the
    #                                    F450, the stand-in's behaviour (px4: PX4's land detector,
    #                                    EKF2's dead reckoning in the air and its blind-land failsafe)
    noaid_timeout_s: float = 5.0       # px4: EKF2_NOAID_TOUT, no position fused this long -> invalid
    heading_offset_deg: float = 0.0    # compass error on the ground (declination, magnetometer bias)
    heading_offset_flying_deg: float | None = None   # ... while the motors run (None = the same)
    ev_yaw: bool = False               # the EKF's heading from the vision's yaw instead of the compass
    #                                    (PX4 EKF2_EV_CTRL yaw bit; ArduPilot EK3_SRC1_YAW = 6)
    ev_yaw_noise: float = 0.1          # rad, its floor (EKF2_EVA_NOISE)
    # output stream rates, Hz (SET_MESSAGE_INTERVAL changes them)
    attitude_hz: float = 50.0
    ahrs2_hz: float = 50.0
    scaled_imu_hz: float = 100.0
    distance_hz: float = 20.0
    rangefinder_max_m: float = 100.0
    rangefinder_glitch: float = 0.005
    relief: bool = True                # rangefinder sees the terrain's relief
    failsafe_s: float = 3.0            # no vision fused this long during the mission -> land
    height_source: str = "baro"        # the stand-in EKF's EK3_SRC1_POSZ: baro, rangefinder, vision
    open_loop_aid: str = "gps"         # open loop: 'gps' (u-blox-class, 5 Hz pos + vel) or
    #                                    'precise' (truth + 0.1 m white at 10 Hz, RTK-like)
    airframe: str = "f450"             # 'f450' (SimCore) or 'c172x' (sim.fixedwing.FixedWingCore; make_core)
    fw_airspeed_fusion: bool = True    # fixed-wing: the EKF fuses airspeed + synthetic sideslip (EKF3 on planes)
    hard_stops: bool = False           # True: no S-curve on the legs (the mission's wp_accel = 0)
    arm_delay_s: float = 5.0           # on the ground, motors idle, this long after boot before the
    #                                    take-off: the EKF learns its gyro biases there (constant-
    #                                    position fusion), as a real autopilot does before arming
    gyro_cal: bool = True              # boot gyro calibration at rest (ArduPilot INS_GYR_CAL = 1)
    ground_zupt: bool = True           # zero-velocity fusion at 5 Hz while disarmed on the ground
    #                                    (PX4 EKF2's ZUPT; EKF3's stationary zero-velocity fusion)
    ekf_noise: str = "matched"         # the EKF's process noise: 'matched' to the simulated IMU,
    #                                    or 'ek3' = EKF3's defaults (EK3_ACC_P_NSE 0.35 m/s^2, ...)


@dataclass
class Sample:
    """One telemetry sample for the MAVLink side."""
    kind: str          # 'attitude', 'ahrs2', 'imu', 'distance'
    t: float
    data: tuple


class SimCore:
    """The vehicle, its sensors and the autopilot stand-in's estimators, stepped at the physics
    rate (see the module docstring). ``ground(n, e)``: the terrain's height (m, up) under a
    point relative to home, for the rangefinder and the gear (None = flat)."""

    def __init__(self, s: SimSettings, ground: Callable[[float, float], float] | None = None):
        self.s = s
        self.ground = ground if s.relief else None
        # the PX4 behaviours of the stand-in (the multicopter's: land detector, blind land)
        self.px4 = s.autopilot == "px4" and s.airframe == "f450"
        self.land: LandDetector | None = None
        self._build_vehicle(s)
        rng = np.random.default_rng(s.seed)
        self.imu = Imu(ImuSpec(), np.random.default_rng(rng.integers(1 << 31)))
        self.rf = Rangefinder(max_m=s.rangefinder_max_m, glitch_prob=s.rangefinder_glitch,
                              ground=ground if s.relief else None,
                              rng=np.random.default_rng(rng.integers(1 << 31)))
        fly_off = s.heading_offset_flying_deg
        self.compass = Compass(rng=np.random.default_rng(rng.integers(1 << 31)),
                               offset_rad=np.radians(s.heading_offset_deg),
                               offset_flying_rad=None if fly_off is None else np.radians(fly_off))
        self.baro = Baro(rng=np.random.default_rng(rng.integers(1 << 31)))
        self.camera = CameraClock(s.fps)
        if s.height_source not in ("baro", "rangefinder", "vision"):
            raise ValueError(f"height_source = {s.height_source!r}: choose baro, rangefinder or vision")
        if s.open_loop_aid not in ("gps", "precise"):
            raise ValueError(f"open_loop_aid = {s.open_loop_aid!r}: choose gps or precise")
        if s.ekf_noise not in ("matched", "ek3"):
            raise ValueError(f"ekf_noise = {s.ekf_noise!r}: choose matched or ek3")
        if s.autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot = {s.autopilot!r}: choose ardupilot or px4")
        self.ekf = InsEkf(self.ekf_params(s))
        self.ahrs = AttitudeFilter()
        self.k = 0
        self._imu_sum = np.zeros((2, 3))    # specific force, rates summed since the IMU's last sample
        self._imu_n = 0
        self.imu_every = max(1, int(round(s.physics_hz / s.imu_hz)))
        self._zupt_every = max(1, int(round(s.physics_hz / 5.0)) // self.imu_every) * self.imu_every
        self.rates = dict(attitude=s.attitude_hz, ahrs2=s.ahrs2_hz, imu=s.scaled_imu_hz,
                          distance=s.distance_hz)
        self._next = {k: 0.0 for k in self.rates}
        self._next_range = 0.0
        self._next_compass = 0.0
        self.outbox: list[Sample] = []
        self.truth: TrueState = self.air.state()
        self.last_range: float | None = None
        # logs (physics rate for truth, IMU rate for the estimates)
        self.log_truth: list = []
        self.log_est: list = []
        self.log_vision: list = []      # (t_capture, t_received, x, y, z, sigma_used, result)
        self._acc0: list = []
        self._gyro0: list = []
        self.gyro_offset = np.zeros(3)     # boot gyro calibration (INS_GYROFFS-like), rad/s
        self.failsafe = ""
        self._ev_yaw_t = -1e9               # sim time of the last vision yaw fused
        self._blind = False                 # px4: in its blind descent (no horizontal control)
        self._gps_rng = np.random.default_rng(rng.integers(1 << 31))
        self.gps = Gps(rng=np.random.default_rng(rng.integers(1 << 31)))

    def _build_vehicle(self, s: SimSettings) -> None:
        """mission, airframe, controller, mission runner (the fixed-wing core overrides it)."""
        self.mission = get_mission(s.mission)
        if s.hard_stops:
            self.mission = dataclasses.replace(self.mission, wp_accel=0.0, wp_jerk=0.0)
        dt = 1.0 / s.physics_hz
        self.air = F450(dt=dt)
        self.ctrl = CascadedController(dt=dt)
        # PX4 flavour: PX4's land detector ends the landing (and disarms), not the runner's own
        self.runner = MissionRunner(self.mission, t_start=s.arm_delay_s, own_land_detector=not self.px4)
        self.land = (LandDetector(LandDetectorParams(land_speed=self.mission.land_rate),
                                  hover0=self.ctrl.g.hover_throttle) if self.px4 else None)

    def ekf_params(self, s: SimSettings) -> EkfParams:
        """The stand-in EKF's parameters for settings ``s`` (the fixed-wing core changes some)."""
        return EkfParams(imu_dt=1.0 / s.imu_hz, pos_noise_floor=s.vision_floor_m, cov_mode=s.cov_mode,
                         height_source=s.height_source,
                         **(EK3_PROCESS_NOISE if s.ekf_noise == "ek3" else {}))

    def _control(self, t: float, s: TrueState, nav: NavState) -> tuple:
        """Mission runner + controller -> the airframe's actuator commands (set_motors)."""
        near_ground = self.last_range is None and self.rf.true_range(s) < self.rf.min_m
        sp, ff, yaw, idle = self.runner.update(t, nav.position, nav.velocity[2], near_ground)
        if not self.ekf.initialized or t < self.s.arm_delay_s:
            idle = True
        level = self._blind
        if self.land is not None and self.runner.phase == "land":
            # PX4's limit_thrust_during_landing: no horizontal thrust on ground contact, none at
            # all once maybe-landed
            level = level or self.land.ground_contact
            idle = idle or self.land.maybe_landed
        return self.ctrl.update(nav, sp, yaw, ff, idle, level=level)

    @property
    def armed(self) -> bool:
        """Armed once the arm delay is over (before: on the ground, disarmed, the EKF learning its
        biases); disarmed again when the mission has landed (px4: when its land detector
        disarms)."""
        return self.ekf.initialized and self.t >= self.s.arm_delay_s and not self.runner.done

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE as an autopilot reports it: 1 ON_GROUND (disarmed, or px4: its land
        detector says landed), 3 TAKEOFF, 2 IN_AIR (the mission's legs), 4 LANDING; from the
        autopilot's own state (mission phase, land detector), not from the truth."""
        if not self.armed or (self.land is not None and self.land.landed):
            return 1
        return {"takeoff": 3, "wp": 2, "land": 4}.get(self.runner.phase, 1)

    def position_valid(self) -> bool:
        """The stand-in's horizontal position is valid: PX4 (EKF2) -- a position was fused within
        EKF2_NOAID_TOUT (``noaid_timeout_s``); ArduPilot -- always (EKF3 falls back to a constant
        position, and its failsafe is :meth:`_check_failsafe`'s)."""
        return not self.px4 or self.t - self.ekf.last_pos_fused_t <= self.s.noaid_timeout_s

    def prewarm_poses(self, h_home: float = 0.0) -> list:
        """Camera positions to render before take-off (terrain tiles), see
        :func:`sim.missions.prewarm_poses`."""
        return prewarm_poses(self.mission, h_home)

    @property
    def t(self) -> float:
        return self.air.t

    @property
    def finished(self) -> bool:
        return self.runner.done or self.air.t >= self.s.t_max

    def set_rate(self, kind: str, hz: float) -> None:
        self.rates[kind] = hz

    def nav(self) -> NavState:
        if self.s.nav == "truth" or not self.ekf.initialized:
            return nav_from_truth(self.truth)
        e = self.ekf
        return NavState(e.pos.copy(), e.vel.copy(), e.attitude, e.rates)

    def advance_to(self, t_target: float) -> None:
        while self.air.t + 1e-9 < t_target and not self.finished:
            self.step()

    # ------------------------------------------------------------------------------------------
    # one physics step, in named parts (the order matters: it is the order of the random draws)
    def step(self) -> None:
        """One physics step: sensors, estimators, failsafe, controller, JSBSim."""
        s = self.truth
        t = s.t
        if self.px4:   # EKF2 fuses a fake position only at rest on the ground; in the air it dead-reckons
            self.ekf.constant_position = not self.armed
        yaw_meas = self._compass_and_baro(s, t)
        if self.k % self.imu_every == 0:
            self._imu(s, t, yaw_meas)
        if t >= self._next_range:
            self._rangefinder(s, t)
        self.emit_attitude()
        if self.s.nav == "truth" and self.ekf.initialized:
            self._open_loop_aid(s)
        if self.ground is not None and self.k % 20 == 0:
            self.air.set_ground_height(self.ground(s.position[0], s.position[1]))
        nav = self.nav()
        self._check_failsafe(t, nav)
        self._actuate(t, s, nav)

    def _compass_and_baro(self, s: TrueState, t: float) -> float | None:
        """Compass heading and barometric height, 10 Hz, fused by the EKF; the heading (for
        AHRS2) or None."""
        if t < self._next_compass or not self.ekf.initialized:
            return None
        self._next_compass = t + 0.1
        yaw_meas = self.compass.sample(s, flying=self.armed)
        if t - self._ev_yaw_t > 1.0:       # the EKF's heading: the compass, unless vision yaw came within 1 s
            self.ekf.fuse_yaw(yaw_meas)
        self.ekf.fuse_baro(self.baro.sample(s))
        return yaw_meas

    def _imu(self, s: TrueState, t: float, yaw_meas: float | None) -> None:
        """One IMU sample: boot alignment until the EKF is aligned, then EKF prediction, the
        zero-velocity fusion while disarmed on the ground, AHRS2; SCALED_IMU at its rate."""
        if self._imu_n:
            # the mean specific force and rate over the physics steps since the last sample (a
            # real IMU integrates at its own kHz rate and PX4 / ArduPilot fuse delta velocities):
            # a point sample every imu_every steps aliased the touch-down's 0.01 s impact, the
            # stand-in EKF's vz came out ~0.3 m/s wrong (climbing while on the ground), and
            # PX4's land detector waited ~8 s for it while the controller skidded the vehicle
            s = dataclasses.replace(s, specific_force=self._imu_sum[0] / self._imu_n,
                                    rates=self._imu_sum[1] / self._imu_n)
            self._imu_sum[:] = 0.0
            self._imu_n = 0
        im = self.imu.sample(s)
        im.gyro = im.gyro - self.gyro_offset
        if not self.ekf.initialized:
            self._boot_align(s, t, im)
        else:
            self.ekf.predict(t, im.gyro, im.accel)
            if self.s.ground_zupt and not self.armed and self.k % self._zupt_every == 0:
                # disarmed = standing on the ground (the autopilot's own knowledge, not the
                # truth's): zero velocity, 5 Hz
                self.ekf.fuse_zero_velocity()
            self.ahrs.update(t, im.gyro, im.accel, yaw_meas)
            self.log_est.append((t, *self.ekf.pos, *self.ekf.vel, *self.ekf.attitude,
                                 *self.ahrs.attitude, self.ekf.aiding))
        if self.rates["imu"] > 0 and t >= self._next["imu"]:
            self._next["imu"] = t + 1.0 / self.rates["imu"]
            self.outbox.append(Sample("imu", t, (im.accel.copy(), im.gyro.copy())))

    def _boot_align(self, s: TrueState, t: float, im) -> None:
        """Level from the mean accelerometer over the first 0.5 s at rest, then align; the mean
        gyro over the same samples is the boot gyro calibration (ArduPilot's INS_GYR_CAL = 1:
        offsets measured at rest and removed from every consumer, EKF, AHRS2 and SCALED_IMU
        alike); the EKF estimates what is left."""
        self._acc0.append(im.accel)
        self._gyro0.append(im.gyro)
        if t >= 0.5:
            y = self.compass.sample(s)
            a0 = np.mean(self._acc0, axis=0)
            if self.s.gyro_cal:
                self.gyro_offset = np.mean(self._gyro0, axis=0)
            self.ekf.align(t, a0, y)
            self.ahrs.align(t, a0, y)

    def _rangefinder(self, s: TrueState, t: float) -> None:
        """One rangefinder reading (20 Hz): fused as height with ``height_source`` rangefinder;
        DISTANCE_SENSOR at its rate."""
        self._next_range = t + 1.0 / 20.0
        r = self.rf.sample(s)
        self.last_range = r
        if r is not None and self.ekf.initialized:
            self.ekf.fuse_range(r)
        if self.rates["distance"] > 0 and t >= self._next["distance"]:
            self._next["distance"] = t + 1.0 / self.rates["distance"]
            self.outbox.append(Sample("distance", t, (r, self.rf.min_m, self.rf.max_m)))

    def _open_loop_aid(self, s: TrueState) -> None:
        """Open loop: a GPS-aided autopilot; the VO is only logged."""
        if self.s.open_loop_aid == "gps":
            if self.k % int(round(self.s.physics_hz / self.gps.rate_hz)) == 0:
                self.ekf.fuse_gps(*self.gps.sample(s))
        elif self.k % int(self.s.physics_hz / 10) == 0:
            self.ekf.fuse_position(s.position + self._gps_rng.normal(0.0, 0.1, 3), 0.1)

    def _check_failsafe(self, t: float, nav: NavState) -> None:
        """EKF failsafe. ArduPilot's: no position source for ``failsafe_s`` on the mission's legs
        -> land where it believes it is (flying a mission on dead reckoning is how it crashes).
        PX4's: the position invalid (:meth:`position_valid`) while armed and not landed -- on the
        climb and the landing too -- -> "Failsafe: blind land": a level descent at the landing
        speed without horizontal control, until its land detector says landed."""
        if self.s.nav != "ekf" or not self.ekf.initialized:
            return
        if self.px4:
            if self.armed and not self.land.landed and not self.position_valid():
                if not self.failsafe:
                    h = -float(self.truth.position[2])
                    self.failsafe = (f"Failsafe: blind land -- no position fused for "
                                     f"{t - self.ekf.last_pos_fused_t:.1f} s (EKF2_NOAID_TOUT "
                                     f"{self.s.noaid_timeout_s:g} s) at t = {t:.1f} s, {h:.1f} m up, "
                                     f"phase {self.runner.phase}")
                self.runner.land_now(nav_xy=self.ekf.pos[:2], z=self.ekf.pos[2])
                self._blind = True        # PX4 descends level, without horizontal control
            return
        if self.runner.phase == "wp" and t - self.ekf.last_aid_t > self.s.failsafe_s:
            self.failsafe = f"no vision fused for {t - self.ekf.last_aid_t:.1f} s at t = {t:.1f} s: landing"
            self.runner.land_now(nav_xy=self.ekf.pos[:2], z=self.ekf.pos[2])

    def _detect_landing(self, t: float, collective: float) -> None:
        """PX4 flavour: its land detector on the EKF's velocities and our collective; landed for
        COM_DISARM_LAND in the landing -> disarmed, mission over."""
        e = self.ekf
        if self.armed and self.runner.phase == "wp" and abs(float(e.vel[2])) < 0.3:
            self.land.learn_hover(collective)           # level flight: the hover-thrust estimate
        self.land.update(t, self.armed, collective, descending=self.runner.phase == "land",
                         vel=e.vel, vel_xy_valid=self.position_valid(), rates=e.rates,
                         range_valid=self.last_range is not None)
        if self.land.disarm and not self.runner.done:
            self.runner.touchdown()

    def _actuate(self, t: float, s: TrueState, nav: NavState) -> None:
        """The controller's commands to the airframe, one JSBSim step, the truth logged."""
        u = self._control(t, s, nav)
        if not all(np.isfinite(u)):
            raise FloatingPointError(f"controller output not finite at t = {t:.3f} s (EKF position "
                                     f"{self.ekf.pos.tolist()}, attitude {self.ekf.attitude})")
        if self.land is not None:
            self._detect_landing(t, float(u[0]))
        self.air.set_motors(*u)
        self.air.step()
        self.k += 1
        self.truth = self.air.state()
        tr = self.truth
        self._imu_sum[0] += tr.specific_force
        self._imu_sum[1] += tr.rates
        self._imu_n += 1
        self.log_truth.append((tr.t, *tr.position, *tr.velocity, *tr.attitude))

    # ------------------------------------------------------------------------------------------
    def emit_attitude(self, force: bool = False) -> None:
        """Queue the ATTITUDE / AHRS2 samples due now (each stream at its rate). Also called by
        the shell right before a frame is published, so that the sample at the frame's capture
        time is on the wire before the frame (the companion then interpolates at an exact
        sample instead of racing the next one: deterministic lockstep runs)."""
        t = self.truth.t
        if not self.ekf.initialized:
            return
        for kind in ("attitude", "ahrs2"):
            if self.rates[kind] > 0 and (force or t >= self._next[kind] - 1e-9):
                self._next[kind] = t + 1.0 / self.rates[kind]
                if kind == "attitude":
                    self.outbox.append(Sample(kind, t, (self.ekf.attitude, tuple(self.ekf.rates))))
                else:
                    self.outbox.append(Sample(kind, t, (self.ahrs.attitude,)))

    def fuse_vision(self, t_capture: float, pos, cov21, reset_counter: int, t_received: float | None = None,
                    yaw: float | None = None) -> str:
        """One vision position (and, with ``ev_yaw``, its ``yaw``) captured at ``t_capture``."""
        if self.s.nav == "truth":
            res = "open-loop"
        elif not self.ekf.initialized:
            res = "rejected"          # before the EKF's alignment (the first 0.5 s at rest)
        else:
            res = self.ekf.fuse_vision(t_capture, pos, cov21, reset_counter)
            if not (np.all(np.isfinite(self.ekf.pos)) and np.all(np.isfinite(self.ekf.P))):
                raise FloatingPointError(
                    f"stand-in EKF state not finite after fusing vision captured at {t_capture:.3f} s "
                    f"(now {self.t:.3f} s): position {list(pos)}, covariance[0,6,11] "
                    f"{[cov21[i] for i in (0, 6, 11)]}, reset {reset_counter}")
            if self.s.ev_yaw and yaw is not None and res in ("fused", "reset"):
                var = float(cov21[20]) if len(cov21) > 20 else float("nan")
                sigma = max(self.s.ev_yaw_noise, np.sqrt(var) if np.isfinite(var) and var > 0 else 0.0)
                if self.ekf.fuse_vision_yaw(t_capture, float(yaw), sigma):
                    self._ev_yaw_t = self.t
        sig = float(vision_sigma(np.asarray(cov21, float), self.s.vision_floor_m, self.s.cov_mode)[0])
        self.log_vision.append((t_capture, self.t if t_received is None else t_received,
                                float(pos[0]), float(pos[1]), float(pos[2]), sig, res))
        return res

    # ------------------------------------------------------------------------------------------
    def _vision_gaps(self, t_rx: np.ndarray, tr: np.ndarray) -> dict:
        """The longest time without a vision estimate received (sim time) from the take-off (the
        arm delay's end) to the end of the flight, and the longest of those that began below 3 m
        (true height above the take-off point): the silence near the ground of issue 16."""
        t0, t1 = float(self.s.arm_delay_s), float(self.t)
        t = np.sort(t_rx[(t_rx > t0) & (t_rx < t1)])
        edges = np.r_[t0, t, t1]
        gaps = np.diff(edges)
        if not len(gaps):
            return {}
        h = -np.interp(edges[:-1], tr[:, 0], tr[:, 3])
        low = gaps[h < 3.0]
        return dict(gap_max_s=round(float(gaps.max()), 3),
                    gap_max_below_3m_s=round(float(low.max()), 3) if len(low) else None)

    def metrics(self) -> dict:
        """Figures of the flight so far (truth vs estimator vs vision)."""
        tr = np.array(self.log_truth) if self.log_truth else np.zeros((0, 10))
        es = np.array(self.log_est, float) if self.log_est else np.zeros((0, 14))
        out: dict = dict(mission=self.mission.name, sim_time_s=round(self.t, 3), nav=self.s.nav)
        if len(tr) == 0:
            return out
        wp = waypoints_reached(self.mission, tr[:, 0], tr[:, 1:4])
        out["waypoints_reached"] = int(sum(wp))
        out["waypoints_total"] = len(wp)
        out["mission_complete"] = bool(self.runner.done)
        d = np.linalg.norm(np.diff(tr[:, 1:4], axis=0), axis=1)
        out["path_length_m"] = round(float(d.sum()), 2)
        out["landing_error_m"] = (round(float(np.linalg.norm(tr[-1, 1:3] - self.runner.land_xy)), 3)
                                  if self.runner.done else None)
        if len(es):
            ti = np.interp(es[:, 0], tr[:, 0], np.arange(len(tr))).astype(int)
            err = np.linalg.norm(es[:, 1:4] - tr[ti, 1:4], axis=1)
            air = -tr[ti, 3] > 1.0
            e_air = err[air] if air.any() else err
            eh = np.linalg.norm(es[:, 1:3] - tr[ti, 1:3], axis=1)
            eh_air = eh[air] if air.any() else eh
            # 3-D (the figure; its z part includes the terrain relief under the vehicle,
            # since the EKF's height follows the rangefinder) and horizontal
            out["estimator_error_m"] = dict(mean=round(float(e_air.mean()), 3), max=round(float(e_air.max()), 3),
                                            final=round(float(err[-1]), 3),
                                            horizontal_mean=round(float(eh_air.mean()), 3),
                                            horizontal_max=round(float(eh_air.max()), 3))
            att_err = np.degrees(np.abs(wrap_pi(es[:, 7:10] - tr[ti, 7:10])))
            ahrs_err = np.degrees(np.abs(wrap_pi(es[:, 10:13] - tr[ti, 7:10])))
            out["attitude_error_deg"] = dict(
                ekf_tilt_rms=round(float(np.sqrt(np.mean(att_err[:, :2] ** 2))), 3),
                ekf_tilt_max=round(float(att_err[:, :2].max()), 3),
                ahrs2_tilt_rms=round(float(np.sqrt(np.mean(ahrs_err[:, :2] ** 2))), 3),
                ahrs2_tilt_max=round(float(ahrs_err[:, :2].max()), 3))
        if self.log_vision:
            v = np.array([row[:6] for row in self.log_vision], float)
            ti = np.clip(np.searchsorted(tr[:, 0], v[:, 0]), 0, len(tr) - 1)
            verr = np.linalg.norm(v[:, 2:5] - tr[ti, 1:4], axis=1)
            vh = np.linalg.norm(v[:, 2:4] - tr[ti, 1:3], axis=1)
            vh = vh[-tr[ti, 3] > 1.0] if (-tr[ti, 3] > 1.0).any() else vh
            res = [row[6] for row in self.log_vision]
            out["vision"] = dict(received=len(v), fused=res.count("fused"), rejected=res.count("rejected"),
                                 resets=res.count("reset"),
                                 error_mean_m=round(float(verr.mean()), 3), error_max_m=round(float(verr.max()), 3),
                                 error_horizontal_mean_m=round(float(vh.mean()), 3),
                                 error_horizontal_max_m=round(float(vh.max()), 3),
                                 sigma_used_median_m=round(float(np.median(v[:, 5])), 3),
                                 **self._vision_gaps(v[:, 1], tr))
        out["ekf"] = dict(self.ekf.stats)
        out["autopilot"] = self.s.autopilot
        out["failsafe"] = self.failsafe
        if self.land is not None:
            out["land_detector"] = dict(landings=self.land.landings, takeoffs=self.land.takeoffs,
                                        events=self.land.events[:20], hover_collective=round(self.land.hover, 3))
        if self.s.heading_offset_deg or self.s.heading_offset_flying_deg:
            fly = self.s.heading_offset_flying_deg
            out["heading_offset_deg"] = dict(ground=self.s.heading_offset_deg,
                                             flying=self.s.heading_offset_deg if fly is None else fly)
        out["rangefinder_glitches"] = self.rf.glitches
        return out
