"""Closed loop with the real processes: `python -m sim` (JSBSim + stand-in EKF + MAVSDK) and
`companion run` (the service with the real VO), over MAVLink UDP and Zenoh on 127.0.0.1,
lockstep, a short mission; and the failure paths (no companion, wrong port, companion killed)."""
import json
import os
import signal
import socket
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


def free_port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def start_sim(tmp, pm, pz, *extra, name="sim"):
    log = open(tmp / f"{name}.log", "w")
    cmd = [PY, "-m", "sim", "--mavlink-port", str(pm), "--zenoh-port", str(pz), "--fps", "10",
           "--out", str(tmp / "out"), "--progress-jsonl", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True,
                            start_new_session=True), log


def start_companion(tmp, pm, pz, *extra):
    log = open(tmp / "companion.log", "w")
    cmd = [PY, "-m", "companion.cli", "run", "--mavlink", f"udpout:127.0.0.1:{pm}",
           "--frames", "zenoh:companion/uav1/camera/down", "--zenoh-connect", f"tcp/127.0.0.1:{pz}",
           "--lockstep", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True), log


def stop(p, sig=signal.SIGTERM, wait=10.0):
    if p.poll() is None:
        os.kill(p.pid, sig)
        try:
            p.wait(wait)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5)
    return p.returncode


def fly_short_mission(tmp, *autopilot):
    """The sim and the companion (both told ``autopilot``, e.g. ``--autopilot px4``) fly the short
    mission in lockstep; both must exit 0. Returns the sim's metrics.json and the two processes."""
    pm, pz = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    sim, slog = start_sim(tmp, pm, pz, "--mission", "short", "--seconds", "90", *autopilot)
    comp, clog = start_companion(tmp, pm, pz, *autopilot)
    try:
        sim.wait(540)                       # lockstep: slower on a busy machine, same flight
    finally:
        stop(sim, signal.SIGINT, 20)
        rc_comp = stop(comp)
        slog.close(), clog.close()
    assert sim.returncode == 0, (tmp / "sim.log").read_text()[-2000:]
    assert rc_comp == 0
    return json.loads((tmp / "out" / "metrics.json").read_text()), sim, comp


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of ours still answers kill 0; reaped processes do not
    try:
        return Path(f"/proc/{pid}/status").read_text().find("State:\tZ") < 0
    except OSError:
        return False


