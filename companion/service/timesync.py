"""Clock mapping between the autopilot's boot time and the companion's monotonic clock.

Pure logic (no sockets, no clock reads): the caller passes every time in.

Conventions
-----------
* ``local``  -- the companion's ``time.monotonic()`` in seconds (CLOCK_MONOTONIC).
* ``remote`` -- the autopilot's time since boot in seconds (``time_boot_ms / 1000`` or the
  TIMESYNC ``tc1`` nanoseconds / 1e9).
* ``offset`` -- ``local = remote + offset``.

Two kinds of samples feed :class:`ClockFilter`:

1. **TIMESYNC round trips** (https://mavlink.io/en/services/timesync.html). We send
   ``TIMESYNC(tc1=0, ts1=local_ns)``; the autopilot answers ``tc1=its_ns, ts1=our ts1``. With the
   send time ``s`` and receive time ``r`` (local) and the autopilot's ``tc1`` (remote), the offset
   is ``(s + r)/2 - tc1`` if the two legs take equal time; its error is at most half the round
   trip time (RTT). Since ``tc1`` was stamped between ``s`` and ``r``, every sample bounds the
   offset to ``[s - tc1, r - tc1]``; the filter intersects these intervals over a recent window
   (NTP-style), so the result is as good as the fastest outgoing and the fastest returning leg
   seen, not the average one. Drift (skew, within +-200 ppm) is the one that makes the intervals
   agree best (widest intersection) over spans > 5 s, and is removed first. If the intervals do not intersect
   (a clock step), the median of the shortest-RTT quarter is used.
2. **Arrival times** of messages that carry ``time_boot_ms`` (ATTITUDE, ...): ``arrival - remote``
   is the offset plus the transport latency (>= 0), so the minimum over a window (the lower
   envelope) approaches the offset from above. Used only while no TIMESYNC sample is available
   (an autopilot that does not answer TIMESYNC). Approximation: it is biased by the smallest
   latency seen (on a serial link ~ the message's transmission time, a few hundred us at
   921600 baud) plus the time_boot_ms quantisation (up to 1 ms). The same envelope checks the
   TIMESYNC result: an offset above it (+3 ms) or more than 0.25 s below it means the autopilot's
   TIMESYNC clock is not the clock of its message timestamps, and the arrival filter is used.

:class:`RebootDetector` spots an autopilot reboot from its boot time going back.
"""
from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["ClockFilter", "RebootDetector", "TimesyncSample"]

_MAX_SKEW = 200e-6


@dataclass(frozen=True)
class TimesyncSample:
    """One round trip: local send/receive times and the remote stamp, seconds."""
    t_sent: float
    t_remote: float
    t_recv: float

    @property
    def rtt(self) -> float:
        return self.t_recv - self.t_sent

    @property
    def offset(self) -> float:
        return 0.5 * (self.t_sent + self.t_recv) - self.t_remote


