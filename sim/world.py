"""The SITL world: physics, sensors, the autopilot stand-in's estimator, camera frames, MAVLink.

:class:`SimCore` is the synchronous part (no I/O, no clocks): JSBSim at the physics rate, the
controller flying on the stand-in's EKF (or on the truth with ``nav='truth'``, the open-loop
mode), IMU / rangefinder / compass, the EKF and the AHRS2 filter, and an outbox of timestamped
telemetry samples for the MAVLink side. Time is sim time in seconds since boot; the autopilot's
``time_boot_ms`` is sim time * 1000.

:func:`run_world` (async) wraps it: renders a frame at each camera capture time from the TRUE
pose, publishes it on the Zenoh frame bus, sends telemetry through the autopilot stand-in, and
fuses the VISION_POSITION_ESTIMATEs it receives. Two clocks:

* lockstep -- after each frame the sim waits (bounded by ``lockstep_timeout_s`` of wall time)
  for the estimate of that frame before simulating on. Deterministic for a given seed as long
  as the companion answers every frame; faster than real time when the companion is.
* realtime -- sim time follows the wall clock; frames are published at their capture time;
  estimates are fused when they arrive (with their real latency); frames the companion had no
  time for are counted as dropped (its estimate never came).
"""
from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from sim.airframe import CascadedController, F450, NavState, TrueState, nav_from_truth
from sim.ekf import AttitudeFilter, EkfParams, InsEkf
from sim.missions import MissionRunner, get_mission, waypoints_reached
from sim.sensors import Baro, CameraClock, Compass, Imu, ImuSpec, Rangefinder

__all__ = ["SimSettings", "SimCore", "run_world"]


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
    autopilot: str = "ardupilot"       # HEARTBEAT flavour: 'ardupilot' or 'px4'
    # output stream rates, Hz (SET_MESSAGE_INTERVAL changes them)
    attitude_hz: float = 50.0
    ahrs2_hz: float = 50.0
    scaled_imu_hz: float = 100.0
    distance_hz: float = 20.0
    rangefinder_max_m: float = 100.0
    rangefinder_glitch: float = 0.005
    relief: bool = True                # rangefinder sees the terrain's relief


@dataclass
class Sample:
    """One telemetry sample for the MAVLink side."""
    kind: str          # 'attitude', 'ahrs2', 'imu', 'distance'
    t: float
    data: tuple


