"""The on-board service: frames + MAVLink in, VISION_POSITION_ESTIMATE out (asyncio).

This file only wires the parts together (docs/architecture.md, "companion/service"):

* :class:`~companion.service.link.MavlinkLink` -- the transport (udp/tcp/serial, signing);
* :class:`~companion.service.autopilot.AutopilotSession` -- discovery, heartbeat, armed/landed,
  reboots, stream requests, origin; routes the autopilot's messages to
* :class:`~companion.service.clock.TimeSync` (TIMESYNC, clock mapping) and the attitude and
  altitude feeds (:mod:`companion.service.feeds`);
* :class:`~companion.service.pipeline.FramePipeline` -- frame -> VO in the worker thread (and,
  with ``[map] dir``, map fixes on their own worker, :class:`companion.core.map.MapAid`);
* :class:`companion.core.output.OutputPolicy` -- the pure output rules (covariance, landed hold,
  lost, jumps, reset_counter, fill, time base);
* :class:`~companion.service.mavlink_out.MavlinkOut` -- encoding, STATUSTEXT, our HEARTBEAT;
* the flight log, the telemetry and systemd's notifier.

One event loop runs the link and a few periodic tasks (heartbeat, TIMESYNC, streams, origin,
fill, stats/watchdog); the VO runs in one worker thread. Time: everything from the autopilot is
kept in its boot time (``t_ap``, s); a frame stamped on the companion's monotonic clock is mapped
into it with TIMESYNC, one stamped in autopilot time (the SITL's) is used as it is.
"""
from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque

import numpy as np

from companion.config import Config
from companion.core.output import SEVERITY_INFO, SEVERITY_WARNING, OutputPolicy

from .autopilot import AutopilotSession
from .clock import TimeSync
from .feeds import AltitudeFeed, AttitudeFeed
from .frames import CLOCK_AUTOPILOT, FrameSource, open_source
from .link import MavlinkLink, load_signing_key, mavlink2
from .mavlink_out import MavlinkOut
from .pipeline import FramePipeline
from .records import est_record, telemetry_doc
from .sdnotify import Notifier
from .telemetry import status_loop, vo_extra

__all__ = ["Service", "ServiceError"]

log = logging.getLogger("companion.service")


class ServiceError(RuntimeError):
    """A fatal problem at start (bad link URL, port in use, signing key, frame source)."""


