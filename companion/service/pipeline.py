"""Frames to VO results: the frame loop and the VO's worker thread.

:class:`FramePipeline` takes the latest frame from the source's one-frame mailbox (frames the VO
had no time for are dropped there, counted), maps its capture time into both clocks
(:meth:`companion.service.clock.TimeSync.frame_times`), looks up its attitude (waiting up to
``[attitude] wait_s`` for a sample still on its way) and its height, and runs the estimator's
``process(frame, t, attitude, altitude)`` in one worker thread (the numba kernels release the
GIL, so MAVLink keeps flowing on the event loop). Each result goes to ``on_result`` on the event
loop. It also warms the VO's kernels up before the first frame and watches for a stalled camera.

With a map ([map] dir, :class:`companion.core.map.MapAid`), fixes run **off the VO's path**: when
one is due the loop hands a copy of the frame to the map's own worker thread (``[map] workers``)
and goes on; the fix comes back on the event loop whenever it is done and is fused there; every
frame's estimate leaves through :meth:`MapAid.apply` without waiting for it (docs/map.md).

The VO's time is the frames' own clock (strictly increasing for one source; not the mapped one,
which moves when the clock filter updates), shifted forward if that clock restarts (an autopilot
reboot, for frames stamped in its boot time) so the VO never sees time going back.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.attitude import AttitudeUnavailable
from companion.core.types import Attitude, Estimate, Status

from .feeds import attitude_at
from .frames import CLOCK_AUTOPILOT

__all__ = ["FramePipeline", "FrameResult"]

log = logging.getLogger("companion.service")


@dataclass
class FrameResult:
    """One processed frame: the VO's result and what it was given."""
    frame: object                   # companion.service.frames.Frame
    estimate: Estimate
    t_local: float                  # capture time, companion monotonic clock, s
    t_ap: float | None              # the same in autopilot boot time (None: unmapped)
    t_vo: float                     # the time given to the VO (the frames' own clock, shifted)
    attitude: Attitude | None
    altitude: float                 # m (NaN: none)
    why: str                        # why the VO could have no position ("" if it could)
    vo_ms: float


