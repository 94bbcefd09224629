"""`companion run` as a real subprocess: stops cleanly on SIGTERM (also while frames flow: a
hard-stop timer ends it 1.7 s after the signal even inside a VO frame), clear fatal errors,
config errors, works with no config file, talks MAVLink to a real peer. How fast it stops is not
asserted (a busy machine delays any process); the bounds below only catch a hang."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_service_peer import M, Peer

EXE = [sys.executable, "-m", "companion.cli", "run"]


def start(args, **kw):
    return subprocess.Popen(EXE + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), **kw)


def wait_for(pred, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_run_without_config_talks_to_the_autopilot_and_stops_on_sigterm(tmp_path):
    peer = Peer()
    proc = start(["--mavlink", f"udpout:127.0.0.1:{peer.port}", "--frames", "synthetic:640x480@5", "--log-json",
                  "--log-dir", str(tmp_path / "log")])
    try:
        assert wait_for(lambda: any(m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL
                                    for m in peer.msgs("COMMAND_LONG")), 20.0), proc.stderr
        hb = peer.msgs("HEARTBEAT")
        assert hb and hb[0].type == M.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].get_srcComponent() == 197
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60.0)
        err = proc.stderr.read()
        assert rc == 0, err
        assert '"msg": "SIGTERM: stopping"' in err          # JSON lines on stderr
        assert list((tmp_path / "log").glob("flight-*.jsonl"))
    finally:
        if proc.poll() is None:
            proc.kill()
        peer.close()


def test_sigterm_while_frames_flow_stops_cleanly():
    peer = Peer()
    proc = start(["--mavlink", f"udpout:127.0.0.1:{peer.port}", "--frames", "synthetic:640x480@30"])
    try:
        # frames flowing: estimates reach the autopilot (bounded wait: the VO warms up first)
        assert wait_for(lambda: peer.msgs("VISION_POSITION_ESTIMATE") or proc.poll() is not None,
                        120.0)
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60.0) == 0, proc.stderr.read()
        # after the warm-up the program's objects left the garbage collector's walks
        # (companion.service.memory.freeze_heap: its full passes stalled frames)
        assert "frozen out of the garbage collector" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        peer.close()


@pytest.mark.parametrize("args,code,words", [
    (["--mavlink", "udpin:127.0.0.1"], 2, "[mavlink] url"),
    (["--set", "output.when_lost=maybe"], 2, "when_lost = 'maybe' is not allowed"),
    (["--set", "nosuch.key=1"], 2, "unknown section"),
    (["--set", "output"], 2, "SECTION.KEY=VALUE"),
    (["--frames", "/nonexistent/video.mp4"], 1, "no such file"),
    (["--mavlink", "udpin:127.0.0.1:14551", "--frames", "synthetic:640x480@5",
      "--set", "mavlink.signing_key='/nonexistent/key'"], 1, "signing key file"),
    ([], 2, "no frame source: give --frames SOURCE"),                           # issue 11.15
    (["--mavlink", "tcp:nonexistent.invalid:5760", "--frames", "synthetic:640x480@5"], 1,
     "does not resolve"),                                                       # issue 11.7
])
def test_fatal_and_config_errors_exit_nonzero_with_the_reason(args, code, words):
    p = subprocess.run(EXE + args, capture_output=True, text=True, timeout=30)
    assert p.returncode == code, p.stderr
    assert words in p.stderr


def test_config_file_mistakes_are_named(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[mavlink]\nurl = "udpin:127.0.0.1:14550"\nattitude_hz = "fast"\n'
                 '[output]\nrate_hz = 0.1\nbogus = 1\n')
    p = subprocess.run(EXE + ["--config", str(f)], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert "attitude_hz" in p.stderr and "bogus" in p.stderr and str(f) in p.stderr


def test_port_in_use_is_a_clear_fatal_error():
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        p = subprocess.run(EXE + ["--mavlink", f"udpin:127.0.0.1:{port}", "--frames", "synthetic:640x480@5"],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 1 and "in use" in p.stderr.lower()
    finally:
        s.close()


def test_check_config_checks_the_machine(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[mavlink]\nsigning_key = "/nonexistent/key"\n[frames]\nsource = "/nonexistent/v.mp4"\n'
                 '[telemetry]\nenabled = true\n')
    p = subprocess.run([sys.executable, "-m", "companion.cli", "check-config", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    assert "signing key file" in p.stderr and "no such file" in p.stderr
    assert "warning: [telemetry]" in p.stderr
    assert "[mavlink]" in p.stdout                                    # the effective config
    assert "--no-machine" in p.stderr             # the hint for a config meant for another machine
    ok = subprocess.run([sys.executable, "-m", "companion.cli", "check-config",
                         str(Path(__file__).parents[1] / "deploy" / "companion.example.toml"),
                         "--no-machine"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr


def test_folder_replay_loses_no_frame_and_exits_at_end(tmp_path):
    pytest.importorskip("companion.core.odometry")
    import cv2
    import numpy as np
    from companion.service.flightlog import read_log
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (120, 400), np.uint8), (0, 0), 2.0)
    (tmp_path / "imgs").mkdir()
    for i in range(12):
        cv2.imwrite(str(tmp_path / "imgs" / f"f{i:03d}.png"), tex[:, 3 * i:3 * i + 160])
    peer = Peer()
    try:
        p = subprocess.run(EXE + ["--mavlink", f"udpout:127.0.0.1:{peer.port}", "--frames",
                                  str(tmp_path / "imgs"), "--exit-at-end", "--log-dir", str(tmp_path / "log"),
                                  "--set", "camera.width=160", "--set", "camera.height=120",
                                  "--set", "camera.cx=79.5", "--set", "camera.cy=59.5"],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert "frame source ended" in p.stderr
        est = list(read_log(tmp_path / "log", ("est",)))
        assert len(est) == 12                              # not realtime: nothing dropped
    finally:
        peer.close()
