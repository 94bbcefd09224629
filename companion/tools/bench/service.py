"""companion bench service: latency frame capture -> VISION_POSITION_ESTIMATE on the wire, CPU
share and RSS of the on-board service at 30 fps (640x480 by default).

Setup (all real, on 127.0.0.1): an autopilot peer in a *separate process* (pymavlink over UDP:
ATTITUDE 50 Hz, DISTANCE_SENSOR 20 Hz, answers TIMESYNC) receives the estimates and stamps each
on arrival with CLOCK_MONOTONIC (the same clock across processes on Linux). The service runs in
this process with ``[output] time_base = companion`` so ``usec`` is the frame's capture time on
that clock: latency = arrival - usec. Frames are a camera stand-in: pre-rendered views of a
textured plane (companion.core.odometry.synthetic, the vehicle moving north at 3 m/s, 20 m up; a
random texture crop if that module is absent), stamped when they are handed over at 30 fps.

Rows (same run, same peer):
* ``raw pymavlink``  -- baseline: encode + sendto of one VPE per frame from the camera thread,
  no asyncio, no VO (the floor of the latency).
* ``service, no VO`` -- the whole service with a zero-cost estimator (the shell's overhead).
* ``service + VO``   -- the service with the real VO (companion.core.odometry.VisualOdometry).
  ``vo_p50_ms``/``vo_p99_ms``: the VO's ``process`` per frame (to the estimate);
  ``keyframe_builds``/``keyframe_p50_ms``: the keyframe builds the service ran after sending
  (``VisualOdometry.finish``), outside capture -> wire.
* ``service + VO (default), own process`` -- the real service as a separate process
  (``companion run``, with the systemd unit's environment :data:`SERVICE_ENV`), fed over Zenoh on
  127.0.0.1 by this process (frames stamped when published: the latency includes the Zenoh
  hop); its RSS, CPU and VO times are the child's own (/proc/PID, its flight log): the memory
  the service has on a vehicle, without the bench's frames (``--no-child`` skips it).

CPU share = process CPU time (user + system, all threads, including the frame stand-in) / wall
time, in % of one core (the own-process row: the child's CPU). RSS = this process's resident set after the row (VmRSS; the rows run one
after the other in this process, so a row's RSS includes what the earlier ones loaded) and its
peak, split into private (anon) and file-backed pages (the libraries' code, shared); the
pre-rendered frames (``frames_mb`` in the JSON) are part of anon.
"""
from __future__ import annotations

import asyncio
import json
import math
import os
import resource
import socket
import subprocess
import sys
import time

import numpy as np

from companion.service.memory import rss_mb
from companion.tools.bench.common import environment, free_port, paced, single_thread, table


def add_arguments(p):
    p.add_argument("--seconds", type=float, default=10.0, help="measurement time per row (s)")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--no-vo", action="store_true", help="skip the real-VO rows")
    p.add_argument("--telemetry", action="store_true",
                   help="also the real-VO service (default tracker) with telemetry on, without and "
                        "with vo/frame JPEGs at 5 Hz, a Zenoh subscriber in another process "
                        "receiving them (issue 15: the frames must not slow the VO)")
    p.add_argument("--no-child", action="store_true",
                   help="skip the row with the service as its own process (`companion run` fed "
                        "over Zenoh: the RSS the service has on a vehicle)")
    p.add_argument("--child-env", metavar="KEY=VALUE", action="append", default=[],
                   help="environment of the own-process row's service on top of the unit's "
                        "(SERVICE_ENV); KEY= unsets it (e.g. COMPANION_TRIM=0 MALLOC_ARENA_MAX= "
                        "for the service as it was before issue 17's memory work)")
    p.add_argument("--trackers", default="default,klt",
                   help="VO rows: comma-separated [odometry] tracker values ('default' = the "
                        "config's default)")


