"""Bad config and bad files through the real command line (issue 13): every error path of
``companion check-config``, flight folders and ``.tlog`` input must end with a non-zero exit, no
traceback, and one line that says what is wrong (and where). ``CASES``: (name, make(dir) ->
path, argv with ``{p}`` for that path, words the line must contain)."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

__all__ = ["CASES", "run_case", "good_flight"]


def good_flight(root: Path, n: int = 6) -> Path:
    """A small valid flight folder (64x48 frames, telemetry.csv, groundtruth.tum)."""
    from companion.core.geometry import Camera
    from companion.io.flight import FlightWriter, quat_xyzw_from_euler
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    rng = np.random.default_rng(0)
    with FlightWriter(root, cam) as w:
        for i in range(n):
            w.add_frame(0.1 * i, rng.integers(0, 256, (48, 64), dtype=np.uint8))
            w.add_groundtruth(0.1 * i, [i, 0.0, -20.0], quat_xyzw_from_euler(0.0, 0.0, 0.0))
        for k in range(40):
            w.add_telemetry(0.02 * k, 0.0, 0.0, 0.1, 20.0)
    return root


def _edit(p: Path, line_no: int, new: str) -> None:
    lines = p.read_text().splitlines()
    lines[line_no - 1] = new
    p.write_text("\n".join(lines) + "\n")


def _line_of(p: Path, key: str) -> int:
    for i, l in enumerate(p.read_text().splitlines(), 1):
        if l.startswith(key + ":"):
            return i
    raise KeyError(key)


def _flight(mutate):
    def make(d: Path) -> Path:
        root = good_flight(d / "flight")
        mutate(root)
        return root
    return make


def _text(name: str, text: str | bytes):
    def make(d: Path) -> Path:
        p = d / name
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
        return p
    return make


def _tlog(kind: str):
    def mutate(root: Path) -> None:
        (root / "telemetry.csv").unlink()
        p = root / "flight.tlog"
        if kind == "empty":
            p.write_bytes(b"")
        elif kind == "garbage":
            p.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
        else:   # valid records cut in the middle of one, and no ATTITUDE at all
            from pymavlink.dialects.v20 import common as mavlink
            mav = mavlink.MAVLink(None, 1, 1)
            out = bytearray()
            for k in range(20):
                m = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
                out += struct.pack(">Q", (1000 + 20 * k) * 1000) + m.pack(mav)
            p.write_bytes(bytes(out[:-7]))
    return mutate


def _unlink(name):
    return lambda r: (r / name).unlink()


CFG = ["check-config", "{p}", "--no-machine"]
REPLAY = ["replay", "{p}", "--no-plot", "--no-progress", "--out", "{d}/out"]

CASES = [
    # check-config
    ("config: no such file", lambda d: d / "nope.toml", CFG, ["nope.toml"]),
    ("config: a directory", lambda d: d, CFG, ["directory"]),
    ("config: binary", _text("bin.toml", bytes(range(256)) * 4), CFG, ["bin.toml"]),
    ("config: bad TOML", _text("bad.toml", "[mavlink\nurl = 1\n"), CFG, ["bad.toml"]),
    ("config: unknown key", _text("k.toml", "[output]\nwhen_lots = 1\n"), CFG, ["when_lots"]),
    ("config: unknown section", _text("s.toml", "[outptu]\nx = 1\n"), CFG, ["outptu"]),
    ("config: wrong type", _text("t.toml", '[mavlink]\nattitude_hz = "fast"\n'), CFG, ["attitude_hz"]),
    ("config: out of range", _text("r.toml", "[camera]\nwidth = 3\n"), CFG, ["width"]),
    ("config: bad choice", _text("c.toml", '[output]\nwhen_lost = "maybe"\n'), CFG, ["when_lost"]),
    ("config: impossible combination",
     _text("i.toml", "[adaptive]\nrange_min = 2000\nrange_max = 1000\n"), CFG, ["range_max"]),
    # flight folders
    ("flight: not a folder", lambda d: d / "nope", REPLAY, ["nope"]),
    ("flight: empty folder", lambda d: (d / "empty").mkdir() or d / "empty", REPLAY, ["camera.yaml"]),
    ("flight: camera.yaml missing", _flight(_unlink("camera.yaml")), REPLAY, ["camera.yaml"]),
    ("flight: camera.yaml bad YAML",
     _flight(lambda r: _edit(r / "camera.yaml", _line_of(r / "camera.yaml", "fy"), "fy: [1, 2")),
     REPLAY, ["camera.yaml"]),
    ("flight: camera fx 0",
     _flight(lambda r: _edit(r / "camera.yaml", _line_of(r / "camera.yaml", "fx"), "fx: 0")),
     REPLAY, ["fx"]),
    ("flight: frames.csv missing", _flight(_unlink("frames.csv")), REPLAY, ["frames.csv"]),
    ("flight: frames.csv bad time",
     _flight(lambda r: _edit(r / "frames.csv", 3, "abc,frames/frame_000001.png")),
     REPLAY, ["frames.csv:3"]),
    ("flight: frame file missing",
     _flight(lambda r: (r / "frames" / "frame_000003.png").unlink()), REPLAY, ["frames.csv"]),
    ("flight: frame not an image",
     _flight(lambda r: (r / "frames" / "frame_000002.png").write_bytes(b"not a png")),
     REPLAY, ["frames.csv:4"]),
    ("flight: telemetry missing", _flight(_unlink("telemetry.csv")), REPLAY, ["telemetry"]),
    ("flight: telemetry bad number",
     _flight(lambda r: _edit(r / "telemetry.csv", 6, "0.08,x,0,0,20")), REPLAY, ["telemetry.csv:6"]),
    ("flight: telemetry backwards",
     _flight(lambda r: _edit(r / "telemetry.csv", 7, "0.01,0,0,0,20")), REPLAY, ["telemetry.csv:7"]),
    ("flight: groundtruth bad line",
     _flight(lambda r: _edit(r / "groundtruth.tum", 3, "0.1 1 2 3 0 0 1")), REPLAY,
     ["groundtruth.tum:3"]),
    # .tlog input
    (".tlog: empty", _flight(_tlog("empty")), REPLAY, ["flight.tlog"]),
    (".tlog: random bytes", _flight(_tlog("garbage")), REPLAY, ["flight.tlog"]),
    (".tlog: truncated, no ATTITUDE", _flight(_tlog("truncated")), REPLAY, ["flight.tlog"]),
]


def run_case(workdir: str, name: str, make, argv: list, want: list) -> dict:
    """Run one case: {"case", "exit", "line" (the last line of stderr), "lines", "traceback",
    "ok"}. ok = exit != 0, no traceback, one line on stderr, naming every word of ``want``."""
    d = Path(workdir) / name.replace(" ", "_").replace(":", "").replace("/", "_").replace(".", "")
    d.mkdir(parents=True, exist_ok=True)
    p = make(d)
    args = [a.replace("{p}", str(p)).replace("{d}", str(d)) for a in argv]
    r = subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                       text=True, timeout=600, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    tb = "Traceback" in r.stderr
    line = lines[-1] if lines else ""
    text = r.stderr
    ok = r.returncode != 0 and not tb and len(lines) == 1 and all(w in text for w in want)
    return dict(case=name, exit=r.returncode, line=line[:300], lines=len(lines), traceback=tb,
                ok=ok)