class SimCore:
    def __init__(self, s: SimSettings, ground: Callable[[float, float], float] | None = None):
        self.s = s
        self.mission = get_mission(s.mission)
        dt = 1.0 / s.physics_hz
        self.air = F450(dt=dt)
        self.ctrl = CascadedController(dt=dt)
        self.runner = MissionRunner(self.mission)
        rng = np.random.default_rng(s.seed)
        self.imu = Imu(ImuSpec(), np.random.default_rng(rng.integers(1 << 31)))
        self.rf = Rangefinder(max_m=s.rangefinder_max_m, glitch_prob=s.rangefinder_glitch,
                              ground=ground if s.relief else None,
                              rng=np.random.default_rng(rng.integers(1 << 31)))
        self.compass = Compass(rng=np.random.default_rng(rng.integers(1 << 31)))
        self.baro = Baro(rng=np.random.default_rng(rng.integers(1 << 31)))
        self.camera = CameraClock(s.fps)
        self.ekf = InsEkf(EkfParams(imu_dt=1.0 / s.imu_hz, pos_noise_floor=s.vision_floor_m,
                                    cov_mode=s.cov_mode))
        self.ahrs = AttitudeFilter()
        self.k = 0
        self.imu_every = max(1, int(round(s.physics_hz / s.imu_hz)))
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
        self.frames: list = []          # (index, t_capture)
        self._acc0: list = []

    # ------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.air.t

    def set_rate(self, kind: str, hz: float) -> None:
        self.rates[kind] = hz

    def nav(self) -> NavState:
        if self.s.nav == "truth" or not self.ekf.initialized:
            return nav_from_truth(self.truth)
        e = self.ekf
        return NavState(e.pos.copy(), e.vel.copy(), e.attitude, e.rates)

    def step(self) -> None:
        """One physics step: sensors, estimators, controller, JSBSim."""
        s = self.truth
        t = s.t
        yaw_meas = None
        if t >= self._next_compass and self.ekf.initialized:
            self._next_compass = t + 0.1
            yaw_meas = self.compass.sample(s)
            self.ekf.fuse_yaw(yaw_meas)
            self.ekf.fuse_baro(self.baro.sample(s))
        if self.k % self.imu_every == 0:
            im = self.imu.sample(s)
            if not self.ekf.initialized:
                # level from the mean accelerometer over the first 0.5 s at rest, then align
                self._acc0.append(im.accel)
                if t >= 0.5:
                    y = self.compass.sample(s)
                    a0 = np.mean(self._acc0, axis=0)
                    self.ekf.align(t, a0, y)
                    self.ahrs.align(t, a0, y)
            else:
                self.ekf.predict(t, im.gyro, im.accel)
                self.ahrs.update(t, im.gyro, im.accel, yaw_meas)
                self.log_est.append((t, *self.ekf.pos, *self.ekf.vel, *self.ekf.attitude,
                                     *self.ahrs.attitude, self.ekf.aiding))
            if self.rates["imu"] > 0 and t >= self._next["imu"]:
                self._next["imu"] = t + 1.0 / self.rates["imu"]
                self.outbox.append(Sample("imu", t, (im.accel.copy(), im.gyro.copy())))
        if t >= self._next_range:
            self._next_range = t + 1.0 / 20.0
            r = self.rf.sample(s)
            self.last_range = r
            if r is not None and self.ekf.initialized:
                self.ekf.fuse_range(r)
            if self.rates["distance"] > 0 and t >= self._next["distance"]:
                self._next["distance"] = t + 1.0 / self.rates["distance"]
                self.outbox.append(Sample("distance", t, (r, self.rf.min_m, self.rf.max_m)))
        if self.ekf.initialized:
            for kind in ("attitude", "ahrs2"):
                if self.rates[kind] > 0 and t >= self._next[kind]:
                    self._next[kind] = t + 1.0 / self.rates[kind]
                    if kind == "attitude":
                        self.outbox.append(Sample(kind, t, (self.ekf.attitude, tuple(self.ekf.rates))))
                    else:
                        self.outbox.append(Sample(kind, t, (self.ahrs.attitude,)))
        nav = self.nav()
        sp, ff, yaw, idle = self.runner.update(t, nav.position, nav.velocity[2])
        if not self.ekf.initialized:
            idle = True
        self.air.set_motors(*self.ctrl.update(nav, sp, yaw, ff, idle))
        self.air.step()
        self.k += 1
        self.truth = self.air.state()
        tr = self.truth
        self.log_truth.append((tr.t, *tr.position, *tr.velocity, *tr.attitude))

    def advance_to(self, t_target: float) -> None:
        while self.air.t + 1e-9 < t_target and not self.finished:
            self.step()

    @property
    def finished(self) -> bool:
        return self.runner.done or self.air.t >= self.s.t_max

    def fuse_vision(self, t_capture: float, pos, cov21, reset_counter: int, t_received: float | None = None) -> str:
        if self.s.nav == "truth":
            res = "open-loop"
        else:
            res = self.ekf.fuse_vision(t_capture, pos, cov21, reset_counter)
        from sim.ekf import vision_sigma
        sig = float(vision_sigma(np.asarray(cov21, float), self.s.vision_floor_m, self.s.cov_mode)[0])
        self.log_vision.append((t_capture, self.t if t_received is None else t_received,
                                float(pos[0]), float(pos[1]), float(pos[2]), sig, res))
        return res

    # ------------------------------------------------------------------------------------------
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
            out["estimator_error_m"] = dict(mean=round(float(e_air.mean()), 3), max=round(float(e_air.max()), 3),
                                            final=round(float(err[-1]), 3))
            att_err = np.degrees(np.abs(_wrap(es[:, 7:10] - tr[ti, 7:10])))
            ahrs_err = np.degrees(np.abs(_wrap(es[:, 10:13] - tr[ti, 7:10])))
            out["attitude_error_deg"] = dict(
                ekf_tilt_rms=round(float(np.sqrt(np.mean(att_err[:, :2] ** 2))), 3),
                ekf_tilt_max=round(float(att_err[:, :2].max()), 3),
                ahrs2_tilt_rms=round(float(np.sqrt(np.mean(ahrs_err[:, :2] ** 2))), 3),
                ahrs2_tilt_max=round(float(ahrs_err[:, :2].max()), 3))
        if self.log_vision:
            v = np.array([row[:6] for row in self.log_vision], float)
            ti = np.clip(np.searchsorted(tr[:, 0], v[:, 0]), 0, len(tr) - 1)
            verr = np.linalg.norm(v[:, 2:5] - tr[ti, 1:4], axis=1)
            res = [row[6] for row in self.log_vision]
            out["vision"] = dict(received=len(v), fused=res.count("fused"), rejected=res.count("rejected"),
                                 resets=res.count("reset"),
                                 error_mean_m=round(float(verr.mean()), 3), error_max_m=round(float(verr.max()), 3),
                                 sigma_used_median_m=round(float(np.median(v[:, 5])), 3))
        out["ekf"] = dict(self.ekf.stats)
        out["rangefinder_glitches"] = self.rf.glitches
        return out


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi

