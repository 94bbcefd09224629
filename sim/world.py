"""The SITL world's async shell: :class:`World` flies a :class:`sim.core.SimCore` (or the
fixed-wing's) with the companion in the loop.

Each run renders a frame at each camera capture time from the TRUE pose, publishes it on the
Zenoh frame bus (:mod:`sim.framebus`), sends the core's telemetry through the autopilot
stand-in (:mod:`sim.autopilot`), and fuses the VISION_POSITION_ESTIMATEs it receives. Two clocks:

* lockstep -- after each frame the sim waits (bounded by ``answer_timeout_s`` of wall time)
  for the estimate of that frame before simulating on. Deterministic for a given seed as long
  as the companion answers every frame; faster than real time when the companion is.
* realtime -- sim time follows the wall clock; frames are published at their capture time;
  estimates are fused when they arrive (with their real latency); frames the companion had no
  time for are counted as dropped (its estimate never came).

:meth:`World.run` is the flight as named steps: open the links, prewarm the terrain tiles, wait
for the companion, then per frame: physics up to the capture time (:meth:`World._physics_until`),
render (:meth:`World._render`), the previous frame's answer (:meth:`World._lockstep_answer`),
publish (:meth:`World._publish`), liveness checks; at the end the summary (metrics).
"""
from __future__ import annotations

import asyncio
import bisect
import concurrent.futures
import json
import resource
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sim.core import SimCore, SimSettings

__all__ = ["World", "WorldError", "RunOptions", "run_world", "make_core", "make_renderer",
           "terrain_ground"]


def make_core(settings: SimSettings, ground: Callable[[float, float], float] | None = None) -> SimCore:
    """The core for ``settings.airframe``: SimCore (F450) or sim.fixedwing.FixedWingCore."""
    if settings.airframe == "f450":
        return SimCore(settings, ground=ground)
    from sim.fixedwing import AIRFRAMES, FixedWingCore
    if settings.airframe not in AIRFRAMES:
        raise ValueError(f"airframe = {settings.airframe!r}: choose one of {', '.join(AIRFRAMES)}")
    return FixedWingCore(settings, ground=ground)


def terrain_ground(terrain) -> tuple[float, Callable[[float, float], float]]:
    """(height of home, ``ground(n, e)``): the terrain's height (m, up) at home and under a
    point relative to home -- what the rangefinder and the gear meet."""
    def height(n: float, e: float) -> float:
        return float(np.asarray(terrain.height(np.array([n]), np.array([e]))).reshape(-1)[0])
    h_home = height(0.0, 0.0)
    return h_home, lambda n, e: height(n, e) - h_home


class WorldError(RuntimeError):
    """A fatal problem of the SITL run (no companion, port in use, ...); the message says what
    to do."""


@dataclass
class RunOptions:
    mavlink_port: int = 14560
    mavlink_host: str = "127.0.0.1"    # another address only for hardware-in-the-loop, explicitly
    zenoh_listen: tuple = ("tcp/127.0.0.1:7447",)
    zenoh_connect: tuple = ()
    vehicle: str = "uav1"
    lockstep: bool = True
    connect_timeout_s: float = 60.0    # wait for the companion's HEARTBEAT + frame subscriber
    answer_timeout_s: float = 5.0      # lockstep: wall time to wait for one frame's answer
    max_missed: int = 10               # lockstep: consecutive unanswered frames -> give up
    wait_companion: bool = True        # False: fly anyway (the EKF then has no vision)
    jpeg_quality: int | None = None    # frame bus encoding (None = raw gray8)
    max_latency_ms: float = 200.0      # an estimate's usec must be within this of its capture
    max_speed: float = 0.0             # lockstep: sim time at most this x wall time (0 = no limit).
    max_behind_s: float = 0.5          # realtime: when the sim (starved of CPU) falls further behind
    # the wall clock than this, the rest is given up (sim time slips) instead of caught up: a
    # catch-up runs the vehicle many times faster than the companion for a while, and its
    # estimates then arrive seconds late in sim time (SURF VO under load 10: 4.6 s behind, p99
    # 1.2 s, the stand-in's EKF 19 m off while the VO was 2.5 m off)
    # No limit by default: the companion uses the frames' own (sim) clock for the VO, looks the
    # attitude/altitude up by time_boot_ms, stamps AHRS2 with the ATTITUDE sent with it
    # ([mavlink] ahrs2_time = auto -> attitude under --lockstep) and measures stream rates in
    # autopilot time; only its TIMESYNC map (not used for clock-1 frames) assumes equal rates.
    render: bool = True
    prewarm: bool = True               # render the mission path once before take-off (tiles)
    clock_rate: float = 1.0            # realtime: sim time (the autopilot's clock) per host second
    frame_clock: str = "autopilot"     # frames stamped in sim time, or 'host' (CLOCK_MONOTONIC at capture)