class ClockFilter:
    """Filtered estimate of ``offset = local - remote`` (seconds).

    window: samples kept of each kind. max_rtt_s: round trips slower than this are discarded.
    span_s: samples older than this (local time) are forgotten, so a drifting clock is followed.
    """

    def __init__(self, window: int = 64, max_rtt_s: float = 0.1, span_s: float = 30.0):
        if window < 4:
            raise ValueError(f"ClockFilter window = {window}; need at least 4 samples")
        self.window = int(window)
        self.max_rtt_s = float(max_rtt_s)
        self.span_s = float(span_s)
        self._ts: deque[TimesyncSample] = deque(maxlen=self.window)
        self._arr: deque[tuple[float, float]] = deque(maxlen=self.window)  # (local, local-remote)
        self._fit: tuple[float, float, float] | None = None   # (t_ref local, offset at ref, skew)
        self.rejected = 0
        # True when the TIMESYNC offset contradicts the arrival times of timestamped messages
        # (an autopilot whose TIMESYNC clock is not its time_boot_ms clock): then the arrival
        # filter is used.
        self._inconsistent = False

    # ------------------------------------------------------------------ input
    def add_timesync(self, t_sent: float, t_remote: float, t_recv: float) -> bool:
        """Add a round trip; returns False (and counts it) when it is implausible or too slow."""
        s = TimesyncSample(float(t_sent), float(t_remote), float(t_recv))
        if not (math.isfinite(s.rtt) and math.isfinite(s.t_remote)) or s.rtt < 0 \
                or s.rtt > self.max_rtt_s or s.t_remote < 0:
            self.rejected += 1
            return False
        self._ts.append(s)
        self._fit = None
        return True

    def add_arrival(self, t_remote: float, t_arrival: float) -> None:
        """Add the arrival (local) of a message stamped ``t_remote`` by the autopilot."""
        if math.isfinite(t_remote) and math.isfinite(t_arrival) and t_remote >= 0:
            self._arr.append((float(t_arrival), float(t_arrival) - float(t_remote)))
            if not self._ts:
                self._fit = None

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted)."""
        self._ts.clear()
        self._arr.clear()
        self._fit = None
        self._inconsistent = False

    # ------------------------------------------------------------------ output
    @property
    def source(self) -> str | None:
        """'timesync', 'arrival' or None (no mapping yet). 'arrival' also when the autopilot's
        TIMESYNC answers contradict its message timestamps (see ``inconsistent``)."""
        self._solve()
        if self._ts and not self._inconsistent:
            return "timesync"
        if self._arr:
            return "arrival"
        return "timesync" if self._ts else None

    @property
    def inconsistent(self) -> bool:
        """True when the TIMESYNC offset contradicts the message arrival times (see module doc)."""
        self._solve()
        return self._inconsistent

    @property
    def timesync_samples(self) -> int:
        return len(self._ts)

    def best_rtt(self) -> float:
        """Shortest round trip in the window (s), NaN without TIMESYNC samples."""
        return min((s.rtt for s in self._ts), default=float("nan"))

    def offset(self, at_local: float | None = None) -> float:
        """``local - remote`` in seconds at local time ``at_local`` (default: the newest sample).
        Raises LookupError when there is no sample at all."""
        fit = self._solve()
        if fit is None:
            raise LookupError("no clock sample yet (no TIMESYNC answer and no timestamped message)")
        t_ref, off, skew = fit
        if at_local is None:
            return off
        return off + skew * (at_local - t_ref)

    def to_local(self, t_remote: float) -> float:
        """Autopilot boot time (s) -> local monotonic time (s)."""
        fit = self._solve()
        if fit is None:
            raise LookupError("no clock sample yet")
        t_ref, off, skew = fit
        # local = remote + off + skew*(local - t_ref)  => solve for local
        return (t_remote + off - skew * t_ref) / (1.0 - skew)

    def to_remote(self, t_local: float) -> float:
        """Local monotonic time (s) -> autopilot boot time (s)."""
        return t_local - self.offset(t_local)

    # ------------------------------------------------------------------ internals
    def _prune(self) -> None:
        newest = max([s.t_recv for s in self._ts] + [a[0] for a in self._arr], default=None)
        if newest is None:
            return
        while self._ts and newest - self._ts[0].t_recv > self.span_s:
            self._ts.popleft()
        while self._arr and newest - self._arr[0][0] > self.span_s:
            self._arr.popleft()

    def _solve(self):
        if self._fit is not None:
            return self._fit
        self._prune()
        if self._ts:
            samples = list(self._ts)
            mids = [0.5 * (s.t_sent + s.t_recv) for s in samples]
            t_ref = max(mids)
            best = sorted(range(len(samples)), key=lambda i: samples[i].rtt)
            keep = best[: max(3, len(best) // 4)]
            skew = 0.0
            if max(mids) - min(mids) > 5.0 and len(samples) >= 8:
                # The skew that makes the intervals agree best: width(k) = min(hi) - max(lo) is
                # concave in k; evaluate it on a grid over +-200 ppm, then refine once.
                a = np.array([s.t_sent - s.t_remote for s in samples])
                b = np.array([s.t_recv - s.t_remote for s in samples])
                d = np.array(mids) - t_ref
                lo_k, hi_k = -_MAX_SKEW, _MAX_SKEW
                for _ in range(2):
                    ks = np.linspace(lo_k, hi_k, 201)
                    kd = ks[:, None] * d[None, :]
                    width = (b[None, :] - kd).min(axis=1) - (a[None, :] - kd).max(axis=1)
                    j = int(np.argmax(width))
                    step = ks[1] - ks[0]
                    lo_k, hi_k = ks[j] - step, ks[j] + step
                skew = float(ks[j])
            # Interval intersection: the autopilot stamped tc1 between our send and receive, so
            # each sample bounds the (de-skewed) offset to [t_sent - tc1, t_recv - tc1].
            lo = max(s.t_sent - s.t_remote - skew * (m - t_ref) for s, m in zip(samples, mids))
            hi = min(s.t_recv - s.t_remote - skew * (m - t_ref) for s, m in zip(samples, mids))
            if lo <= hi:
                off = 0.5 * (lo + hi)
            else:   # inconsistent samples (clock step, wrong skew): robust median
                off = statistics.median(samples[i].offset - skew * (mids[i] - t_ref) for i in keep)
            self._fit = (t_ref, off, skew)
            if self._arr:
                # latency >= 0, so every arrival bounds the offset from above (+ 1 ms for the
                # time_boot_ms truncation); a transport latency beyond 0.25 s is implausible.
                arr_off = min(a[1] for a in self._arr)
                self._inconsistent = not (arr_off - 0.25 <= off <= arr_off + 0.003)
                if self._inconsistent:
                    self._fit = (max(a[0] for a in self._arr), arr_off, 0.0)
        elif self._arr:
            t_ref = max(a[0] for a in self._arr)
            self._fit = (t_ref, min(a[1] for a in self._arr), 0.0)
        return self._fit


class RebootDetector:
    """Detects an autopilot reboot from its boot time going back.

    ``update(t_remote)`` returns True once per reboot: when a boot time is more than
    ``back_s`` earlier than the largest one seen (small reorderings on UDP are tolerated).
    """

    def __init__(self, back_s: float = 1.0):
        self.back_s = float(back_s)
        self.latest: float | None = None
        self.reboots = 0

    def update(self, t_remote: float) -> bool:
        if not math.isfinite(t_remote):
            return False
        if self.latest is not None and t_remote < self.latest - self.back_s:
            self.latest = t_remote
            self.reboots += 1
            return True
        self.latest = t_remote if self.latest is None else max(self.latest, t_remote)
        return False

    def reset(self) -> None:
        self.latest = None
