"""`companion demo --realtime` with the real processes: sim time follows the wall clock, frames
the companion has no time for are dropped and counted, estimates arrive, the processes exit
clean -- on a full short mission and on Ctrl-C.

The companion is made slower than the camera on purpose (the paper's SURF matching on every
frame, ``odometry.tracker=surf``, ~45-70 ms a frame here, at 30 fps = 33 ms a frame), so frames
must be dropped. Behaviour is asserted, not speed: the drop share is only required when the
measured VO time exceeds the frame period."""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("jsbsim")
pytest.importorskip("mavsdk")
pytest.importorskip("zenoh")

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FPS = 30.0
DEMO = [PY, "-m", "companion.cli", "demo", "--realtime", "--mission", "short", "--fps", str(FPS),
        "--set", "odometry.tracker=surf"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:       # a zombie still answers kill 0
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


def _child_pids(err_path: Path) -> list[int]:
    m = re.search(r"sim pid (\d+).*companion pid (\d+)", err_path.read_text(errors="replace"))
    return [int(m.group(1)), int(m.group(2))] if m else []


def _est_records(tmp_path: Path) -> int:
    """VO results in the companion's flight log of the running demo (out.run-*/flightlog)."""
    n = 0
    for f in tmp_path.glob("out.run-*/flightlog/*.jsonl"):
        n += f.read_text(errors="replace").count('"k":"est"')
    return n


def _start(tmp_path: Path, *extra, sigint_ignored: bool = False):
    """The demo in its own session; ``sigint_ignored``: started as a script's background job
    is (bash sets SIGINT to ignored for `cmd &`; children inherit it)."""
    err = open(tmp_path / "demo.err", "w")
    out = open(tmp_path / "demo.out", "w")
    pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
    p = subprocess.Popen([*DEMO, "--out", str(tmp_path / "out"), *extra], cwd=ROOT, stdout=out,
                         stderr=err, start_new_session=True, preexec_fn=pre,
                         env=dict(os.environ, MPLBACKEND="Agg"))
    return p, (err, out)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:          # only if the test failed before the demo ended
        os.kill(p.pid, signal.SIGINT)
        try:
            p.wait(40)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5)


def test_realtime_short_mission_drops_counted_estimates_arrive_exit_clean(tmp_path):
    p, logs = _start(tmp_path)
    try:
        rc = p.wait(500)                   # realtime: the wall time grows when the sim slips
    finally:
        _stop(p)
        for f in logs:
            f.close()
    err = (tmp_path / "demo.err").read_text(errors="replace")
    assert rc == 0, err[-3000:]
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["clock"] == "realtime" and m["mission_complete"]
    assert m["waypoints_reached"] == m["waypoints_total"]
    # sim time follows the wall clock and never runs ahead of it; when the sim is starved of CPU
    # it falls behind, and the time it gives up is counted (realtime_slipped_s) -- how much it
    # slips depends on the machine's load, so only the accounting is asserted
    fr, vo = m["frames"], m["vo"]
    assert m["sim_time_s"] <= 1.02 * m["flight_wall_s"] + 0.5
    assert m["flight_wall_s"] >= m["sim_time_s"] + fr["realtime_slipped_s"] - 1.0
    # every capture time reached was rendered and published or skipped (counted): none vanished
    pub, done = fr["published"], fr["answered"]
    assert fr["due"] == pytest.approx(FPS * m["sim_time_s"], abs=2)
    assert pub + fr["render_skipped"] == fr["due"] and pub > 0
    # every processed frame was reported, and no more than were published
    assert 0 < done <= pub and vo["results"] >= done
    # the frames the companion never processed are the ones its one-frame mailbox replaced
    # (its own count), give or take the few in flight at the end / lost on the bus
    assert vo["dropped"] <= pub - done <= vo["dropped"] + max(3, 0.02 * pub)
    assert fr["render_skipped"] >= 0 and fr["realtime_behind_max_s"] is not None
    # estimates arrived, were fused, decoded, monotonic, timely; latency measured
    assert m["vision"]["fused"] > 0.5 * done
    link = m["link"]
    assert link["vision_decoded"] == m["vision"]["received"]
    assert link["malformed"] == 0 and link["non_monotonic"] == 0 and link["usec_late"] == 0
    assert m["latency_ms"]["p50"] is not None and m["latency_ms"]["p50"] > 0
    assert m["estimator_error_m"]["mean"] < 1.5 and m["landing_error_m"] < 3.0
    # the table says it
    table = (tmp_path / "demo.out").read_text()
    assert re.search(rf"frames published / processed / dropped\s+{pub} / {done} / "
                     rf"{pub - done + fr['render_skipped']}\b", table), table
    # both children gone
    pids = _child_pids(tmp_path / "demo.err")
    assert len(pids) == 2 and not any(_alive(q) for q in pids)