def _percentile(v, q):
    return round(float(np.percentile(v, q)), 2) if len(v) else None


def make_renderer(map_path: str | None = None, mpp: float = 0.05, seed: int = 0, preset: str = "hard",
                  relief_m: float = 3.0, cache_tiles: int = 512):
    """(renderer, terrain) over the procedural terrain (hills of +-``relief_m`` m; 0 = flat)
    or a user's orthophoto; ``cache_tiles``: the tile atlas' capacity."""
    from sim.render import Renderer, RenderOptions
    from sim.terrain import OrthoTerrain, ProceduralTerrain
    # 512 tiles (~135 MB of atlas): the whole square mission's tiles at every level fit, so none
    # is evicted and made again (the default 192 made ~290 tiles over the square, ~30 ms each)
    terrain = (OrthoTerrain(map_path, mpp, cache_tiles=cache_tiles) if map_path
               else ProceduralTerrain(seed=seed, mpp=mpp, cache_tiles=cache_tiles, relief_m=relief_m))
    opts = RenderOptions.hard(seed) if preset == "hard" else RenderOptions.clean()
    return Renderer(terrain, opts), terrain


class World:
    """One SITL run (see the module docstring): ``await World(settings, opts, ...).run()``.

    ``progress(core, info)`` is called about once per simulated second. :meth:`run` raises
    WorldError for fatal problems (the partial metrics are in ``err.metrics`` and the core in
    ``err.core``)."""

    def __init__(self, settings: SimSettings, opts: RunOptions, *, renderer=None, terrain=None,
                 camera=None, stop: asyncio.Event | None = None, progress=None, log=print):
        if camera is None:
            from companion.config import Config
            from companion.core.geometry import Camera
            camera = Camera.from_config(Config().camera)
        self.settings, self.opts = settings, opts
        self.renderer, self.terrain, self.camera = renderer, terrain, camera
        self.stop = stop or asyncio.Event()
        self.progress, self.log = progress, log
        self.h_home, ground = terrain_ground(terrain) if terrain is not None else (0.0, None)
        self.core = make_core(settings, ground)
        self.realtime = not opts.lockstep
        self.rendering = renderer is not None and opts.render
        self.wall0 = time.monotonic()
        self.info = dict(frames_published=0, frames_answered=0, frames_unanswered=0, render_ms=[],
                         latency_ms=[], usec_mismatch=0, usec_late=0, render_skipped=0, stop_reason="",
                         realtime_behind_max_s=0.0, realtime_slipped_s=0.0)
        self.prof = dict(physics_s=0.0, mavlink_out_s=0.0, wait_answer_s=0.0)
        self.pending: dict[int, tuple] = {}     # seq -> (t_capture, wall time published)
        self._host_sim: deque = deque(maxlen=600)   # (host time published, capture) per frame
        self.vpe_by_usec: dict[int, object] = {}
        self.vo_docs: list = []                 # the companion's per-frame VO telemetry
        self.answers: asyncio.Queue = asyncio.Queue()
        self.last_answer: float | None = None   # realtime: wall time of the last VPE or telemetry
        self.link = self.bus = self._tel_sub = self._hb = self._executor = self._truth = None
        self._next_systime = 0.0

    # ---- the run ---------------------------------------------------------------------------
    async def run(self) -> dict:
        """Fly the mission until it ends, ``stop`` is set or a fatal error; return the metrics
        (with the core under ``"_core"``)."""
        await self._open()
        core = self.core
        try:
            prewarm = self._start_prewarm()
            await self._wait_companion()
            await self._wait_prewarm(prewarm)
            reason = await self._fly()
            await self._last_answers()
        except WorldError as e:
            e.metrics = self.summary(str(e))
            e.core = core
            raise
        except (FloatingPointError, ArithmeticError, ValueError, np.linalg.LinAlgError) as e:
            err = WorldError(f"the simulation diverged at t = {core.t:.2f} s: {type(e).__name__}: {e}")
            err.metrics = self.summary(str(err))
            err.core = core
            raise err from None
        finally:
            await self._close()
        out = self.summary(reason)
        out["_core"] = core
        return out

    async def _open(self) -> None:
        """The autopilot stand-in's MAVLink endpoint, the frame bus, the subscriber to the
        companion's VO telemetry, the HEARTBEAT task."""
        from sim.autopilot import AutopilotLink
        from sim.framebus import FramePublisher
        opts, core = self.opts, self.core
        # TIMESYNC is answered with sim time, like every time_boot_ms: the autopilot's clock. In
        # lockstep that clock runs at whatever rate rendering + VO allow, which the companion's
        # clock filter reports as not fitting a line (it then uses nothing of it: its frames are
        # stamped in sim time). PX4's side is different: PX4 maps the companion's usec with its
        # own TIMESYNC, which needs a clock that runs with the host's; so in lockstep the PX4
        # flavour keeps its TIMESYNC on the host's clock and converts what it maps back to sim
        # time through the record of when the sim was where (_sim_at).
        ts_clock = to_clock = None
        if opts.lockstep and self.settings.autopilot == "px4":
            ts_clock, to_clock = time.monotonic, self._sim_at
        self.link = AutopilotLink(opts.mavlink_port, lambda: core.t, flavour=self.settings.autopilot,
                                  host=opts.mavlink_host, timesync_clock=ts_clock,
                                  timesync_to_clock=to_clock)
        try:
            await self.link.start()
        except RuntimeError as e:
            raise WorldError(str(e)) from None
        try:
            self.bus = FramePublisher(opts.vehicle, opts.zenoh_listen, opts.zenoh_connect, opts.jpeg_quality)
        except Exception as e:
            self.link.close()
            raise WorldError(f"frame bus: cannot open Zenoh on {list(opts.zenoh_listen)} ({e}); is the "
                             "port in use? choose another with --zenoh-port") from None
        self._truth = _truth_publisher(self.bus, opts.vehicle, self.terrain, core)   # for a dashboard
        loop = asyncio.get_running_loop()

        def on_telemetry(sample):
            try:
                doc = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            loop.call_soon_threadsafe(self.answers.put_nowait, doc)
        self._tel_sub = self.bus.session.declare_subscriber(f"companion/{opts.vehicle}/vo", on_telemetry)
        self._hb = asyncio.create_task(self._heartbeat())

    async def _heartbeat(self) -> None:
        while True:
            self.link.send_heartbeat()          # wall clock: the link's liveness
            await asyncio.sleep(1.0)

    async def _close(self) -> None:
        self._hb.cancel()
        try:
            await self._hb
        except (asyncio.CancelledError, Exception):
            pass
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        try:
            self._tel_sub.undeclare()
        except Exception:
            pass
        self._truth.close()
        self.bus.close()
        self.link.close()

    # ---- before take-off -------------------------------------------------------------------
    def _start_prewarm(self):
        """Render once (the first frame compiles the renderer's kernels: seconds, not inside
        the flight), then make the mission's terrain tiles in a thread while the companion
        starts; the flight starts once both are done. The future, or None."""
        if not self.rendering:
            return None
        from companion.core.types import Attitude
        renderer, camera, terrain = self.renderer, self.camera, self.terrain
        renderer.render(camera, np.array([0.0, 0.0, -20.0 - self.h_home]), Attitude(0.0, 0.0, 0.0))
        if not self.opts.prewarm:
            return None
        poses = self.core.prewarm_poses(self.h_home)

        def warm():
            t0 = time.perf_counter()
            g0 = getattr(getattr(terrain, "cache", None), "generated", 0)
            for p in poses:
                if self.stop.is_set():
                    break
                renderer.render(camera, p, Attitude(0.0, 0.0, 0.0))
            g1 = getattr(getattr(terrain, "cache", None), "generated", 0)
            return dict(poses=len(poses), tiles=g1 - g0, s=round(time.perf_counter() - t0, 2))
        ex = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="prewarm")
        fut = asyncio.get_running_loop().run_in_executor(ex, warm)
        ex.shutdown(wait=False)
        return fut

    async def _wait_companion(self) -> None:
        """Until the companion's HEARTBEAT is on MAVLink and a subscriber on the frame key, at
        most ``connect_timeout_s``; then WorldError naming what is missing."""
        opts, link, bus = self.opts, self.link, self.bus
        if not opts.wait_companion:
            return
        t_end = time.monotonic() + opts.connect_timeout_s
        while not (link.companion_seen and bus.subscribed):
            if self.stop.is_set():
                raise WorldError("stopped while waiting for the companion")
            if time.monotonic() > t_end:
                missing = []
                if not link.companion_seen:
                    missing.append(f"no HEARTBEAT on MAVLink udp 127.0.0.1:{opts.mavlink_port} "
                                   f"(start it with --mavlink udpout:127.0.0.1:{opts.mavlink_port})")
                if not bus.subscribed:
                    missing.append(f"no subscriber on Zenoh key {bus.key} (connect it with "
                                   f"--zenoh-connect {opts.zenoh_listen[0]})")
                raise WorldError(f"no companion after {opts.connect_timeout_s:.0f} s: " + "; ".join(missing))
            self.send_telemetry()
            await asyncio.sleep(0.05)
        self.log(f"sim: companion connected (system {link.companion_ids}), flying {self.core.mission.name}")

    async def _wait_prewarm(self, prewarm) -> None:
        if prewarm is None:
            return
        t_w = time.monotonic()
        while not prewarm.done():
            if self.stop.is_set():
                raise WorldError("stopped while making the terrain tiles")
            self.send_telemetry()
            await asyncio.sleep(0.05)
        self.info["prewarm"] = dict(prewarm.result(), waited_s=round(time.monotonic() - t_w, 2))
        self.log(f"sim: terrain tiles made before take-off: {self.info['prewarm']}")

    # ---- the flight ------------------------------------------------------------------------
    async def _fly(self) -> str:
        """Frame by frame until the mission ends; the stop reason."""
        core, opts, info = self.core, self.opts, self.info
        if self.rendering:
            self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="render")
        self._rate = self.opts.clock_rate if self.realtime else 1.0
        self._wall_fly0 = time.monotonic() - core.t / self._rate
        if self.realtime:
            self.wall0 = self._wall_fly0
        self._rt0 = self._wall_fly0          # realtime: wall time of sim time 0 (slips, see max_behind_s)
        # realtime: while the sim is behind the wall clock it skips frames, but never leaves the
        # companion longer than this without one (a 1.7 s gap under load made the VO lose track
        # and re-initialise 3.7 m off; the sim then lags a little longer)
        self._max_gap_s = max(0.2, 2.0 / self.settings.fps)
        self._last_render_t = -1e9
        self._missed = 0
        self._last_frame: tuple | None = None    # (seq, t_capture) published, answer not yet taken
        next_progress = 0.0
        while not core.finished:
            if self.stop.is_set():
                return "interrupted"
            await self._physics_until(core.camera.next_t)
            if core.finished:
                break
            if not core.camera.due(core.t):
                continue
            k, t_cap = core.camera.index, core.camera.last
            t_host = time.monotonic()            # a camera on the host would stamp this
            img = await self._render(t_cap, k) if self.rendering else None
            if opts.lockstep and self._last_frame is not None:
                await self._lockstep_answer(self._last_frame[0])
            self.take_vision()
            if img is not None:
                self._publish(img, t_cap, k, t_host)
            self._check_companion_alive()
            if self.progress is not None and core.t >= next_progress:
                next_progress = core.t + 1.0
                self.progress(core, info)
        if core.finished and not core.runner.done:
            return f"time limit {self.settings.t_max:.0f} s reached before the mission ended"
        return "mission complete"

    async def _physics_until(self, t_next: float) -> None:
        """Physics up to ``t_next``, telemetry out every ~10 ms of sim time; lockstep paced by
        ``max_speed``, realtime by the wall clock (giving up what is behind by more than
        ``max_behind_s``)."""
        core, opts, info, prof = self.core, self.opts, self.info, self.prof
        while core.t + 1e-9 < t_next and not core.finished:
            tp0 = time.perf_counter()
            core.advance_to(min(t_next, core.t + 0.01))
            tp1 = time.perf_counter()
            self.send_telemetry()
            prof["physics_s"] += tp1 - tp0
            prof["mavlink_out_s"] += time.perf_counter() - tp1
            if opts.lockstep and opts.max_speed > 0:
                ahead = core.t / opts.max_speed - (time.monotonic() - self._wall_fly0)
                if ahead > 0.002:
                    await asyncio.sleep(ahead)
                elif core.k % 40 == 0:
                    await asyncio.sleep(0)
            if self.realtime:
                # sim time runs at clock_rate x the wall clock (lag in sim seconds)
                lag = core.t - self._rate * (time.monotonic() - self._rt0)
                info["realtime_behind_max_s"] = max(info["realtime_behind_max_s"], -lag)
                if -lag > opts.max_behind_s:
                    info["realtime_slipped_s"] += -lag - opts.max_behind_s
                    self._rt0 += (-lag - opts.max_behind_s) / self._rate
                    lag = -opts.max_behind_s
                # always yield: MAVLink callbacks and the heartbeat must run even when the
                # sim is catching up with the wall clock
                await asyncio.sleep(max(lag / self._rate, 0.0))
                self._realtime_answers()

    async def _render(self, t_cap: float, k: int):
        """Frame ``k`` at its capture time from the true pose (in the render thread), or None
        when realtime skips it (the sim more than a frame behind the wall clock, and the last
        frame less than ``max_gap_s`` ago)."""
        info = self.info
        if (self.realtime and self._rate * (time.monotonic() - self._rt0) - t_cap > 1.0 / self.settings.fps
                and t_cap - self._last_render_t < self._max_gap_s - 1e-6):
            info["render_skipped"] += 1      # the sim fell behind the wall clock
            return None
        self._last_render_t = t_cap
        try:
            img, ms = await asyncio.get_running_loop().run_in_executor(self._executor, self._render_truth, k)
        except Exception as e:
            s = self.core.truth
            raise WorldError(f"renderer failed at t = {self.core.t:.2f} s, position "
                             f"{np.round(s.position, 2).tolist()}, attitude (deg) "
                             f"{np.round(np.degrees(s.attitude), 1).tolist()}: {e}") from None
        info["render_ms"].append(ms)
        return img

    def _render_truth(self, k: int):
        from companion.core.types import Attitude
        s = self.core.truth
        p = s.position.copy()
        p[2] -= self.h_home
        t0 = time.perf_counter()
        img = self.renderer.render(self.camera, p, Attitude(*s.attitude), s.velocity, s.rates, k)
        return img, (time.perf_counter() - t0) * 1e3

    async def _lockstep_answer(self, seq: int) -> None:
        """Wait for frame ``seq``'s answer (the VO ran while we rendered the next one) and fuse
        its estimate; WorldError after ``max_missed`` unanswered frames in a row."""
        opts, info = self.opts, self.info
        tw0 = time.perf_counter()
        ok = await _await_answer(seq, self.answers, self.vo_docs, self.link, opts.answer_timeout_s, self.stop)
        if ok:
            # the VPE may trail the telemetry message by a moment: wait for it briefly
            if self.vo_docs[-1].get("sent"):
                t_us = int(round(self.pending[seq][0] * 1e6))
                t_end = time.monotonic() + 0.5
                while t_us not in self.vpe_by_usec and time.monotonic() < t_end:
                    self.take_vision()
                    if t_us in self.vpe_by_usec:
                        break
                    await asyncio.sleep(0.001)
            self.take_vision()
            info["frames_answered"] += 1
            self._missed = 0
        self.prof["wait_answer_s"] += time.perf_counter() - tw0    # with the VPE's wait
        if not ok:
            info["frames_unanswered"] += 1
            self._missed += 1
            if self._missed >= opts.max_missed:
                raise WorldError(f"the companion stopped answering: {self._missed} frames in a row "
                                 f"without a result within {opts.answer_timeout_s:.1f} s each (is it "
                                 f"still running, is the Zenoh peer there?)")
        self.pending.pop(seq, None)

    def _sim_at(self, t_host: float) -> float:
        """Lockstep: the sim time at host time ``t_host``. The sim stands still at a frame's
        capture time from when it reached it until the frame is out (rendered, the previous
        answer taken), so a time after frame k was published and before frame k+1 was is frame
        k's capture time: the latest (published, capture) pair at or before ``t_host``. Before
        the first frame, the host time shifted to it."""
        pairs = self._host_sim
        if not pairs:
            return t_host
        i = bisect.bisect_right([p[0] for p in pairs], t_host)
        if i == 0:
            return pairs[0][1] - (pairs[0][0] - t_host)
        return pairs[i - 1][1]

    def _publish(self, img, t_cap: float, k: int, t_host: float | None = None) -> None:
        """Frame ``k`` on the bus, right after an attitude sample at its capture time; stamped
        ``t_cap`` (sim time) or, with ``frame_clock = 'host'``, ``t_host`` (the host's
        CLOCK_MONOTONIC when the sim reached the capture)."""
        self.core.emit_attitude(force=True)   # a sample at the capture time goes out first
        self.send_telemetry()
        if self.opts.frame_clock == "host" and t_host is not None:
            self.bus.publish(img, t_host, k, host_clock=True)
        else:
            self.bus.publish(img, t_cap, k)
        self.info["frames_published"] += 1
        self.pending[k] = (t_cap, time.monotonic())
        self._host_sim.append((time.monotonic(), t_cap))   # lockstep PX4 TIMESYNC (_sim_at)
        self._last_frame = (k, t_cap)
        if len(self.pending) > 64:
            for s_old in sorted(self.pending)[:-64]:
                self.pending.pop(s_old)

    def _check_companion_alive(self) -> None:
        """WorldError when the companion's HEARTBEAT stopped for 5 s, or (realtime) nothing came
        back for twice the answer timeout while frames were published."""
        opts, link = self.opts, self.link
        if link.companion_seen and opts.wait_companion and time.monotonic() - link.companion_seen > 5.0:
            raise WorldError("the companion's HEARTBEAT stopped (nothing for 5 s): it exited or "
                             "the MAVLink link broke")
        quiet_s = opts.answer_timeout_s * 2
        if (self.realtime and opts.wait_companion and self.last_answer is not None
                and time.monotonic() - self.last_answer > quiet_s):
            raise WorldError(f"the companion stopped answering: no estimate and no VO telemetry for "
                             f"{quiet_s:.0f} s while frames were published (is the Zenoh peer still "
                             f"there?)")

    async def _last_answers(self) -> None:
        """The last frame's answer (lockstep), the answers still on their way (realtime)."""
        if self.stop.is_set():
            return
        if self.opts.lockstep and self._last_frame is not None:
            if await _await_answer(self._last_frame[0], self.answers, self.vo_docs, self.link, 1.0, self.stop):
                self.info["frames_answered"] += 1
            await asyncio.sleep(0.05)
            self.take_vision()
        if self.realtime:
            # the last frames' answers are still on their way (one VO time + transport)
            await asyncio.sleep(0.3)
            self._realtime_answers()

    # ---- MAVLink in and out ----------------------------------------------------------------
    def send_telemetry(self) -> None:
        """The core's outbox to MAVLink (ATTITUDE, AHRS2, SCALED_IMU, DISTANCE_SENSOR), the
        armed / landed state, SYSTEM_TIME (1 Hz of sim time), GLOBAL_POSITION_INT once an origin
        is set (5 Hz); applies the stream-rate requests."""
        core, link, settings = self.core, self.link, self.settings
        link.set_state(core.armed, core.landed_state)     # HEARTBEAT at once when it changes
        if core.t >= self._next_systime or core.t < self._next_systime - 1.0:
            self._next_systime = core.t + 1.0
            link.send_system_time(core.t)
        for smp in core.outbox:
            if smp.kind == "attitude":
                link.send_attitude(smp.t, *smp.data)
            elif smp.kind == "ahrs2":
                link.send_ahrs2(smp.data[0], -core.ekf.pos[2])
            elif smp.kind == "imu":
                link.send_scaled_imu(smp.t, *smp.data)
            elif smp.kind == "distance":
                r, lo, hi = smp.data
                link.send_distance(smp.t, r, lo, hi, below_min=core.rf.true_range(core.truth) < lo)
        core.outbox.clear()
        while link.rate_requests:
            stream, hz = link.rate_requests.popleft()
            if hz is None or stream not in core.rates:
                continue
            default = dict(attitude=settings.attitude_hz, ahrs2=settings.ahrs2_hz,
                           imu=settings.scaled_imu_hz, distance=settings.distance_hz)[stream]
            core.set_rate(stream, default if hz < 0 else min(hz, settings.physics_hz))
        if link.origin is not None and core.k % int(settings.physics_hz / 5) == 0:
            link.send_global_position(core.t, core.ekf.pos, core.ekf.vel, core.ekf.attitude[2])
        if core.ekf.initialized and core.k % int(settings.physics_hz / 5) == 0:
            link.send_local_position(core.t, core.ekf.pos, core.ekf.vel)
        self._truth.update(core.t, core.truth, core.ekf.pos, time.monotonic())

    def take_vision(self) -> None:
        """Fuse the VISION_POSITION_ESTIMATEs that arrived, each at its capture time; match them
        to their frame (latency, usec checks)."""
        info = self.info
        while not self.link.vision.empty():
            vm = self.link.vision.get_nowait()
            if vm.name != "VISION_POSITION_ESTIMATE":
                continue
            t_cap = vm.t_sample              # the autopilot's stamp (PX4: its timesync map)
            # by usec and by the stand-in's stamp: PX4's usec is on the companion's clock, and in
            # lockstep its stamp is the frame's capture time (_sim_at), which the answer waits for
            self.vpe_by_usec[vm.usec] = self.vpe_by_usec[int(round(t_cap * 1e6))] = vm
            self.core.fuse_vision(t_cap, vm.position, vm.covariance, vm.reset_counter, self.core.t,
                                  yaw=vm.attitude[2])
            seq = next((s for s, (tc, _) in self.pending.items() if abs(tc - t_cap) < 0.0015), None)
            if seq is None:
                info["usec_mismatch"] += 1
            else:
                tc, wall_pub = self.pending[seq]
                info["latency_ms"].append((time.monotonic() - wall_pub) * 1e3)
                if abs(t_cap - tc) * 1e3 > self.opts.max_latency_ms:
                    info["usec_late"] += 1

    def _realtime_answers(self) -> None:
        """Realtime: take the estimates and the companion's per-frame telemetry that arrived;
        every telemetry message with a frame sequence is one frame the companion processed
        (the frames it had no time for never get one: dropped)."""
        n0 = self.link.stats.get("vision_decoded", 0), len(self.vo_docs)
        self.take_vision()
        while not self.answers.empty():
            d = self.answers.get_nowait()
            self.vo_docs.append(d)
            if d.get("wire_seq") is not None:
                self.info["frames_answered"] += 1
        if (self.link.stats.get("vision_decoded", 0), len(self.vo_docs)) != n0:
            self.last_answer = time.monotonic()

    # ---- the metrics -----------------------------------------------------------------------
    def summary(self, reason: str) -> dict:
        """The core's metrics plus the run's: clock, frames, latency, link, VO, profile."""
        info, core, realtime = self.info, self.core, self.realtime
        info["stop_reason"] = reason
        m = core.metrics()
        m["clock"] = "realtime" if realtime else "lockstep"
        m["wall_s"] = round(time.monotonic() - self.wall0, 2)
        m["frames"] = dict(due=core.camera.index + 1,     # capture times reached: published + skipped
                           published=info["frames_published"], answered=info["frames_answered"],
                           unanswered=info["frames_unanswered"], render_skipped=info["render_skipped"],
                           realtime_behind_max_s=(round(info["realtime_behind_max_s"], 3)
                                                  if realtime else None),
                           realtime_slipped_s=(round(info["realtime_slipped_s"], 3)
                                               if realtime else None),
                           render_ms_p50=_percentile(info["render_ms"], 50),
                           render_ms_p90=_percentile(info["render_ms"], 90),
                           tiles_generated=getattr(getattr(self.terrain, "cache", None), "generated", None),
                           # of which read from the on-disk tile cache (sim/tile_store.py)
                           tiles_from_disk_cache=getattr(getattr(self.terrain, "store", None), "hits", None))
        m["latency_ms"] = dict(p50=_percentile(info["latency_ms"], 50), p99=_percentile(info["latency_ms"], 99))
        m["link"] = dict(self.link.stats, usec_mismatch=info["usec_mismatch"], usec_late=info["usec_late"],
                         malformed_examples=self.link.malformed_examples)
        m["stop_reason"] = reason
        m["vo"] = _vo_summary(self.vo_docs)
        m["prewarm"] = info.get("prewarm")
        ru = resource.getrusage(resource.RUSAGE_SELF)
        m["profile"] = dict({k: round(v, 2) for k, v in self.prof.items()},
                            render_s=round(sum(info["render_ms"]) / 1e3, 2),
                            vo_s=round(sum((d.get("vo_ms") or 0) for d in self.vo_docs) / 1e3, 2),
                            sim_cpu_s=round(ru.ru_utime + ru.ru_stime, 2),
                            note="wall seconds in the sim's loop (physics = JSBSim + sensors + EKF; "
                                 "wait_answer = lockstep wait for the companion); vo_s = the "
                                 "companion's VO time from its telemetry")
        return m


