"""Flight log: append-only JSON lines, fsync at least every fsync_s, rotation, read back, TUM."""
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.service.flightlog import FlightLog, export_tum, last_sent, log_files, read_log


def test_records_reach_the_disk_within_fsync_s_and_read_back(tmp_path):
    log = FlightLog(tmp_path, fsync_s=0.2)
    try:
        for i in range(50):
            log.write("est", t=float(i), x=i * 0.5, y=1.0, z=-20.0, roll=0.0, pitch=0.0, yaw=0.1,
                      status="ok", sent="vpe", residual=math.nan)
        t_end = time.monotonic() + 60.0          # the writer thread: bounded wait, not a fixed sleep
        while (len(list(read_log(tmp_path))) < 50 or log.fsyncs < 1) and time.monotonic() < t_end:
            time.sleep(0.05)
        # without close: another reader sees every record on disk, and the file was fsync'ed
        recs = list(read_log(tmp_path))
        assert len(recs) == 50 and recs[10]["x"] == 5.0 and recs[0]["residual"] is None
        assert log.fsyncs >= 1
    finally:
        log.close()


def test_fsync_happens_at_least_every_fsync_s_while_writing(tmp_path):
    """fsyncs recur while writing (not only at close), and never more often than every fsync_s
    (not one per record): the lower bound on the time they take holds on any machine."""
    log = FlightLog(tmp_path, fsync_s=0.25)
    t0 = time.monotonic()
    t_end = t0 + 60.0
    while log.fsyncs < 4 and time.monotonic() < t_end:
        log.write("est", t=time.monotonic())
        time.sleep(0.01)
    n, took, recs = log.fsyncs, time.monotonic() - t0, log.records
    log.close()
    assert n >= 4
    assert took >= 3 * 0.25 and recs > n       # 4 fsyncs: at least 3 intervals; fewer than records


def test_rotation_keeps_files_and_truncated_line_is_skipped(tmp_path):
    log = FlightLog(tmp_path, max_bytes=2048, keep_files=3, fsync_s=0.1)
    for i in range(300):
        log.write("est", t=float(i), x=float(i), y=0.0, z=-10.0, roll=0.0, pitch=0.0, yaw=0.0)
    log.close()
    files = log_files(tmp_path)
    assert len(files) == 3                       # older ones deleted
    ts = [r["t"] for r in read_log(tmp_path)]
    assert ts == sorted(ts) and ts[-1] == 299.0 and len(ts) < 300
    with open(files[-1], "a") as f:              # a power cut in the middle of a line
        f.write('{"k":"est","t":300.0,"x":')
    assert [r["t"] for r in read_log(tmp_path)][-1] == 299.0


def test_export_tum_and_cli(tmp_path):
    log = FlightLog(tmp_path / "log")
    log.write("start", config={})
    for i in range(10):
        log.write("est", t=100.0 + i / 30, x=float(i), y=2.0, z=-30.0, roll=0.0, pitch=0.0,
                  yaw=math.pi / 2, sent="vpe" if i % 2 else None)
    log.write("est", t=101.0, x=None, y=None, z=None, status="lost")
    log.close()
    n = export_tum(tmp_path / "log", tmp_path / "a.tum")
    assert n == 10
    rows = np.loadtxt(tmp_path / "a.tum")
    assert rows.shape == (10, 8) and rows[3, 1] == 3.0 and rows[3, 3] == -30.0
    assert rows[0, 6] == pytest.approx(math.sqrt(0.5)) and rows[0, 7] == pytest.approx(math.sqrt(0.5))
    out = subprocess.run([sys.executable, "-m", "companion.service.flightlog", str(tmp_path / "log"),
                          "--tum", str(tmp_path / "b.tum"), "--sent-only", "--summary"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "wrote 5 poses" in out.stdout and "est" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "companion.service.flightlog", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no flight log" in bad.stderr


def test_frames_beside_the_log_form_a_flight_folder(tmp_path):
    from companion.io.flight import load_flight
    from companion.core.geometry import Camera
    from companion.core.types import Attitude
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    log = FlightLog(tmp_path, frames_every=2, camera=cam)
    for i in range(6):
        log.frame(10.0 + i / 30, np.full((48, 64), i * 10, np.uint8), Attitude(0.01, 0.02, 0.3), 25.0)
    log.close()
    folder = next(tmp_path.glob("frames-*"))
    fl = load_flight(folder)
    assert len(fl) == 3
    t, img = next(fl.iter_frames())
    assert t == pytest.approx(10.0) and img.shape == (48, 64)
    ts, alt = fl.telemetry.altitude_samples()
    assert len(ts) == 3 and alt[0] == pytest.approx(25.0)


def test_last_sent_is_the_newest_record_sent_however_far_back_in_the_file(tmp_path):
    """What a restarted service continues from: the last est record that went out -- also when
    many records sent nothing after it (lost for a while before the crash), more than one read
    block back, and not an older file's (a stale reset_counter); a cut last line is skipped."""
    assert last_sent(tmp_path) is None
    log = FlightLog(tmp_path, fsync_s=0.1)
    log.write("est", t=1.0, x=1.0, y=2.0, reset=1, sent="vpe", var=[1.0, 1.0, 0.1])
    log.close()
    time.sleep(1.1)                              # the next file's name (its start second) sorts after
    log = FlightLog(tmp_path, fsync_s=0.1)
    log.write("est", t=2.0, x=5.0, y=6.0, reset=2, sent="vpe", var=[2.0, 2.0, 0.1])
    for i in range(1500):                        # ~450 kB that sent nothing: > one block
        log.write("est", t=3.0 + i, x=None, y=None, reset=2, sent=None, message="lost " * 50)
    log.close()
    assert len(log_files(tmp_path)) == 2
    with open(log_files(tmp_path)[-1], "a") as f:
        f.write('{"k":"est","sent":"vpe","reset":9,"x":')      # cut by the power loss
    for block in ((), (1000,), (7,)):
        r = last_sent(tmp_path, *block)
        assert r is not None and r["reset"] == 2 and (r["x"], r["y"]) == (5.0, 6.0), (block, r)
