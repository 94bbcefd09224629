"""The fault rig: the REAL service process (``companion run`` as a subprocess) between a known
world and a real autopilot peer, faults injected on the way in, every estimate on the way out
checked against the truth.

```
 rig (this process)                                                  companion run --lockstep
 FaultWorld.render(truth(t)) --frame faults--> Zenoh publisher  ----> zenoh:KEY frames (clock 1)
 AutopilotPeer (UDP 127.0.0.1) --attitude/altitude faults, fuzz--->   MAVLink link
 AutopilotPeer  <------------- VISION_POSITION_ESTIMATE, STATUSTEXT    output policy
 Zenoh subscriber <----------- per-frame VO telemetry (wire_seq)       (lockstep: one per frame)
```

Lockstep, as the SITL runs it (docs/sitl.md): for frame k at simulated time t_k the peer sends
the attitude and rangefinder samples up to t_k, the frame goes out stamped t_k (in the peer's
boot time, ``clock`` 1), and the rig waits for that frame's telemetry message before the next,
so what the service sees does not depend on how fast this machine is. Waits are for a
condition with a generous bound (a cold numba cache takes minutes to warm up), never a fixed
short sleep. A few faults need wall time (a camera stall, a publisher gone, a reboot's
silence): then simulated time follows the wall clock for that stretch.

The faults are :class:`Fault` objects: a window [t0, t1) of simulated time and hooks that change
what is sent. :meth:`Rig.fly` flies a plan of them and returns a :class:`Run`, which
:mod:`companion.tools.faults.judge` turns into the table's rows.
"""
from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.core.geometry import Camera
from companion.io import framewire

from .peer import AutopilotPeer
from .world import FaultWorld, Flight, Truth

__all__ = ["Fault", "Rig", "Run", "ServiceDied", "proc_stats"]

KEY = "companion/uav1/camera/down"
VO_KEY = "companion/uav1/vo"


class ServiceDied(RuntimeError):
    """The service process exited while the rig waited for it."""


@dataclass
class Fault:
    """One injected fault over simulated time [t0, t1). Hooks (None = leave as is):

    * ``frame(image, truth, k)`` -> an image to send instead, ``bytes`` (a raw wire message),
      or None (no frame published at this step);
    * ``attitude(t, (roll, pitch, yaw))`` -> the tuple to report, or None (not sent);
    * ``altitude(t, h)`` -> the range to report in m (outside the sensor's 0.2-40 m = out of
      range), or None (not sent);
    * ``packets(rig, k)`` -> raw datagrams to send to the service before frame k;
    * ``begin(rig)`` / ``end(rig)``: once, at t0 / at t1 (a reboot, a publisher going away);
    * ``wall_s``: the window is flown in wall time (sim time follows the wall clock, frames
      still published unless ``frame`` returns None): stalls and outages;
    * ``answered``: frames in the window are expected to get a telemetry answer (False: frames
      the service drops on arrival, a wrong size or a broken message)."""
    name: str
    t0: float
    t1: float
    injected: str
    frame: Callable | None = None
    attitude: Callable | None = None
    altitude: Callable | None = None
    packets: Callable | None = None
    begin: Callable | None = None
    end: Callable | None = None
    wall: bool = False
    answered: bool = True
    promise: str = ""              # what the service promises (docs/reliability.md)
    recover_within_s: float = 5.0  # the promised recovery time after t1, simulated s

    def active(self, t: float) -> bool:
        return self.t0 <= t < self.t1


@dataclass
class Run:
    """What one flight produced."""
    faults: list
    fps: float
    frames: dict = field(default_factory=dict)       # usec -> [(k, t_sim), ...] of the frames sent
    k_t: dict = field(default_factory=dict)          # frame number (wire_seq) -> t_sim
    telemetry: dict = field(default_factory=dict)    # wire_seq -> telemetry doc
    vpe: list = field(default_factory=list)          # (t_sim at arrival, message)
    statustext: list = field(default_factory=list)   # (t_sim, text)
    truth: Callable | None = None                    # t_sim -> Truth
    unanswered: list = field(default_factory=list)   # k of frames whose answer never came
    exit_code: int | None = None                     # None: still running at the end (good)
    stderr_tail: str = ""
    proc: list = field(default_factory=list)         # (t_sim, rss MiB, fds, threads)
    log_dir: str = ""
    t_end: float = 0.0
    wall_s: float = 0.0
    packets_injected: int = 0
    pid: int = 0

    def t_of_usec(self, usec: int, before: float | None = None):
        """The simulated time of the frame stamped ``usec`` (a clock that stepped back stamps
        two frames alike: the latest one sent at or before ``before``)."""
        v = self.frames.get(int(usec))
        if not v:
            return None
        if before is not None:
            v = [x for x in v if x[1] <= before + 1e-9] or v
        return v[-1][1]

    def add_frame(self, usec: int, k: int, t: float) -> None:
        self.frames.setdefault(int(usec), []).append((k, t))
        self.k_t[int(k)] = t

    def doc_time(self, doc: dict):
        """The simulated time of the frame a telemetry message answers (by its wire_seq)."""
        return self.k_t.get(doc.get("wire_seq"))