class FramePipeline:
    def __init__(self, cfg, source, estimator, *, timesync, attitude, altitude, on_result,
                 event, flightlog=None, notifier=None, telemetry=None, map_aid=None, on_fix=None):
        self.cfg = cfg
        self.source = source
        self.estimator = estimator
        self.timesync = timesync
        self.attitude = attitude
        self.altitude = altitude
        self.on_result = on_result
        self._event = event
        self.flightlog = flightlog
        self.notifier = notifier
        self.telemetry = telemetry      # vo/frame: the VO's rectified view, when due
        self.executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vo")
        self.event = asyncio.Event()
        source.slot.bind(asyncio.get_running_loop(), self.event)
        self.vo_times: deque = deque(maxlen=200)    # (monotonic time, VO ms) of recent results
        # (monotonic time, ms) of recent deferred keyframe builds (VisualOdometry.finish, after
        # the estimate went out; not in vo_times)
        self.keyframe_times: deque = deque(maxlen=200)
        self._vo_shift = 0.0
        self._last_t_vo: float | None = None
        self._last_t_read: float | None = None
        self.resume: dict | None = None     # the last pose sent before a restart (Service)
        self._stall_reported = False
        self._last_frames = -1
        self._last_change = time.monotonic()
        self.stats = dict(frames_processed=0, vo_errors=0)
        # map-aided fixes: map_aid is a MapAid or a () -> MapAid | None factory (None until the
        # origin is known); on_fix(fix, status) is called on the event loop for every attempt
        self._map_factory = map_aid if callable(map_aid) and not hasattr(map_aid, "request") else None
        self.map_aid = None if self._map_factory is not None else map_aid
        self.on_fix = on_fix
        self.map_executor = None
        if map_aid is not None and cfg.map.workers > 0:
            self.map_executor = concurrent.futures.ThreadPoolExecutor(
                cfg.map.workers, thread_name_prefix="map")
        if map_aid is not None:
            self.stats.update(fixes_tried=0, fixes_accepted=0, fix_errors=0)

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
        if self.map_executor is not None:
            self.map_executor.shutdown(wait=False, cancel_futures=True)

    async def warm_up(self) -> None:
        """Compile / load the VO's numba kernels before the first frame (companion.service.warmup):
        on a cold cache the first tracked frame would otherwise stall for 10-70 s, just after
        take-off. In the VO's executor; the systemd watchdog is fed meanwhile. Only for our
        VisualOdometry (the baseline and injected estimators need none). Then, for any estimator,
        the program's objects are frozen out of the garbage collector's walks
        (:func:`companion.service.memory.freeze_heap`)."""
        try:
            from companion.core.odometry import VisualOdometry
        except ImportError:  # pragma: no cover
            return
        from companion.service.memory import freeze_heap
        loop = asyncio.get_running_loop()
        if not isinstance(self.estimator, VisualOdometry):
            await loop.run_in_executor(self.executor, freeze_heap)
            return
        from companion.service.warmup import warm_up
        t0 = time.monotonic()
        import functools

        from companion.service.memory import drop_library_pages, release_after_warmup, trim_enabled
        fut = loop.run_in_executor(self.executor, functools.partial(
            warm_up, self.cfg, after_kernels=drop_library_pages if trim_enabled() else None))
        wd = self.notifier.watchdog_s if self.notifier is not None else 0
        told = False
        while True:
            done, _ = await asyncio.wait({fut}, timeout=min(1.0, wd / 2) if wd else 1.0)
            if done:
                break
            if wd:
                self.notifier.watchdog()
            if not told and time.monotonic() - t0 > 3.0:
                told = True
                log.info("compiling the VO kernels (first start after an install; up to a minute "
                         "or more; run `python -m companion.service.warmup --all` at install to avoid it)")
        try:
            fut.result()
        except Exception as e:  # noqa: BLE001 - a warm-up failure is not fatal; the VO reports
            log.warning("VO warm-up failed (%r); the first frames may be slow", e)
        else:
            log.info("VO kernels ready in %.1f s", time.monotonic() - t0)
        # what the warm-up needed and the flight does not: the C heap's free pages, numba's
        # LLVM code pages (companion.service.memory; issue 17's RSS target)
        mem = await loop.run_in_executor(self.executor, release_after_warmup)
        if mem:
            b, a = mem["before"], mem["after"]
            log.info("memory after the warm-up: RSS %.0f -> %.0f MB (anon %.0f -> %.0f, file %.0f -> %.0f)",
                     b["rss_mb"], a["rss_mb"], b["anon_mb"], a["anon_mb"], b["file_mb"], a["file_mb"])
        # the objects alive now (the program: ~136 000) out of the cyclic collector's walks, whose
        # full passes took 30-150 ms in the middle of frames (companion.service.memory)
        n = await loop.run_in_executor(self.executor, freeze_heap)
        if n:
            log.info("%d objects of the warmed-up program frozen out of the garbage collector", n)

    def _vo_time(self, t_frame: float, t_read: float | None = None) -> float:
        """The frame's time for the VO: its own clock, shifted forward when that clock
        restarted (an autopilot reboot) -- by the time that passed between the two frames'
        arrivals (``t_read``, our monotonic clock; at least one frame period), so the VO knows
        how long it saw nothing (a re-initialisation grows the sigma by it)."""
        t_vo = t_frame + self._vo_shift
        if self._last_t_vo is not None and t_vo < self._last_t_vo - 1.0:
            step = 1.0 / max(self.cfg.frames.fps, 1.0)
            if t_read is not None and self._last_t_read is not None:
                step = max(step, t_read - self._last_t_read)
            self._vo_shift += self._last_t_vo - t_vo + step
            t_vo = t_frame + self._vo_shift
        self._last_t_vo = t_vo if self._last_t_vo is None else max(self._last_t_vo, t_vo)
        if t_read is not None:
            self._last_t_read = t_read
        return t_vo

    async def run(self, stopping, at_end=None) -> None:
        """Until ``stopping()``; ``at_end()`` is called (and the loop ends) when a file/folder
        source has no frame left, if given."""
        loop = asyncio.get_running_loop()
        ev = self.event
        slot = self.source.slot
        while not stopping():       # see Service.run: a swallowed cancel must not keep us going
            try:
                await asyncio.wait_for(ev.wait(), timeout=0.5)
            except asyncio.TimeoutError:
                if self.source.finished and not slot.pending and at_end is not None:
                    at_end()
                    return
                continue
            ev.clear()
            frame = slot.take()
            if frame is None:
                continue
            t_local, t_ap = self.timesync.frame_times(frame)
            att = None
            # a frame on our clock is not de-tilted through a map less certain than
            # [mavlink] clock_max_error_ms
            why = self.timesync.refuse(frame) if t_ap is not None else ""
            if t_ap is not None and not why:
                try:
                    att = await attitude_at(self.attitude.buffer, t_ap, self.cfg.attitude.wait_s)
                except AttitudeUnavailable as e:
                    why = str(e)
            elif t_ap is None:
                why = "no clock mapping to the autopilot yet (no TIMESYNC answer, no ATTITUDE)"
            altitude, alt_why = self.altitude.at(t_ap, att)
            why = why or alt_why
            t_vo = self._vo_time(frame.t, frame.t_read)
            if self.resume is not None:
                self._resume(frame, t_vo)
            t0 = time.perf_counter()
            try:
                est = await loop.run_in_executor(self.executor, self._process, frame, t_vo, att, altitude)
            except RuntimeError:        # executor shut down while stopping
                return
            vo_ms = (time.perf_counter() - t0) * 1e3
            self.vo_times.append((time.monotonic(), vo_ms))
            self.stats["frames_processed"] += 1
            if self.map_aid is None and self._map_factory is not None:
                self.map_aid = self._map_factory()
            if self.map_aid is not None:
                await self._maybe_fix(loop, frame, est, att)
                est = self.map_aid.apply(est)
            self.on_result(FrameResult(frame, est, t_local, t_ap, t_vo, att, altitude, why, vo_ms))
            if getattr(self.estimator, "pending", False):
                # the estimate is out: now the keyframe it made due (detection, points: ~2x a
                # frame's work), before the next frame is taken, off the capture -> wire path
                t0 = time.perf_counter()
                try:
                    await loop.run_in_executor(self.executor, self._finish)
                except RuntimeError:    # executor shut down while stopping
                    return
                self.keyframe_times.append((time.monotonic(), (time.perf_counter() - t0) * 1e3))

    def _resume(self, frame, t_vo: float) -> None:
        """Before the first frame after a restart: continue the VO from the last pose sent if
        that was at most ``[output] resume_max_s`` ago on this frame's clock (the autopilot's
        boot time for frames stamped in it, else our monotonic clock, which a process restart
        keeps, checked against the wall clock); else (longer, the autopilot or the computer
        rebooted, an estimator without ``resume``) start from a new origin."""
        r, self.resume = self.resume, None
        t_last = r.get("t_ap") if frame.clock == CLOCK_AUTOPILOT else r.get("t")
        gap = t_vo - t_last if t_last is not None else float("nan")
        limit = self.cfg.output.resume_max_s
        ok = 0.0 < gap <= limit and hasattr(self.estimator, "resume")
        if ok and frame.clock != CLOCK_AUTOPILOT:
            # our monotonic clock restarts with the computer: the wall clock must agree
            ok = r.get("wall") is not None and abs(time.time() - r["wall"] - gap) < 5.0
        if not ok:
            self._event(f"restart: not continuing from the last pose sent ({gap:.1f} s ago; "
                        f"[output] resume_max_s {limit:g}): new origin", logging.WARNING)
            return
        self.estimator.resume(r["pos"], r["var"], t_last)
        self._event(f"restart: continuing from the last pose sent {gap:.1f} s ago "
                    f"(north {r['pos'][0]:.1f} m, east {r['pos'][1]:.1f} m), its sigma grown by "
                    f"the time in between")

    async def _maybe_fix(self, loop, frame, est, att) -> None:
        """Start a fix when one is due: on the map worker (the loop does not wait), or with
        ``[map] workers = 0`` in the VO's thread before the frame's estimate goes out."""
        job = self.map_aid.request(frame.image.copy(), est, att)
        if job is None:
            return
        if self.map_executor is None:
            try:
                fx = await loop.run_in_executor(self.executor, self.map_aid.compute, job)
            except RuntimeError:
                return
            self._fix_done(fx, None)
            return
        fut = self.map_executor.submit(self.map_aid.compute, job)
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(self._fix_done, None, f))

    def _fix_done(self, fx, fut) -> None:
        """On the event loop: fuse a computed fix (or count the matcher's exception)."""
        if fut is not None:
            if fut.cancelled():
                self.map_aid.busy = False
                return
            try:
                fx = fut.result()
            except Exception:  # noqa: BLE001 - a broken fix must not stop the VO
                self.map_aid.busy = False
                self.stats["fix_errors"] += 1
                log.exception("map fix raised")
                return
        status = self.map_aid.add(fx)
        self.stats["fixes_tried"] += 1
        self.stats["fixes_accepted"] += status == "accepted"
        if self.on_fix is not None:
            self.on_fix(fx, status)

    def _finish(self) -> None:
        """In the worker thread: the VO's deferred keyframe build (VisualOdometry.finish)."""
        try:
            self.estimator.finish()
        except Exception:  # noqa: BLE001 - the VO contract says it never raises; be safe anyway
            self.stats["vo_errors"] += 1
            log.exception("VO finish raised")

    def _process(self, frame, t_vo, att, altitude) -> Estimate:
        """In the worker thread."""
        tel = self.telemetry
        if tel is not None and tel.frame_due(time.monotonic()) and hasattr(self.estimator, "view_wanted"):
            self.estimator.view_wanted = True       # the VO keeps a copy of this frame's view
        try:
            est = self.estimator.process(frame.image, t_vo, att, altitude)
        except Exception as e:      # the VO contract says it never raises; be safe anyway
            self.stats["vo_errors"] += 1
            log.exception("VO raised")
            est = Estimate(t_vo, np.full(3, np.nan), float("nan"), np.full(21, np.nan),
                           Status.BAD_FRAME, message=f"VO raised {e!r}")
        if self.flightlog is not None:
            self.flightlog.frame(t_vo, frame.image, att, altitude if math.isfinite(altitude) else None)
        view = getattr(self.estimator, "view", None)
        if tel is not None and view is not None:
            self.estimator.view = None
            tel.offer_frame(time.monotonic(), view, dict(t=t_vo, seq=frame.seq, status=est.status.value,
                                                         features=est.features, inliers_vo=est.inliers))
        return est

    def fps(self, now: float, span_s: float = 3.0) -> float:
        """VO results per second over the last ``span_s`` before ``now``."""
        recent = [t for t, _ in self.vo_times if now - t <= span_s]
        return (len(recent) - 1) / max(1e-3, recent[-1] - recent[0]) if len(recent) > 1 else 0.0

    def check_stall(self, now: float) -> bool:
        """Called every second: True when the camera just stalled after having sent frames
        (no frame for ``[frames] timeout_s``; logged; the caller says so on STATUSTEXT)."""
        src = self.source
        n = src.stats["frames"] + src.stats["bad_size"]
        if n != self._last_frames:
            self._last_frames, self._last_change = n, now
            if self._stall_reported:
                self._stall_reported = False
                self._event("frames are back")
            return False
        quiet = now - self._last_change
        if quiet > self.cfg.frames.timeout_s and not self._stall_reported \
                and not (src.finished and not src.last_error):
            self._stall_reported = True
            if n <= 0:      # nothing yet: the camera/publisher may still be starting
                self._event(f"no frame yet from {src.describe()} after {quiet:.1f} s "
                            f"{src.last_error}", logging.WARNING)
                return False
            self._event(f"no frame from {src.describe()} for {quiet:.1f} s {src.last_error}",
                        logging.WARNING)
            return True
        return False