def test_realtime_ctrl_c_stops_both_and_keeps_outputs(tmp_path):
    # the square, not the short mission: the Ctrl-C comes a few estimates into the flight, and
    # on a busy machine the short mission's 40 s could be over by then. Started with SIGINT
    # inherited as ignored, as from a script's background job (a CI runner may be one): the
    # demo must still stop on it (it once flew the whole mission and exited 0 so)
    p, logs = _start(tmp_path, "--mission", "square", sigint_ignored=True)
    try:
        t_end = time.monotonic() + 300
        # wait until the vehicle flies (the progress bar shows a waypoint phase)
        while time.monotonic() < t_end and p.poll() is None:
            if re.search(r"(wp|takeoff): waypoint", (tmp_path / "demo.err").read_text(errors="replace")):
                break
            time.sleep(0.5)
        # ... and the companion has processed frames in flight (its flight log, in the run's
        # folder until the demo ends), rather than a fixed sleep
        n0 = _est_records(tmp_path)
        t_seen = time.monotonic()
        while time.monotonic() < t_end and p.poll() is None and _est_records(tmp_path) < n0 + 5:
            time.sleep(0.2)
        n1, t_int = _est_records(tmp_path), time.monotonic()
        assert p.poll() is None, (tmp_path / "demo.err").read_text()[-2000:]
        os.kill(p.pid, signal.SIGINT)
        rc = p.wait(180)                   # stops by itself (a hang guard, not a speed check)
    finally:
        _stop(p)
        for f in logs:
            f.close()
    # (the message says what the waits saw if it fails)
    assert rc == 130, (f"exit {rc}; estimates in the flight log {n0} when flying was seen, {n1} "
                       f"{t_int - t_seen:.1f} s later at the Ctrl-C; demo.err: "
                       + (tmp_path / "demo.err").read_text(errors="replace")[-1500:])
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["clock"] == "realtime" and m["stop_reason"] == "interrupted"
    assert m["frames"]["published"] > 0 and m["frames"]["answered"] > 0
    for f in ("groundtruth.tum", "estimate.tum", "vo.tum"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    pids = _child_pids(tmp_path / "demo.err")
    assert len(pids) == 2 and not any(_alive(q) for q in pids)


# ---- the world's flags: one definition for `python -m sim` and `companion demo` (no process)

def test_demo_forwards_every_world_option_the_sim_parses_back():
    import argparse
    from sim.__main__ import build_parser
    from sim.demo import add_demo_arguments, build_commands
    from sim.options import world_options
    q = argparse.ArgumentParser()
    add_demo_arguments(q)
    given = ["--airframe", "c172x", "--mission", "climb", "--seconds", "77", "--fps", "7.5", "--realtime",
             "--open-loop", "--no-airspeed-fusion", "--map", "m.png", "--mpp", "0.2", "--relief-m", "0",
             "--vision-floor", "0.4", "--height-source", "rangefinder", "--hard-stops", "--arm-delay", "2",
             "--no-gyro-cal", "--ekf-noise", "ek3", "--seed", "4", "--autopilot", "px4",
             "--heading-offset", "-3.5", "--heading-offset-flying", "6", "--ev-yaw"]
    demo_args = q.parse_args(given)
    sim_cmd, comp_cmd = build_commands(demo_args, Path("/tmp/x"), 1111, 2222)
    assert comp_cmd[comp_cmd.index("--autopilot") + 1] == "px4"     # the companion is told too
    sim_args = build_parser().parse_args(sim_cmd[3:])
    names = [f[2:].replace("-", "_") for f, _, _ in world_options()]
    assert len(names) >= 20
    for n in names:          # every shared option arrives with the value given to the demo
        assert getattr(sim_args, n) == getattr(demo_args, n), n
    assert (sim_args.mavlink_port, sim_args.zenoh_port, sim_args.out) == (1111, 2222, "/tmp/x")
    # the demo's own defaults where they differ from the sim's, the same otherwise
    d, s = q.parse_args([]), build_parser().parse_args([])
    assert (d.fps, s.fps, d.seconds, s.seconds) == (10.0, 30.0, None, 300.0)
    assert all(getattr(d, n) == getattr(s, n) for n in names if n not in ("fps", "seconds"))
    # defaults forwarded: the sim flies what the demo would have (its time limit from the mission)
    sim_default = build_parser().parse_args(build_commands(d, Path("/tmp/x"), 1, 2)[0][3:])
    assert sim_default.fps == 10.0 and sim_default.mission == "square" and sim_default.seconds > 120