# ------------------------------------------------------------------------------ peer process
def _peer_main(port_file: str, seconds: float, stop_file: str | None = None) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as M
    mav = M.MAVLink(None, 1, 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.002)
    with open(port_file, "w") as f:
        f.write(str(s.getsockname()[1]))
    boot0 = time.monotonic() - 50.0
    addr = None
    lat, usecs = [], []
    t_end = time.monotonic() + seconds
    next_att = next_hb = next_d = next_stop = time.monotonic()
    while time.monotonic() < t_end:
        if stop_file is not None and time.monotonic() >= next_stop:
            next_stop += 0.1
            if os.path.exists(stop_file):
                break
        try:
            data, addr = s.recvfrom(65536)
            t = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                typ = m.get_type()
                if typ == "VISION_POSITION_ESTIMATE":
                    lat.append((t - m.usec / 1e6) * 1e3)
                    usecs.append(m.usec)
                elif typ == "TIMESYNC" and m.tc1 == 0:
                    s.sendto(M.MAVLink_timesync_message(int((t - boot0) * 1e9), m.ts1).pack(mav), addr)
        except (socket.timeout, BlockingIOError):
            pass
        now = time.monotonic()
        if addr is None:
            continue
        if now >= next_hb:
            next_hb += 1.0
            s.sendto(M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav), addr)
        if now >= next_att:
            next_att += 0.02
            s.sendto(M.MAVLink_attitude_message(int((now - boot0) * 1000), 0.0, 0.0, 0.0, 0, 0, 0).pack(mav), addr)
        if now >= next_d:
            next_d += 0.05
            s.sendto(M.MAVLink_distance_sensor_message(int((now - boot0) * 1000), 20, 10000, 2000, 0, 0,
                                                       25, 0).pack(mav), addr)
    print(json.dumps({"latency_ms": lat, "usec": usecs}))


class _Peer:
    def __init__(self, seconds: float, tmpdir: str, stoppable: bool = False):
        pf = os.path.join(tmpdir, f"peer-port-{os.getpid()}-{time.monotonic_ns()}")
        self.stop_file = pf + ".stop" if stoppable else None
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from companion.tools.bench.service import _peer_main; "
                                   f"_peer_main({pf!r}, {seconds}, {self.stop_file!r})"],
            stdout=subprocess.PIPE, text=True)
        t_end = time.monotonic() + 20
        while not (os.path.exists(pf) and open(pf).read().strip()):
            if time.monotonic() > t_end or self.proc.poll() is not None:
                raise RuntimeError("bench peer did not start")
            time.sleep(0.02)
        self.port = int(open(pf).read())
        os.unlink(pf)

    def result(self) -> dict:
        if self.stop_file is not None:
            open(self.stop_file, "w").close()
        out, _ = self.proc.communicate(timeout=60)
        return json.loads(out)


# ------------------------------------------------------------------------------ frames
def _frames(w: int, h: int, fps: float, n: int) -> list[np.ndarray]:
    try:
        from companion.core.geometry import Camera
        from companion.core.odometry.synthetic import PlanarWorld, procedural_texture
        from companion.core.types import Attitude
        cam = Camera(w, h, 0.78 * w, 0.78 * w, (w - 1) / 2, (h - 1) / 2)
        world = PlanarWorld(procedural_texture(2048, seed=3), m_per_px=0.05)
        return [world.render(cam, (3.0 * i / fps - 20.0, 0.0, -20.0), Attitude(0.0, 0.0, 0.0))
                for i in range(n)]
    except Exception:
        import cv2
        rng = np.random.default_rng(0)
        tex = cv2.GaussianBlur(rng.integers(0, 256, (h, w + 4 * n), np.uint8), (0, 0), 2.0)
        return [np.ascontiguousarray(tex[:, 4 * i: 4 * i + w]) for i in range(n)]


def _camera_source(frames, fps, w, h):
    from companion.service.frames import CLOCK_LOCAL, FrameSource

    class Camera(FrameSource):
        kind = "bench-camera"

        def _run(self, stop):
            paced(fps, stop, lambda i, t: self._emit(frames[i % len(frames)], t, CLOCK_LOCAL, t))
    return Camera("bench", w, h)


class _NoVO:
    def process(self, frame, t, attitude, altitude):
        from companion.core.types import Estimate, Status
        c = np.zeros(21)
        c[0] = c[6] = c[11] = 0.25
        return Estimate(t, np.array([0.0, 0.0, -altitude]), 0.0, c, Status.OK)


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _mem_mb() -> dict:
    """This process's resident set (VmRSS) and its parts (Linux /proc/self/status), MiB:
    ``anon_mb`` private memory (heap, arrays, the loaded numba kernels' code), ``file_mb`` pages
    of files mapped (the libraries' code: shared with other processes, and the kernel may drop
    them; numba's LLVM alone is ~100 MB of it), ``shmem_mb`` shared memory (Zenoh's pools)."""
    return rss_mb()