async def run_world(settings: SimSettings, opts: RunOptions, **kw) -> dict:
    """Fly ``settings.mission`` (see :class:`World`; keywords: renderer, terrain, camera, stop,
    progress, log); the metrics, with the core under ``"_core"``."""
    return await World(settings, opts, **kw).run()


def _truth_publisher(bus, vehicle: str, terrain, core):
    """sim.truthbus.TruthPublisher on the frame bus' session, with the ground's picture under
    the mission when there is a terrain."""
    from sim.truthbus import TruthPublisher, map_image
    tp = TruthPublisher(bus.session, vehicle)
    if terrain is not None:
        try:
            img, north, east = map_image(terrain, core.mission.waypoints)
            tp.set_map(img, north, east, getattr(terrain, "source", "procedural"))
        except Exception as e:  # the map is a nicety: never stop the sim for it
            print(f"sim: no map for the dashboard ({e})")
    return tp


async def _await_answer(seq: int, answers: asyncio.Queue, docs: list, link, timeout: float,
                        stop: asyncio.Event) -> bool:
    """Wait for the companion's per-frame telemetry message for frame ``seq``."""
    t_end = time.monotonic() + timeout
    while True:
        while not answers.empty():
            d = answers.get_nowait()
            docs.append(d)
            ws = d.get("wire_seq")
            if ws is not None and ws >= seq:
                return True
        left = t_end - time.monotonic()
        if left <= 0 or stop.is_set():
            return False
        try:
            d = await asyncio.wait_for(answers.get(), timeout=min(left, 0.2))
        except asyncio.TimeoutError:
            continue
        docs.append(d)
        ws = d.get("wire_seq")
        if ws is not None and ws >= seq:
            return True


def _vo_summary(docs: list, band=(700, 1300)) -> dict:
    if not docs:
        return {}
    st = [d.get("status") for d in docs]
    feats = np.array([d.get("features") or 0 for d in docs], float)
    # the adaptive SURF band is about detections: with the KLT tracker the count between
    # keyframes is the tracked points, so the share is taken over keyframes (all frames if none)
    kf = np.array([bool(d.get("keyframe")) for d in docs])
    det = feats[kf] if kf.any() else feats
    ok = [s in ("ok", "init") for s in st]
    return dict(results=len(docs), tracked=int(sum(ok)),
                lost=int(sum(1 for s in st if s == "lost")),
                keyframes=int(sum(1 for d in docs if d.get("keyframe"))),
                features_in_band=round(float(np.mean((det >= band[0]) & (det <= band[1]))), 3),
                vo_ms_p50=_percentile([d.get("vo_ms") or 0 for d in docs], 50),
                dropped=int(max((d.get("dropped") or 0) for d in docs)),
                statuses={s: st.count(s) for s in set(st) if s})
