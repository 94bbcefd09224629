"""Flight log: append-only JSON lines, rotated, fsync'ed at least every ``fsync_s``.

Layout of ``[log] dir``::

    flight-20261213-191500-000.jsonl     one JSON object per line (see below)
    flight-20261213-191500-001.jsonl     next file after max_bytes (oldest beyond keep_files deleted)
    frames-20261213-191500/              only with [log] frames_every > 0: a flight folder
                                         (camera.yaml, frames.csv, telemetry.csv with the attitude
                                         and altitude used) that `companion replay` reads

Every line has ``k`` (kind) and ``wall`` (UNIX time, s). Kinds:

* ``start``  -- config (the effective TOML as a dict), version, frame source, link URL
* ``est``    -- one per VO result: ``t`` capture time (local monotonic s), ``t_ap`` (autopilot
  boot s, null if unknown), ``status``, ``x y z`` NED m, ``roll pitch yaw`` rad (attitude used +
  VO yaw), ``var`` [var_x, var_y, var_z] m^2 as sent, ``features``, ``threshold``, ``inliers``,
  ``keyframe``, ``reset`` (reset_counter sent), ``sent`` (what went out: "vpe", "inflated" or
  null), ``altitude`` m, ``vo_ms``, ``latency_ms`` (capture -> on the wire; for frames stamped in
  autopilot time, e.g. the SITL's, arrival at the service -> on the wire: ``latency_from`` says
  which, "capture" or "read")
* ``link``   -- link / autopilot events (connected, lost, reboot, stream requests, STATUSTEXT)
* ``stats``  -- every few seconds: frames, drops, bad frames, link counters

Durability: a writer thread writes each record at once (``write`` only enqueues: the event loop
never blocks on the disk), flushes, and fsyncs the file when the last fsync is older than
``fsync_s`` (and the directory after creating a file). A power cut therefore loses at most the
last ``fsync_s`` (+ the time the record waited in the queue, normally < 1 ms). A truncated last
line is skipped by :func:`read_log`.

``python -m companion.service.flightlog LOG [--tum OUT] [--summary]`` reads a log (a file or
the directory) and exports the estimates to TUM (``t x y z qx qy qz qw``, NED, t = capture time).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

__all__ = ["FlightLog", "read_log", "export_tum", "log_files", "last_sent"]

_STOP = object()


def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if hasattr(v, "tolist"):
        return _clean(v.tolist())
    return v


class FlightLog:
    def __init__(self, directory: str | os.PathLike, max_bytes: int = 64 << 20, fsync_s: float = 1.0,
                 keep_files: int = 50, frames_every: int = 0, camera=None):
        self.dir = Path(directory)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OSError(f"flight log: cannot create directory {self.dir}: {e}") from None
        if not os.access(self.dir, os.W_OK):
            raise OSError(f"flight log: directory {self.dir} is not writable")
        self.max_bytes, self.fsync_s, self.keep_files = int(max_bytes), float(fsync_s), int(keep_files)
        self.stamp = time.strftime("%Y%m%d-%H%M%S")
        self.index = 0
        self.records = 0
        self.fsyncs = 0
        self.errors = 0
        self._q: queue.Queue = queue.Queue(maxsize=100000)
        self._f = None
        self._size = 0
        self._open_next()
        self.frames_every = int(frames_every)
        self._frames = None
        self._frame_n = 0
        if self.frames_every > 0 and camera is not None:
            from companion.io.flight import FlightWriter
            self._frames = FlightWriter(self.dir / f"frames-{self.stamp}", camera)
        self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
        self._thread.start()

    @property
    def path(self) -> Path:
        return self.dir / f"flight-{self.stamp}-{self.index:03d}.jsonl"

    def _open_next(self) -> None:
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self.index += 1
        self._f = open(self.path, "a", encoding="utf-8")
        self._size = self._f.tell()
        try:
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
        self._last_fsync = time.monotonic()
        if self.keep_files > 0:
            files = log_files(self.dir)
            for old in files[:-self.keep_files]:
                try:
                    old.unlink()
                except OSError:
                    pass

    # -------------------------------------------------------------- producer side
    def write(self, kind: str, **fields) -> None:
        """Enqueue one record (never blocks; a full queue drops and counts)."""
        rec = {"k": kind, "wall": round(time.time(), 6)}
        rec.update(fields)
        try:
            self._q.put_nowait(rec)
        except queue.Full:
            self.errors += 1

    def frame(self, t: float, image, attitude=None, altitude: float | None = None) -> None:
        """Store every ``frames_every``-th frame (and the attitude/altitude used) in the flight
        folder beside the log. Called from the VO worker thread."""
        if self._frames is None:
            return
        self._frame_n += 1
        if (self._frame_n - 1) % self.frames_every:
            return
        try:
            self._frames.add_frame(t, image)
            if attitude is not None:
                self._frames.add_telemetry(t, attitude.roll, attitude.pitch, attitude.yaw, altitude)
            elif altitude is not None:
                self._frames.add_telemetry(t, altitude=altitude)
        except Exception:
            self.errors += 1

    def close(self) -> None:
        self._q.put(_STOP)
        self._thread.join(5.0)
        if self._frames is not None:
            self._frames.close()

    # -------------------------------------------------------------- writer thread
    def _run(self) -> None:
        while True:
            timeout = max(0.01, self.fsync_s - (time.monotonic() - self._last_fsync))
            try:
                rec = self._q.get(timeout=timeout)
            except queue.Empty:
                rec = None
            if rec is _STOP:
                break
            try:
                if rec is not None:
                    line = json.dumps(_clean(rec), separators=(",", ":")) + "\n"
                    self._f.write(line)
                    self._size += len(line)
                    self.records += 1
                    if self._q.empty():
                        self._f.flush()
                if time.monotonic() - self._last_fsync >= self.fsync_s:
                    self._f.flush()
                    os.fsync(self._f.fileno())
                    self.fsyncs += 1
                    self._last_fsync = time.monotonic()
                if self._size >= self.max_bytes:
                    self._open_next()
            except OSError:
                self.errors += 1
                time.sleep(0.05)
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
        except OSError:
            self.errors += 1


# ------------------------------------------------------------------------------ reading
def log_files(path: str | os.PathLike) -> list[Path]:
    p = Path(path)
    if p.is_file():
        return [p]
    return sorted(p.glob("flight-*.jsonl"))


def read_log(path: str | os.PathLike, kinds: tuple[str, ...] | None = None) -> Iterator[dict]:
    """All records of a log file or directory, in order. A line that is not valid JSON (the
    last line cut by a power loss) is skipped."""
    files = log_files(path)
    if not files:
        raise FileNotFoundError(f"no flight log (flight-*.jsonl) at {path}")
    for f in files:
        with open(f, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if kinds is None or rec.get("k") in kinds:
                    yield rec


def last_sent(path: str | os.PathLike, block_bytes: int = 1 << 18) -> dict | None:
    """The last ``est`` record of the newest log in ``path`` (a directory) that put something
    on the wire (``sent`` set); None when there is no log or no such record. What a restarted
    service continues from (its reset_counter, its last position); a line cut by a power loss
    is skipped. The files are read backwards ``block_bytes`` at a time: the record is usually
    in the last block, but a service that sent nothing for a while before the crash (lost,
    ~600 records per 256 kB) has it further back -- an older file's would give a stale
    reset_counter, possibly the very one last sent (the autopilot would then see no reset)."""
    for f in reversed(log_files(path) if Path(path).is_dir() else []):
        try:
            with open(f, "rb") as fh:
                for line in _lines_backward(fh, block_bytes):
                    try:
                        rec = json.loads(line)
                    except (json.JSONDecodeError, UnicodeDecodeError):
                        continue
                    if isinstance(rec, dict) and rec.get("k") == "est" and rec.get("sent"):
                        return rec
        except OSError:
            continue
    return None


def _lines_backward(fh, block: int) -> Iterator[bytes]:
    """The lines of a binary file, last first, reading ``block`` bytes at a time from its end."""
    fh.seek(0, os.SEEK_END)
    pos, rest = fh.tell(), b""
    while pos > 0:
        n = min(block, pos)
        pos -= n
        fh.seek(pos)
        lines = (fh.read(n) + rest).split(b"\n")
        rest = lines[0]                 # maybe the end of a line that starts in the block before
        yield from reversed(lines[1:])
    if rest:
        yield rest


def export_tum(path: str | os.PathLike, out: str | os.PathLike, sent_only: bool = False) -> int:
    """Write the estimates that had a position to a TUM file; returns the number of poses."""
    from companion.io.flight import quat_xyzw_from_euler, write_tum
    t, P, Q = [], [], []
    for r in read_log(path, ("est",)):
        if r.get("x") is None or (sent_only and not r.get("sent")):
            continue
        t.append(r["t"])
        P.append([r["x"], r["y"], r["z"]])
        Q.append(quat_xyzw_from_euler(r.get("roll") or 0.0, r.get("pitch") or 0.0, r.get("yaw") or 0.0))
    write_tum(out, t, P, Q)
    return len(t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.service.flightlog",
                                 description="read a companion flight log; export to TUM")
    ap.add_argument("log", help="flight log file or directory")
    ap.add_argument("--tum", metavar="OUT", help="write the estimates as TUM")
    ap.add_argument("--sent-only", action="store_true", help="only estimates that were sent")
    ap.add_argument("--summary", action="store_true", help="print record counts")
    a = ap.parse_args(argv)
    try:
        if a.tum:
            n = export_tum(a.log, a.tum, a.sent_only)
            print(f"wrote {n} poses to {a.tum}")
        if a.summary or not a.tum:
            counts: dict = {}
            lat, status, frm = [], {}, "capture"
            for r in read_log(a.log):
                counts[r.get("k")] = counts.get(r.get("k"), 0) + 1
                if r.get("k") == "est":
                    status[r.get("status")] = status.get(r.get("status"), 0) + 1
                    if r.get("latency_ms") is not None:
                        lat.append(r["latency_ms"])
                        frm = r.get("latency_from", "capture")
            for k, v in sorted(counts.items()):
                print(f"{k:8s} {v}")
            if status:
                print("status   " + ", ".join(f"{k} {v}" for k, v in sorted(status.items(), key=str)))
            if lat:
                lat.sort()
                q = lambda f: lat[min(len(lat) - 1, int(f * len(lat)))]
                print(f"latency  {frm} -> on the wire: p50 {q(0.5):.1f} ms, p99 {q(0.99):.1f} ms "
                      f"({len(lat)} estimates; add [frames] latency_s for VISO_DELAY_MS / EKF2_EV_DELAY)")
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