def _summary(name, lat, n_frames, wall, cpu, extra=None) -> dict:
    lat = np.asarray(lat, float)
    row = {"path": name, "sent": int(len(lat)), "rate_hz": len(lat) / wall if wall else 0.0,
           "p50_ms": float(np.percentile(lat, 50)) if len(lat) else math.nan,
           "p99_ms": float(np.percentile(lat, 99)) if len(lat) else math.nan,
           "max_ms": float(lat.max()) if len(lat) else math.nan,
           "cpu_pct": 100.0 * cpu / wall if wall else math.nan, **_mem_mb(),
           "frames": n_frames}
    row.update(extra or {})
    return row


class _GcLog:
    """The garbage collector's passes while installed (``with``): (start monotonic s, generation,
    ms) of each, summarised over a time window by :meth:`summary`."""

    def __init__(self):
        self.passes: list[tuple[float, int, float]] = []
        self._t0 = None

    def _cb(self, phase, info):
        if phase == "start":
            self._t0 = time.monotonic()
        elif self._t0 is not None:
            self.passes.append((self._t0, info["generation"], (time.monotonic() - self._t0) * 1e3))

    def __enter__(self):
        import gc
        gc.callbacks.append(self._cb)
        return self

    def __exit__(self, *exc):
        import gc
        gc.callbacks.remove(self._cb)

    def summary(self, t0: float, t1: float) -> dict:
        """``gc_full``: full (generation-2) passes started in [t0, t1]; ``gc_max_ms``: the
        longest pass of any generation there (it stalls whichever thread runs it)."""
        w = [p for p in self.passes if t0 <= p[0] <= t1]
        return {"gc_full": sum(1 for p in w if p[1] == 2),
                "gc_max_ms": max((p[2] for p in w), default=0.0)}


def _bench_raw(frames, args, tmpdir) -> dict:
    from pymavlink.dialects.v20 import ardupilotmega as M
    peer = _Peer(args.seconds + 1.0, tmpdir)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.connect(("127.0.0.1", peer.port))
    mav = M.MAVLink(None, 1, 197)
    cov = [0.25] + [0.0] * 20
    period = 1.0 / args.fps
    c0, w0 = _cpu(), time.monotonic()
    t_next = w0
    n = 0
    while time.monotonic() - w0 < args.seconds:
        wait = t_next - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        t = time.monotonic()
        _ = frames[n % len(frames)]
        s.send(M.MAVLink_vision_position_estimate_message(int(t * 1e6), 0, 0, -20, 0, 0, 0, cov, 0).pack(mav))
        n += 1
        t_next += period
    wall, cpu = time.monotonic() - w0, _cpu() - c0
    s.close()
    res = peer.result()
    return _summary("raw pymavlink encode+send", res["latency_ms"], n, wall, cpu)


_SUBSCRIBER = """
import json, sys, time
from companion.io.zenoh_session import open_session
s = open_session([sys.argv[1]])
n = {}
def on(x):
    k = str(x.key_expr).rsplit("/", 1)[-1]
    n[k] = n.get(k, 0) + 1
sub = s.declare_subscriber("companion/**", on)
print("ready", flush=True)
sys.stdin.readline()
json.dump(n, open(sys.argv[2], "w"))
sub.undeclare(); s.close()
"""