def proc_stats(pid: int) -> tuple[float, int, int] | None:
    """(RSS MiB, open fds, threads) of a live process from /proc; None when it is gone."""
    try:
        rss = thr = 0
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) / 1024.0
                elif line.startswith("Threads:"):
                    thr = int(line.split()[1])
        return rss, len(os.listdir(f"/proc/{pid}/fd")), thr
    except (OSError, ValueError):
        return None


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class Rig:
    """``Rig(workdir, flight=Flight(), fps=10, sets=(), water=())``; ``start()`` launches the
    service and waits for it, ``fly(seconds, faults)`` flies, ``stop()`` ends it (SIGTERM),
    ``kill()`` pulls the plug (SIGKILL). ``sets``: ``--set SECTION.KEY=VALUE`` for the service
    (and for the rig's camera: the frames are rendered with the service's [camera])."""

    READY_TIMEOUT_S = 1800.0      # a cold numba cache on a loaded machine: minutes
    ANSWER_TIMEOUT_S = 120.0      # one frame's answer (the VO's first tracked frame may compile)

    def __init__(self, workdir: str, flight: Flight | None = None, fps: float = 10.0,
                 sets: tuple = (), water: tuple = (), seed: int = 0, extra_args: tuple = (),
                 progress: Callable | None = None, lockstep: bool = True, cpus: set | None = None):
        from companion.config import load_config
        from companion.commands.run import _parse_set
        self.workdir = str(workdir)
        os.makedirs(self.workdir, exist_ok=True)
        self.flight = flight or Flight()
        self.fps = float(fps)
        self.sets = tuple(sets)
        self.cfg = load_config(None, _parse_set(list(self.sets), {}))
        self.camera = Camera.from_config(self.cfg.camera)
        self.world = FaultWorld(self.camera, seed=seed, water=water)
        self.extra_args = tuple(extra_args)
        self.lockstep = lockstep
        self.cpus = cpus                # pin the service (all its threads) to these CPUs
        self.progress = progress
        self.rng = np.random.default_rng(seed)
        self.peer: AutopilotPeer | None = None
        self.proc: subprocess.Popen | None = None
        self.session = self.pub = self.sub = None
        self.zport = _free_port()
        self._answers: dict = {}
        self._cv = threading.Condition()
        self._err_path = os.path.join(self.workdir, "service.log")
        self._err = None                # the service's stdout/stderr file (this process's handle)
        self.log_dir = os.path.join(self.workdir, "flightlog")
        self.t_sim = 0.0
        self.k = 0
        self._att_next = 0.0
        self._dist_next = 0.0
        self.run: Run | None = None
        self._fresh = False

    # ------------------------------------------------------------------ zenoh
    def open_zenoh(self) -> None:
        from companion.io.zenoh_session import open_session
        self.session = open_session([f"tcp/127.0.0.1:{self.zport}"], [])
        self.pub = self.session.declare_publisher(KEY)
        self.sub = self.session.declare_subscriber(VO_KEY, self._on_vo)

    def close_zenoh(self) -> None:
        for obj in (self.sub, self.pub):
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:
                pass
        try:
            if self.session is not None:
                self.session.close()
        except Exception:
            pass
        self.session = self.pub = self.sub = None

    def _on_vo(self, sample) -> None:
        import json
        try:
            doc = json.loads(sample.payload.to_bytes())
        except Exception:
            return
        with self._cv:
            self._answers[doc.get("wire_seq")] = doc
            self._cv.notify_all()

    # ------------------------------------------------------------------ service
    def command(self) -> list:
        return ([sys.executable, "-m", "companion.cli", "run",
                 "--mavlink", f"udpout:127.0.0.1:{self.peer.port}", "--frames", f"zenoh:{KEY}",
                 "--zenoh-connect", f"tcp/127.0.0.1:{self.zport}", "--log-dir", self.log_dir]
                + (["--lockstep"] if self.lockstep else [])
                + [a for s in self.sets for a in ("--set", s)] + list(self.extra_args))

    def start(self, peer: AutopilotPeer | None = None) -> None:
        """Launch ``companion run`` and wait until it is ready: its HEARTBEAT reached the peer
        (the service sends none before its VO kernels are warm). Bounded by READY_TIMEOUT_S, and
        by the process exiting."""
        self.peer = peer or self.peer or AutopilotPeer()
        if self.session is None:
            self.open_zenoh()
        if self._err is not None:
            self._err.close()           # a restart (the power cut): the last process's handle
        self._err = open(self._err_path, "a")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        cpus = self.cpus
        self.proc = subprocess.Popen(self.command(), stdout=self._err, stderr=subprocess.STDOUT,
                                     env=env, start_new_session=True,
                                     preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None)
        self._fresh = True
        hb0 = self.peer.heartbeats
        t_end = time.monotonic() + self.READY_TIMEOUT_S
        while self.peer.heartbeats <= hb0:
            if self.proc.poll() is not None:
                raise ServiceDied(f"companion run exited ({self.proc.returncode}) before it was "
                                  f"ready:\n{self.stderr_tail()}")
            if time.monotonic() > t_end:
                raise ServiceDied(f"companion run not ready after {self.READY_TIMEOUT_S:.0f} s")
            time.sleep(0.1)
        # the frame subscriber: its Zenoh session connects to ours (give it time to do so)
        t_end = time.monotonic() + 120.0
        while time.monotonic() < t_end and not self._matched():
            time.sleep(0.05)

    def _matched(self) -> bool:
        try:
            return bool(self.pub.matching_status.matching)
        except Exception:   # older zenoh: no matching status; the first frames may be lost
            return True

    def stderr_tail(self, n: int = 4000) -> str:
        try:
            with open(self._err_path, errors="replace") as f:
                return f.read()[-n:]
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM and wait (bounded); the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30.0)
        return self.proc.returncode

    def kill(self) -> None:
        """The power cut: SIGKILL, no chance to flush or close anything."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30.0)

    def close(self) -> None:
        try:
            self.stop()
        finally:
            self.close_zenoh()
            if self.peer is not None:
                self.peer.close()
            if self._err is not None:
                self._err.close()
                self._err = None

    # ------------------------------------------------------------------ flying
    def _sensors_until(self, t: float, faults: list) -> None:
        """ATTITUDE at 50 Hz and DISTANCE_SENSOR at 20 Hz of simulated time up to ``t``, and one
        ATTITUDE exactly at ``t`` (the frame's time), through the faults' hooks."""
        while self._att_next < t - 1e-9:
            self._sample(self._att_next, faults)
            self._att_next += 0.02
        self._sample(t, faults)
        if abs(self._att_next - t) < 1e-9:
            self._att_next += 0.02

    def _sample(self, ta: float, faults: list) -> None:
        peer = self.peer
        tr = self.flight.truth(ta)
        att = (tr.att.roll, tr.att.pitch, tr.att.yaw)
        for f in faults:
            if f.attitude is not None and f.active(ta) and att is not None:
                att = f.attitude(ta, att)
        if att is not None:
            peer.attitude(peer.boot_time(ta), *att)
        if ta + 1e-9 >= self._dist_next:
            while self._dist_next <= ta + 1e-9:
                self._dist_next += 0.05
            h = tr.height / max(1e-6, math.cos(tr.att.roll) * math.cos(tr.att.pitch))
            for f in faults:
                if f.altitude is not None and f.active(ta) and h is not None:
                    h = f.altitude(ta, h)
            if h is not None:
                peer.distance(peer.boot_time(ta), int(round(h * 100)) if math.isfinite(h) else 0)

    def _publish(self, payload: bytes) -> None:
        if self.pub is not None:
            self.pub.put(payload)

    def _wait_answer(self, seq: int, resend: bytes | None = None) -> bool:
        """Until frame ``seq``'s telemetry message came (bounded by ANSWER_TIMEOUT_S, and by the
        process exiting). ``resend``: the first frame after a start is put again every 2 s
        while unanswered (Zenoh may report the subscriber matched before its route carries a
        sample; a resent frame has the same stamp, so a late original makes it bad_time)."""
        t_end = time.monotonic() + self.ANSWER_TIMEOUT_S
        t_resend = time.monotonic() + 2.0
        with self._cv:
            while seq not in self._answers:
                if not self.alive():
                    return False
                now = time.monotonic()
                if now >= t_end:
                    return False
                if resend is not None and now >= t_resend:
                    t_resend = now + 2.0
                    self._publish(resend)
                self._cv.wait(min(t_end - now, 0.5))
        return True

    def fly(self, seconds: float, faults: list = (), run: Run | None = None) -> Run:
        """Fly ``seconds`` of simulated time from where the rig is, with ``faults``. Returns the
        Run (pass ``run`` to continue one across a restart)."""
        faults = list(faults)
        run = run or Run(faults=faults, fps=self.fps, truth=self.flight.truth, log_dir=self.log_dir)
        if run.faults is not faults:
            run.faults += [f for f in faults if f not in run.faults]
        run.pid = self.proc.pid if self.proc else 0
        self.run = run
        dt = 1.0 / self.fps
        t_stop = self.t_sim + seconds
        begun, ended = set(), set()
        wall0 = time.monotonic()
        last_stats = -1e9
        while self.t_sim < t_stop - 1e-9:
            if not self.alive():
                break
            t = self.t_sim
            for f in faults:
                if id(f) not in begun and t >= f.t0:
                    begun.add(id(f))
                    if f.begin is not None:
                        f.begin(self)
                if id(f) not in ended and t >= f.t1:
                    ended.add(id(f))
                    if f.end is not None:
                        f.end(self)
            active = [f for f in faults if f.active(t)]
            self.peer.t_sim = t
            self._sensors_until(t, faults)
            for f in active:
                if f.packets is not None:
                    pk = f.packets(self, self.k)
                    for p in pk:
                        self.peer.send_raw(p)
                    run.packets_injected += len(pk)
            tr = self.flight.truth(t)
            img = self.world.render(tr)
            payload = None
            answered = True
            for f in active:
                if f.frame is not None and img is not None:
                    img = f.frame(img, tr, self.k)
                answered = answered and f.answered
            seq = self.k
            if isinstance(img, (bytes, bytearray)):
                payload = bytes(img)
            elif img is not None:
                payload = framewire.encode(img, int(round(self.peer.boot_time(t) * 1e6)), seq,
                                           framewire.CLOCK_AUTOPILOT)
            if payload is not None:
                run.add_frame(int(round(self.peer.boot_time(t) * 1e6)), self.k, t)
                self._publish(payload)
                first, self._fresh = self._fresh, False
                if answered and not self._wait_answer(seq, payload if first else None):
                    run.unanswered.append(self.k)
            wall_window = any(f.wall for f in active)
            self.k += 1
            t_next = t + dt
            if wall_window:
                # this stretch in wall time: sensors keep flowing at their rates meanwhile
                t_w = time.monotonic()
                while self.t_sim < t_next - 1e-9:
                    time.sleep(0.01)
                    self.t_sim = min(t_next, t + (time.monotonic() - t_w))
                    self.peer.t_sim = self.t_sim
                    self._sensors_until(self.t_sim, faults)
            self.t_sim = t_next
            if t - last_stats >= 1.0 - 1e-9:
                # the service's RSS / fds / threads once per simulated second: as many samples,
                # at the same points of the flight, however fast the machine flies it
                last_stats = t
                st = proc_stats(self.proc.pid)
                if st is not None:
                    run.proc.append((t, *st))
                if self.progress is not None:
                    self.progress(t, t_stop)
        for f in faults:
            if id(f) in begun and id(f) not in ended and f.end is not None and self.t_sim >= f.t1:
                f.end(self)
        self.peer.t_sim = self.t_sim
        # the last estimates still on their way, and the STATUSTEXTs the service still has
        # queued (it sends one per [output] statustext_interval_s of wall time, which a lockstep
        # flight outruns): until neither count changed for longer than that interval (bounded)
        quiet_s = self.cfg.output.statustext_interval_s + 0.5
        t_end = time.monotonic() + 30.0
        n, t_same = None, time.monotonic()
        while time.monotonic() < t_end and self.alive():
            m = (len(self.peer.vpe), len(self.peer.texts()))
            if m != n:
                n, t_same = m, time.monotonic()
            elif time.monotonic() - t_same > quiet_s:
                break
            time.sleep(0.05)
        with self._cv:
            run.telemetry.update(self._answers)
        run.vpe = self.peer.vpes()
        run.statustext = self.peer.texts()
        run.t_end = self.t_sim
        run.wall_s += time.monotonic() - wall0
        run.exit_code = None if self.alive() else self.proc.returncode
        run.stderr_tail = self.stderr_tail()
        return run