class Service:
    """The on-board service. ``await Service(cfg, ...).run(stop)`` until ``stop`` (an
    asyncio.Event) is set.

    estimator: an object with ``process(frame, t, attitude, altitude) -> Estimate`` (default:
    ``companion.core.odometry.make_estimator(config=cfg)``, created when a frame source is
    configured). frames: a frame source spec (overrides ``[frames] source``) or a FrameSource.
    lockstep: one output per processed frame, no extrapolated fill, telemetry for every frame.
    """

    def __init__(self, cfg: Config, *, estimator=None, frames: str | FrameSource | None = None,
                 lockstep: bool = False, exit_at_end: bool = False):
        self.cfg = cfg
        self.mc = cfg.mavlink
        self.lockstep = lockstep
        self._bad_frames = 0            # frames dropped on arrival (bad_size, wire_errors) so far
        self._bad_said = False
        self.exit_at_end = exit_at_end
        self.estimator = estimator
        self.frames_spec = frames if frames is not None else cfg.frames.source
        self.source: FrameSource | None = None
        self.link: MavlinkLink | None = None
        self.flightlog = None
        self.telemetry = None
        self.pipeline: FramePipeline | None = None
        self.notifier = Notifier()
        self.timesync = TimeSync(self.mc, self._send)
        self.attitude = AttitudeFeed(cfg, lockstep)
        self.altitude = AltitudeFeed(self.mc, 2.0 * cfg.odometry.low_altitude.min_m)
        self.policy = OutputPolicy.from_config(cfg)
        self.out = MavlinkOut(cfg.output, self._send, self._event)
        self.autopilot = AutopilotSession(cfg, timesync=self.timesync, attitude=self.attitude,
                                          altitude=self.altitude, send=self._send, event=self._event,
                                          on_reboot=self.policy.on_reboot, lockstep=lockstep)
        self.latencies: deque = deque(maxlen=2000)     # capture -> wire, ms (our clock's frames)
        self._stopping = False
        self.fatal: str | None = None
        self.started_at = time.monotonic()

    # ------------------------------------------------------------------ views
    @property
    def time_base(self) -> str:
        return self.policy.time_base

    @property
    def clock(self):
        """The autopilot clock filter (companion.service.timesync.ClockFilter)."""
        return self.timesync.clock

    @property
    def landed(self) -> bool:
        """The held pose is sent now: ``[output] landed_hold`` and the autopilot says disarmed
        or on the ground."""
        return self.cfg.output.landed_hold and self.autopilot.on_ground(time.monotonic())

    @property
    def stats(self) -> dict:
        """Every unit's counters in one dict (a snapshot)."""
        s = dict(self.policy.stats)
        for part in (self.autopilot, self.attitude, self.out, self.pipeline):
            if part is not None:
                s.update(part.stats)
        s.setdefault("frames_processed", 0)
        s.setdefault("vo_errors", 0)
        return s

    # ------------------------------------------------------------------ setup
    async def start(self) -> None:
        """Open everything; raises ServiceError with the reason on a fatal problem."""
        key = None
        if self.mc.signing_key:
            try:
                key = load_signing_key(self.mc.signing_key)
            except ValueError as e:
                raise ServiceError(str(e)) from None
        try:
            self.link = MavlinkLink(self.mc.url, system_id=self.mc.system_id or 1,
                                    component_id=self.mc.component_id, signing_key=key,
                                    on_message=self.autopilot.on_message, on_event=self._on_link_event,
                                    reconnect_min_s=self.mc.reconnect_min_s,
                                    reconnect_max_s=self.mc.reconnect_max_s)
            self.autopilot.link = self.link
            await self.link.start()
        except (ValueError, OSError) as e:
            raise ServiceError(f"MAVLink {self.mc.url}: {e}") from None
        if self.mc.target_system and not self.mc.system_id:
            self.link.system_id = self.mc.target_system
        if self.cfg.log.dir:
            from companion.core.geometry import Camera
            from .flightlog import FlightLog, last_sent
            self._resume_from(last_sent(self.cfg.log.dir))
            try:
                self.flightlog = FlightLog(self.cfg.log.dir, self.cfg.log.max_bytes, self.cfg.log.fsync_s,
                                           self.cfg.log.keep_files, self.cfg.log.frames_every,
                                           Camera.from_config(self.cfg.camera))
            except OSError as e:
                raise ServiceError(str(e)) from None
            self.flightlog.write("start", config=self.cfg.to_dict(), url=self.mc.url,
                                 frames=str(self.frames_spec), time_base=self.time_base)
        if self.cfg.telemetry.enabled or self.lockstep:
            from .telemetry import Telemetry
            t = self.cfg.telemetry
            try:
                self.telemetry = Telemetry(t.vehicle, t.listen, t.connect,
                                           1e6 if self.lockstep else t.rate_hz,
                                           vo_key=t.key.format(vehicle=t.vehicle), frame_hz=t.frame_hz,
                                           frame_width=t.frame_width, frame_quality=t.frame_quality)
                if t.ap_position_hz > 0:        # the autopilot's own position, for a watcher
                    self.autopilot.extra_streams[mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = t.ap_position_hz
            except Exception as e:
                raise ServiceError(f"telemetry: cannot open Zenoh ({e})") from None
        if self.frames_spec:
            await self._start_frames()
        log.info("started: mavlink %s (%s, local %s), frames %s, estimator %s, time base %s%s",
                 self.mc.url, self.mc.autopilot, self.link.local_address,
                 self.source.describe() if self.source else "none",
                 type(self.estimator).__name__ if self.estimator is not None else "none", self.time_base,
                 ", signing on" if key else "")

    async def _start_frames(self) -> None:
        if isinstance(self.frames_spec, FrameSource):
            self.source = self.frames_spec
        else:
            try:
                self.source = open_source(self.frames_spec, self.cfg)
            except Exception as e:
                raise ServiceError(str(e)) from None
        if self.estimator is None:
            try:
                from companion.core.odometry import make_estimator
                self.estimator = make_estimator(config=self.cfg)
            except ImportError as e:
                raise ServiceError(f"the VO core ([output] estimator = {self.cfg.output.estimator!r}) "
                                   f"is not available: {e}") from None
        self.pipeline = FramePipeline(self.cfg, self.source, self.estimator, timesync=self.timesync,
                                      attitude=self.attitude, altitude=self.altitude,
                                      on_result=self._on_result, event=self._event,
                                      flightlog=self.flightlog, notifier=self.notifier,
                                      telemetry=self.telemetry, map_aid=self._map_factory(),
                                      on_fix=self._on_fix)
        self.pipeline.resume = getattr(self, "_resume", None)
        try:
            self.source.start()
        except Exception as e:
            raise ServiceError(str(e)) from None
        await self.pipeline.warm_up()

    def _resume_from(self, prev: dict | None) -> None:
        """A restart (a crash, a power cut) with a flight log: the autopilot's EKF must see a
        new series, so reset_counter starts one past the last one sent; and the VO continues
        from the last position sent (the pipeline decides at the first frame, by the time
        passed: ``[output] resume_max_s``) rather than from a new origin."""
        if not prev:
            return
        self.policy.reset_offset = (int(prev.get("reset") or 0) + 1) & 0xFF
        self._event(f"restarted after a previous run (last estimate sent: reset_counter "
                    f"{prev.get('reset')}): reset_counter now starts at {self.policy.reset_offset}")
        # the log writes NaN as null: a record without a finite position and horizontal
        # variance is no pose to continue from (and must not stop the start-up)
        var = [v for v in (prev.get("var") or [])[:2]
               if isinstance(v, (int, float)) and math.isfinite(v)]
        pos = (prev.get("x"), prev.get("y"))
        if var and all(isinstance(v, (int, float)) and math.isfinite(v) for v in pos):
            self._resume = dict(pos=pos, var=max(var), t=prev.get("t"), t_ap=prev.get("t_ap"),
                                wall=prev.get("wall"))

    def _map_factory(self):
        """None without ``[map] dir``; else a () -> MapAid | None that makes the MapAid once the
        VO frame's origin on the earth is known: ``[mavlink] origin`` (the EKF origin we send),
        or the autopilot's GPS_GLOBAL_ORIGIN. The map is loaded (memory-mapped) here, at start,
        so a bad package is a start error."""
        if not self.cfg.map.dir:
            return None
        from companion.core.geometry import Camera
        from companion.core.map import MapAid
        from companion.io.mapfile import MapFormatError, load_map
        try:
            raster = load_map(self.cfg.map.dir)
        except MapFormatError as e:
            raise ServiceError(f"[map] dir: {e}") from None
        camera = Camera.from_config(self.cfg.camera)
        told = []

        def make():
            o = self.mc.origin or self.autopilot.ekf_origin
            if not o:
                if not told:
                    told.append(1)
                    self._event("map: no origin yet ([mavlink] origin empty, no GPS_GLOBAL_ORIGIN "
                                "from the autopilot): no fixes until one is known", logging.WARNING)
                return None
            ne = raster.georef.latlon_to_ne(o[0], o[1])
            if raster.contains(ne):
                self._event(f"map {self.cfg.map.dir}: fixes on, origin lat {o[0]:.7f} lon {o[1]:.7f} "
                            f"at map north {ne[0]:.1f} m east {ne[1]:.1f} m")
            else:
                self._event(f"map {self.cfg.map.dir}: the origin lat {o[0]:.7f} lon {o[1]:.7f} is off "
                            f"the map (map north {ne[0]:.0f} m east {ne[1]:.0f} m): no fix until the "
                            f"vehicle is over it (wrong map, or wrong origin?)", logging.WARNING)
            return MapAid(self.cfg.map, raster, camera, ne)
        return make

    def _on_fix(self, fx, status: str) -> None:
        """A fix attempt came back (event loop): flight log record, journal on the first
        accepted one and on resets."""
        aid = self.pipeline.map_aid
        if self.flightlog is not None:
            self.flightlog.write("fix", **dict(fx.to_dict(), final=status))
        st = aid.stats
        if status == "accepted" and st.applied <= 2:
            self._event(f"map: fix accepted ({fx.message})")
        if st.resets and st.resets != getattr(self, "_map_resets", 0):
            self._map_resets = st.resets
            self._event(f"map: correction larger than {self.cfg.map.reset_above_m:g} m applied "
                        f"at once (reset_counter + 1)", logging.WARNING)

    async def run(self, stop: asyncio.Event) -> None:
        await self.start()
        tasks = [asyncio.create_task(c, name=n) for n, c in (
            ("heartbeat", self._heartbeat_loop()), ("timesync", self.timesync.run(self._found)),
            ("streams", self.autopilot.stream_loop()), ("origin", self.autopilot.origin_loop()),
            ("stats", self._stats_loop()), ("fill", self._fill_loop()),
            ("telemetry", status_loop(self)))]
        if self.pipeline is not None:
            at_end = self._at_end(stop) if self.exit_at_end else None
            tasks.append(asyncio.create_task(self.pipeline.run(lambda: self._stopping, at_end),
                                             name="frames"))
        self.notifier.ready("running")
        try:
            waiter = asyncio.create_task(stop.wait())
            pending = set(tasks) | {waiter}
            while waiter in pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                bad = [t for t in done if t is not waiter and not t.cancelled() and t.exception()]
                if bad:
                    t = bad[0]
                    self.fatal = f"task {t.get_name()} failed: {t.exception()!r}"
                    log.error(self.fatal, exc_info=t.exception())
                    break
            waiter.cancel()
        finally:
            self.notifier.stopping()
            # Flag first, then cancel: on Python 3.11 asyncio.wait_for() returns the inner result
            # instead of raising CancelledError when the inner future completes in the same loop
            # iteration as the cancel (CPython gh-86296, fixed in 3.12). The frame loop waits on
            # its frame event that way at 30 Hz, so a cancel could be swallowed and the loop run
            # on; it also checks this flag, so it ends at its next iteration regardless.
            self._stopping = True
            for t in tasks:
                t.cancel()
            # bounded: a task stuck in a blocking call must not hold the stop (SIGTERM <= 2 s)
            if tasks:
                _, stuck = await asyncio.wait(tasks, timeout=1.5)
                for t in stuck:
                    log.warning("task %s did not stop within 1.5 s; leaving it", t.get_name())
            await self.close()

    def _found(self) -> bool:
        return self.autopilot.target_found

    def _at_end(self, stop: asyncio.Event):
        def at_end():
            self._event("frame source ended; stopping (--exit-at-end)")
            stop.set()
        return at_end

    async def close(self) -> None:
        self._stopping = True
        if self.source is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.source.stop, 0.5)
        if self.pipeline is not None:
            self.pipeline.close()
        if self.link is not None:
            await self.link.close()
        if self.telemetry is not None:
            self.telemetry.close()
        if self.flightlog is not None:
            self.flightlog.write("stop", stats=self.stats)
            self.flightlog.close()
        self.notifier.close()

    # ------------------------------------------------------------------ helpers
    def _event(self, text: str, level=logging.INFO, **kw) -> None:
        log.log(level, text)
        if self.flightlog is not None:
            self.flightlog.write("link", event=text, **kw)
        if self.telemetry is not None:
            self.telemetry.event(text, logging.getLevelName(level).lower())

    def _send(self, msg) -> bool:
        return self.link is not None and self.link.send(msg)

    def _on_link_event(self, ev: str) -> None:
        self._event(f"link {self.mc.url}: {ev}")
        self.autopilot.on_link_event(ev)

    # ------------------------------------------------------------------ results
    def _on_result(self, r) -> None:
        """One VO result: the output policy decides, MAVLink out sends, the flight log and the
        telemetry record it."""
        now = time.monotonic()
        cv = self.timesync.variance(r.frame, r.t_local, r.t_ap, self.time_base, r.altitude,
                                    lambda: self.attitude.tilt_rate(r.t_ap), r.estimate.velocity)
        # the clock may have been mapped while the VO worked on the frame
        t_ap = r.t_ap if r.t_ap is not None else self.timesync.to_remote(r.t_local)
        d = self.policy.on_estimate(
            r.estimate, now=now, t_local=r.t_local, t_ap=t_ap, t_vo=r.t_vo, attitude=r.attitude,
            altitude=r.altitude, on_ground=self.autopilot.on_ground(now),
            attitude_yaw=self.attitude.last_yaw, why=r.why, clock_variance=cv)
        for level, text in d.events:
            self._event(text, logging.WARNING if level == "warning" else logging.INFO)
        for text in d.warnings:
            log.warning(text)
        if d.send is not None:
            self.out.estimate(d.send)
        if d.statustext is not None:
            self.out.statustext(*d.statustext)
        # capture -> on the wire for frames stamped on our clock; for frames stamped in autopilot
        # time (the SITL) only arrival -> on the wire is measurable here ("latency_from": "read")
        frame = r.frame
        ours = frame.clock != CLOCK_AUTOPILOT
        lat_ms = (time.monotonic() - (frame.t if ours else frame.t_read)) * 1e3 if d.sent else None
        if lat_ms is not None and ours:
            self.latencies.append(lat_ms)
        rec = est_record(r, d, lat_ms, "capture" if ours else "read")
        if self.flightlog is not None:
            self.flightlog.write("est", **rec)
        if self.telemetry is not None:
            doc = telemetry_doc(r, d, rec, fps=self.pipeline.fps(now),
                                dropped=self.source.slot.dropped if self.source else 0,
                                link_up=self.autopilot.link_up, map_aid=self.pipeline.map_aid)
            doc.update(vo_extra(self, r.attitude, r.altitude))
            self.telemetry.publish(time.monotonic(), doc)

    # ------------------------------------------------------------------ periodic tasks
    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.mc.heartbeat_hz
        wd = self.notifier.watchdog_s
        while True:
            self.out.heartbeat(active=not self.policy.lost)
            self.autopilot.check_heartbeat(time.monotonic())
            self.out.flush_status()
            if wd:
                self.notifier.watchdog()
            await asyncio.sleep(min(period, wd / 2) if wd else period)

    async def _fill_loop(self) -> None:
        """``[output] fill`` (companion.core.output.OutputPolicy.fill), asked 8 times per output
        period; the latency it stamps with is the recent median capture -> wire latency."""
        if self.cfg.output.fill == "none" or self.lockstep:
            return
        period = 1.0 / self.cfg.output.rate_hz
        while True:
            await asyncio.sleep(period / 8)
            recent = list(self.latencies)[-30:]
            lat = float(np.median(recent)) / 1e3 if recent else 0.03
            s = self.policy.fill(time.monotonic(), lat, self.timesync.to_remote)
            if s is not None:
                self.out.estimate(s)

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            now = time.monotonic()
            src = self.source
            if self.pipeline is not None and self.pipeline.check_stall(now):
                self.out.statustext(SEVERITY_WARNING, "companion: camera stalled")
            if src is not None:
                # frames that arrive but are dropped (the wrong size or dtype, broken messages):
                # said once when they start (again after a second without any)
                bad = src.stats.get("bad_size", 0) + src.stats.get("wire_errors", 0)
                if bad > self._bad_frames:
                    if not self._bad_said:
                        self.out.statustext(SEVERITY_WARNING, "companion: bad camera frames dropped")
                    self._bad_said = True
                else:
                    self._bad_said = False
                self._bad_frames = bad
            said = self.timesync.check()
            if said is not None:
                # the clock's source or fit changed: log, flight log and (not in lockstep, whose
                # clock follows the simulation) STATUSTEXT
                line, ok, first = said
                self._event(line, logging.INFO if ok else logging.WARNING, clock=self.timesync.summary())
                st = self.clock.state()
                if not self.lockstep and not ok:
                    self.out.statustext(SEVERITY_WARNING, f"companion: clock {st.fit} "
                                                          f"+-{st.uncertainty_s * 1e3:.0f} ms")
                elif not self.lockstep and not first:
                    self.out.statustext(SEVERITY_INFO, f"companion: clock ok ({st.source})")
            if self.flightlog is not None and int(now) % 5 == 0:
                self.flightlog.write("stats", stats=self.stats, link=self.link.stats,
                                     frames=dict(src.stats, dropped=src.slot.dropped) if src else None,
                                     clock=self.timesync.summary())
            lost = self.policy.lost
            self.notifier.status(f"{'tracking' if not lost else 'not tracking'}; "
                                 f"{self.policy.stats['vpe_sent']} estimates sent")
            if int(now) % 30 == 0 and src is not None:         # a summary line for the journal
                vo = [v for t, v in self.pipeline.vo_times if now - t <= 30.0]
                lat = list(self.latencies)[-300:]
                log.info("%s; link %s; %d results/30 s, %d sent, %d frames dropped, VO p50 %.1f ms, "
                         "capture->wire p50 %.1f ms; %s",
                         "tracking" if not lost else f"not tracking ({self.policy.last_reason[:60]})",
                         "up" if self.autopilot.link_up else "DOWN", len(vo),
                         self.policy.stats["vpe_sent"], src.slot.dropped,
                         float(np.median(vo)) if vo else float("nan"),
                         float(np.median(lat)) if lat else float("nan"), self.clock.state().describe())