def _bench_service(frames, args, tmpdir, estimator, name, tracker=None, telemetry=None) -> dict:
    from companion.config import Config
    from companion.service import Service
    cfg = Config().replace(mavlink={"url": "udpout:127.0.0.1:9", "autopilot": "px4"},
                           output={"time_base": "companion", "fill": "none"},
                           camera={"width": args.width, "height": args.height,
                                   "fx": 0.78 * args.width, "fy": 0.78 * args.width,
                                   "cx": (args.width - 1) / 2, "cy": (args.height - 1) / 2})
    if tracker:
        cfg = cfg.replace(odometry={"tracker": tracker})
    sub = None
    if telemetry is not None:
        # a watcher in another process (a dashboard stand-in that counts what it receives)
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        s.close()
        counts = os.path.join(tmpdir, f"sub-{time.monotonic_ns()}.json")
        sub = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, ep, counts], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
        sub.stdout.readline()
        cfg = cfg.replace(telemetry={"enabled": True, "connect": [ep], "frame_hz": telemetry})
    if estimator == "vo":
        from companion.core.odometry import VisualOdometry
        estimator = VisualOdometry(cfg)
        # warm up (numba compile / caches) outside the measurement
        from companion.core.types import Attitude
        for i in range(3):
            estimator.process(frames[i], 0.001 * (i + 1), Attitude(0.0, 0.0, 0.0), 20.0)
        estimator = VisualOdometry(cfg)
    # the peer starts after the warm-up (a cold numba cache can take many seconds)
    peer = _Peer(args.seconds + 3.0, tmpdir)
    cfg = cfg.replace(mavlink={"url": f"udpout:127.0.0.1:{peer.port}"})
    src = _camera_source(frames, args.fps, args.width, args.height)
    out = {}

    gc_log = _GcLog()

    async def main():
        svc = Service(cfg, estimator=estimator, frames=src)
        stop = asyncio.Event()
        task = asyncio.create_task(svc.run(stop))
        await asyncio.sleep(1.5)                  # link up, timesync, attitude flowing
        n0, d0 = src.stats["frames"], src.slot.dropped
        c0, w0 = _cpu(), time.monotonic()
        await asyncio.sleep(args.seconds)
        out.update(wall=time.monotonic() - w0, cpu=_cpu() - c0, frames=src.stats["frames"] - n0,
                   dropped=src.slot.dropped - d0, t0=w0, stats=dict(svc.stats),
                   vo_ms=[v for t, v in svc.pipeline.vo_times if t >= w0],
                   kf_ms=[v for t, v in getattr(svc.pipeline, "keyframe_times", ()) if t >= w0])
        stop.set()
        await task
    with gc_log:
        asyncio.run(main())
    res = peer.result()
    lat = [l for l, u in zip(res["latency_ms"], res["usec"]) if out["t0"] <= u / 1e6 <= out["t0"] + out["wall"]]
    vo = np.asarray(out["vo_ms"]) if out["vo_ms"] else np.array([math.nan])
    extra = {"dropped": out["dropped"], "vo_p50_ms": float(np.median(vo)),
             "vo_p99_ms": float(np.percentile(vo, 99)), "declined": out["stats"]["vpe_declined"],
             # the keyframe builds the service ran after sending (VisualOdometry.finish)
             "keyframe_builds": len(out["kf_ms"]),
             "keyframe_p50_ms": float(np.median(out["kf_ms"])) if out["kf_ms"] else math.nan,
             "keyframe_max_ms": float(np.max(out["kf_ms"])) if out["kf_ms"] else math.nan,
             **gc_log.summary(out["t0"], out["t0"] + out["wall"])}
    if sub is not None:
        sub.stdin.write("\n")
        sub.stdin.flush()
        sub.wait(30)
        with open(counts) as f:
            got = json.load(f)
        extra.update(received_vo=got.get("vo", 0), received_frames=got.get("frame", 0))
    return _summary(name, lat, out["frames"], out["wall"], out["cpu"], extra)


# ------------------------------------------------------------------ the service as its own process
#: The environment the systemd unit (deploy/companion.service) gives the service, beside
#: NUMBA_CACHE_DIR (the caller's is kept, so the bench uses the cache it warmed):
#: tests/test_bench_service.py checks the unit sets the same.
SERVICE_ENV = {"MALLOC_ARENA_MAX": "2", "PYTHONUNBUFFERED": "1"}
FRAME_KEY = "companion/bench/camera/down"