def test_closed_loop_short_mission_flies_on_vision(tmp_path):
    m, sim, comp = fly_short_mission(tmp_path)
    # flew the mission on its own estimate, fed by the companion's vision only
    assert m["nav"] == "ekf" and m["mission_complete"]
    assert m["waypoints_reached"] >= 2
    # (measured 2026-12-14 with the boot fixes -- a lone rangefinder glitch on the ground is no
    # longer taken as the height, the stand-in says disarmed until it arms, the companion holds
    # the pose while landed: 0.12 m mean, 0.22 m max, landing 0.26 m; the margins were 1.5 / 4 / 3)
    assert m["estimator_error_m"]["mean"] < 0.4 and m["estimator_error_m"]["max"] < 1.0
    assert m["landing_error_m"] < 1.0
    # the boot: disarmed on the ground, the companion sends the held origin, then the vehicle arms;
    # nothing moved it before it was 2 m up (0.02-0.07 m measured; 0.25 m with the boot glitch)
    clog_text = (tmp_path / "companion.log").read_text()
    assert "holding the pose [0.0, 0.0, 0.0]" in clog_text and "autopilot armed" in clog_text
    import numpy as np
    tr = np.load(tmp_path / "out" / "truth.npz")
    est = np.loadtxt(tmp_path / "out" / "estimate.tum", ndmin=2)
    i2 = int(np.argmax(-tr["position"][:, 2] > 2.0))
    t2 = tr["t"][i2]
    e2 = est[np.searchsorted(est[:, 0], t2)]
    assert np.hypot(*(e2[1:3] - tr["position"][i2, :2])) < 0.2
    assert m["vision"]["fused"] > 150
    # every estimate decoded, none malformed, monotonic, matched to its frame, timely
    link = m["link"]
    assert link["vision_decoded"] == m["vision"]["received"]
    assert link["malformed"] == 0 and link["non_monotonic"] == 0
    assert link["usec_mismatch"] == 0 and link["usec_late"] == 0
    assert m["frames"]["answered"] >= m["frames"]["published"] - 1
    for f in ("groundtruth.tum", "estimate.tum", "vo.tum", "truth.npz", "track.png"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    assert not alive(sim.pid) and not alive(comp.pid)


def test_px4_stand_in_flies_on_vision_to_the_ground_without_a_failsafe(tmp_path):
    """The stand-in in PX4 mode (issue 16) and the companion told so: PX4's land detector on the
    EKF's velocities, EKF2's dead reckoning with its blind-land failsafe after 5 s without a
    position (also on the climb and at touch-down), PX4's own TIMESYNC; the companion's usec on
    its own clock. The service must keep the autopilot fed near the ground (a held pose with a
    growing sigma, then the landed hold) without fighting the land detector."""
    m, sim, comp = fly_short_mission(tmp_path, "--autopilot", "px4")
    assert m["autopilot"] == "px4" and m["nav"] == "ekf"
    # no blind land, and the mission ended by PX4's land detector disarming
    assert m["failsafe"] == "" and m["mission_complete"]
    # one landing and one take-off: the landed hold did not make the EKF jump (a take-off)
    ld = m["land_detector"]
    assert ld["landings"] == 1 and ld["takeoffs"] == 1, ld
    # vision all the way down: never more than a few frames without an estimate (0.1 s each)
    v = m["vision"]
    assert v["gap_max_s"] < 1.0 and v["gap_max_below_3m_s"] < 1.0, v
    assert v["fused"] > 150 and m["link"]["malformed"] == 0 and m["link"]["non_monotonic"] == 0
    # and it flew the mission on it (ArduPilot's test above: 0.12 m mean, landing 0.26 m)
    assert m["waypoints_reached"] == m["waypoints_total"]
    assert m["estimator_error_m"]["mean"] < 0.5 and m["landing_error_m"] < 1.0


def test_sim_without_companion_says_what_is_missing(tmp_path):
    pm, pz = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    sim, slog = start_sim(tmp_path, pm, pz, "--mission", "short", "--connect-timeout", "3")
    try:
        rc = sim.wait(180)                                  # gives up by itself (not a hang)
    finally:
        stop(sim)
        slog.close()
    err = (tmp_path / "sim.log").read_text()
    assert rc == 3
    assert "no companion" in err and f"127.0.0.1:{pm}" in err and "companion/uav1/camera/down" in err


def test_companion_on_the_wrong_port_and_companion_alone_do_not_hang(tmp_path):
    pm, pz = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    wrong = free_port(socket.SOCK_DGRAM)
    # the companion first, up (its Zenoh peer retries the sim's endpoint until it listens) before
    # the sim's connect timeout starts: how long a start takes must not decide the message
    comp, clog = start_companion(tmp_path, wrong, pz)       # frames reach it, MAVLink does not
    sim = None
    try:
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end and comp.poll() is None and \
                "started:" not in (tmp_path / "companion.log").read_text(errors="replace"):
            time.sleep(0.2)
        assert comp.poll() is None, (tmp_path / "companion.log").read_text()[-2000:]
        sim, slog = start_sim(tmp_path, pm, pz, "--mission", "short", "--connect-timeout", "8")
        rc = sim.wait(180)
        time.sleep(1.0)
        assert comp.poll() is None                          # the companion keeps waiting ...
        rc_comp = stop(comp, wait=60.0)                     # ... and stops on SIGTERM (exit 0)
    finally:
        if sim is not None:
            stop(sim)
            slog.close()
        stop(comp)
        clog.close()
    err = (tmp_path / "sim.log").read_text()
    assert rc == 3 and "no HEARTBEAT" in err and "no subscriber" not in err, err[-2000:]
    assert rc_comp == 0


def test_companion_going_away_mid_flight_stops_the_sim_cleanly(tmp_path):
    pm, pz = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    sim, slog = start_sim(tmp_path, pm, pz, "--mission", "short", "--seconds", "90")
    comp, clog = start_companion(tmp_path, pm, pz)
    try:
        t_end = time.monotonic() + 300
        answered = 0
        while answered < 30 and time.monotonic() < t_end and sim.poll() is None:
            line = sim.stdout.readline()
            if line.startswith("{"):
                answered = json.loads(line).get("answered", answered)
        assert answered >= 30
        os.kill(comp.pid, signal.SIGKILL)                   # the Zenoh + MAVLink peer vanishes
        comp.wait(30)
        rc = sim.wait(180)                  # the sim notices and stops by itself (not a hang)
    finally:
        stop(sim, signal.SIGINT, 20), stop(comp)
        slog.close(), clog.close()
    err = (tmp_path / "sim.log").read_text()
    assert rc == 1
    assert "stopped answering" in err or "HEARTBEAT stopped" in err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())   # partial results kept
    assert m["frames"]["answered"] >= 30


def test_demo_ctrl_c_stops_both_processes_and_still_writes_results(tmp_path):
    """SIGTERM (a service manager, `kill PID`) is handled like Ctrl-C (SIGINT, tested in
    test_sitl_realtime.py): both children stopped, results written, exit 130."""
    import re
    out = tmp_path / "demo"
    p = subprocess.Popen([PY, "-m", "sim.demo", "--mission", "short", "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    pids = []
    try:
        t_end = time.monotonic() + 300
        buf = ""
        while time.monotonic() < t_end and p.poll() is None:
            ch = p.stderr.read(1)
            buf += ch
            if not pids:
                mm = re.search(r"sim pid (\d+) \(.*companion pid (\d+);", buf)
                if mm:
                    pids = [int(mm.group(1)), int(mm.group(2))]
            if re.search(r"frames (\d{2,})", buf):         # flying, >= 10 frames answered
                break
        assert pids, buf[-2000:]
        os.kill(p.pid, signal.SIGTERM)                     # like Ctrl-C
        rest, _ = p.communicate(timeout=60)
    finally:
        stop(p)
    assert p.returncode == 130
    m = json.loads((out / "metrics.json").read_text())
    assert m["stop_reason"] == "interrupted" and m["frames"]["answered"] >= 10
    assert (out / "estimate.tum").stat().st_size > 0 and (out / "companion.log").exists()
    for pid in pids:
        assert not alive(pid), f"process {pid} left behind"