def _proc_cpu(pid: int) -> float:
    """utime + stime of another process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _bench_child(frames, args, tmpdir, name, tracker=None, env=None, start_timeout=300.0) -> dict:
    """The real service as a separate process (``companion run``, the unit's environment
    :data:`SERVICE_ENV`), fed over Zenoh on 127.0.0.1 by this process (framewire gray8 frames
    stamped with CLOCK_MONOTONIC when published), talking to the same kind of peer. Its memory
    is the child's /proc/PID/status at the end of the measurement (the RSS the service has on a
    vehicle: it holds no pre-rendered frames); CPU = the child's utime + stime over the window;
    VO ms from its flight log. Latency = capture (publish) -> on the wire, so it includes the
    Zenoh hop that a local camera would not have."""
    import threading

    from companion.io import framewire
    from companion.io.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session([ep])
    pub = session.declare_publisher(FRAME_KEY)
    peer = _Peer(start_timeout + args.seconds + 10.0, tmpdir, stoppable=True)
    logdir = os.path.join(tmpdir, f"log-{time.monotonic_ns()}")
    w, h = args.width, args.height
    sets = ["output.time_base='companion'", "output.fill='none'", f"camera.width={w}",
            f"camera.height={h}", f"camera.fx={0.78 * w}", f"camera.fy={0.78 * w}",
            f"camera.cx={(w - 1) / 2}", f"camera.cy={(h - 1) / 2}", f"frames.fps={args.fps}"]
    if tracker:
        sets.append(f"odometry.tracker='{tracker}'")
    cmd = [sys.executable, "-c", "import sys; from companion.cli import main; sys.exit(main())", "run",
           "--mavlink", f"udpout:127.0.0.1:{peer.port}", "--autopilot", "px4",
           "--frames", f"zenoh:{FRAME_KEY}", "--zenoh-connect", ep, "--zenoh-listen", "tcp/127.0.0.1:0",
           "--log-dir", logdir, "--log-json"]
    for x in sets:
        cmd += ["--set", x]
    child_env = {**os.environ, **SERVICE_ENV, **(env or {})}
    child_env = {k: v for k, v in child_env.items() if v is not None}     # None = unset
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             env=child_env)
    started = threading.Event()
    err_tail: list[str] = []

    def read_err():
        for line in child.stderr:
            err_tail.append(line)
            del err_tail[:-50]
            if '"msg": "started:' in line:
                started.set()
    threading.Thread(target=read_err, daemon=True).start()
    stop = threading.Event()
    published = [0]

    def publish():                      # the camera stand-in, 30 fps, from the start (warm-up
        def put(i, t):                  # included: a camera does not wait for the service)
            pub.put(framewire.encode(frames[i % len(frames)], int(t * 1e6), i))
            published[0] += 1
        paced(args.fps, stop, put)
    cam = threading.Thread(target=publish, daemon=True)
    cam.start()
    out: dict = {}
    try:
        t_end = time.monotonic() + start_timeout
        while not started.wait(0.1):
            if child.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"companion run did not start: {''.join(err_tail)[-2000:]}")
        time.sleep(1.5)                                  # link up, timesync, frames flowing
        n0, c0, w0 = published[0], _proc_cpu(child.pid), time.monotonic()
        time.sleep(args.seconds)
        out.update(wall=time.monotonic() - w0, cpu=_proc_cpu(child.pid) - c0,
                   frames=published[0] - n0, t0=w0, mem=rss_mb(child.pid, peak=True),
                   threads=_proc_threads(child.pid), smaps=_smaps_top(child.pid))
    finally:
        stop.set()
        cam.join(5)
        child.terminate()
        try:
            rc = child.wait(30)
        except subprocess.TimeoutExpired:
            child.kill()
            rc = child.wait(10)
        res = peer.result()
        pub.undeclare()
        session.close()
    lat = [l for l, u in zip(res["latency_ms"], res["usec"]) if out["t0"] <= u / 1e6 <= out["t0"] + out["wall"]]
    vo_ms = []
    from companion.service.flightlog import read_log
    try:
        for rec in read_log(logdir, kinds=("est",)):
            if out["t0"] <= rec.get("t", -1) <= out["t0"] + out["wall"] and rec.get("vo_ms") is not None:
                vo_ms.append(rec["vo_ms"])
    except (OSError, ValueError):
        pass
    vo = np.asarray(vo_ms) if vo_ms else np.array([math.nan])
    row = _summary(name, lat, out["frames"], out["wall"], out["cpu"],
                   {"dropped": out["frames"] - len(vo_ms), "vo_p50_ms": float(np.median(vo)),
                    "vo_p99_ms": float(np.percentile(vo, 99)), "process": "child", "exit_code": rc,
                    "threads": out["threads"], "smaps_top": out["smaps"],
                    "env": {k: v for k, v in {**SERVICE_ENV, **(env or {})}.items() if v is not None}})
    row.update(out["mem"])                  # the child's memory, not this process's
    return row


def _smaps_top(pid: int, n: int = 12) -> list[dict]:
    """Where a process's resident set is: /proc/PID/smaps summed per mapped file ("[anon]" for
    the heap and anonymous mappings), the ``n`` largest, MiB."""
    per: dict[str, list[float]] = {}
    cur = "[anon]"
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                parts = line.split()
                if not parts:
                    continue
                if not parts[0].endswith(":") or "-" in parts[0]:
                    cur = parts[5] if len(parts) > 5 else "[anon]"
                    cur = "[anon]" if cur in ("[heap]", "[stack]") else cur
                    per.setdefault(cur, [0.0, 0.0])
                elif parts[0] == "Rss:":
                    per[cur][0] += int(parts[1]) / 1024.0
                elif parts[0] == "Anonymous:":
                    per[cur][1] += int(parts[1]) / 1024.0
    except OSError:
        return []
    top = sorted(per.items(), key=lambda kv: -kv[1][0])[:n]
    return [{"map": os.path.basename(k) if k.startswith("/") else k, "rss_mb": round(v[0], 1),
             "anon_mb": round(v[1], 1)} for k, v in top]


def _proc_threads(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return -1


def run(args) -> dict:
    import tempfile
    single_thread()
    n = int(min(300, max(30, args.fps * 4)))
    frames = _frames(args.width, args.height, args.fps, n)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        rows.append(_bench_raw(frames, args, tmp))
        rows.append(_bench_service(frames, args, tmp, _NoVO(), "service, no VO"))
        if not args.no_vo:
            try:
                import companion.core.odometry  # noqa: F401
            except ImportError as e:
                print(f"(no VO row: {e})", file=sys.stderr)
            else:
                from companion.config import Config
                default = Config().odometry.tracker
                for tr in [t.strip() for t in args.trackers.split(",") if t.strip()]:
                    tr = default if tr == "default" else tr
                    if any(r.get("tracker") == tr and r.get("process") != "child" for r in rows):
                        continue
                    what = f"{tr}, {Config().odometry.klt.points} points" if tr == "klt" else tr
                    row = _bench_service(frames, args, tmp, "vo", f"service + VO ({what})", tr)
                    row["tracker"] = tr
                    rows.append(row)
                if not getattr(args, "no_child", False):
                    env = {k: (v or None) for k, v in (x.split("=", 1) for x in getattr(args, "child_env", []))}
                    row = _bench_child(frames, args, tmp, f"service + VO ({default}), own process", env=env)
                    row["tracker"] = default
                    rows.append(row)
                if args.telemetry:
                    for fhz, label in ((0.0, "telemetry"), (5.0, "telemetry + vo/frame 5 Hz")):
                        row = _bench_service(frames, args, tmp, "vo", f"service + VO ({default}) + {label}",
                                             default, telemetry=fhz)
                        row["tracker"] = default
                        rows.append(row)
    base = rows[0]
    for r in rows:
        r["p99_vs_raw"] = r["p99_ms"] / base["p99_ms"] if base["p99_ms"] > 0 else math.nan
    cols = ["path", "frames", "sent", "rate_hz", "p50_ms", "p99_ms", "max_ms", "p99_vs_raw",
            "cpu_pct", "rss_mb", "anon_mb", "file_mb", "dropped", "vo_p50_ms", "vo_p99_ms"]
    if args.telemetry:
        cols += ["received_vo", "received_frames"]
    cols += ["keyframe_builds", "keyframe_p50_ms", "gc_full", "gc_max_ms"]
    print(table(rows, cols, f"service latency capture -> VPE on the wire, {args.width}x{args.height} "
                            f"@ {args.fps:g} fps, {args.seconds:g} s per row (targets: p99 <= 25 ms, "
                            f"cpu <= 60 %)"))
    frames_mb = sum(f.nbytes for f in frames) / 2 ** 20
    print("gc_full / gc_max_ms: the garbage collector's full passes in the row's window / its "
          "longest pass of any generation (the service freezes the warmed-up program out of its "
          "walks: companion.service.memory.freeze_heap; COMPANION_GC_FREEZE=0 to compare)")
    print(f"RSS = this process after each row (rows accumulate); {frames_mb:.0f} MiB of its anon "
          f"are the {len(frames)} pre-rendered frames, which the service on a vehicle does not hold")
    for r in rows:
        if r.get("process") == "child":
            print(f"'{r['path']}': RSS of the `companion run` child itself (/proc/PID/status, "
                  f"{' '.join(f'{k}={v}' for k, v in r['env'].items())}): {r['rss_mb']:.0f} MiB = anon "
                  f"{r['anon_mb']:.0f} + file {r['file_mb']:.0f} + shmem {r['shmem_mb']:.0f} (Zenoh's "
                  f"frame pool: a local camera has none), peak {r['peak_rss_mb']:.0f}; latency includes "
                  f"the Zenoh hop; exit code {r['exit_code']}")
    return {"rows": rows, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "frames_mb": frames_mb,
            "args": vars(args), "environment": environment()}
