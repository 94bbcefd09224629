"""`companion demo`'s command line (issue 11): an option of one mode never switches modes,
conflicting options are an error; a demo that fails leaves the previous out/ as it was."""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _parse(argv):
    from sim import cmd_demo
    p = argparse.ArgumentParser(prog="companion demo")
    cmd_demo.add_arguments(p)
    return p.parse_args(argv)


@pytest.mark.parametrize("argv,mode", [
    ([], "closed"),
    (["--airframe", "c172x", "--no-progress"], "closed"),      # flew the scripted square before
    (["--no-progress"], "closed"),
    (["--scripted", "--no-progress", "--route", "fig5", "--seconds", "5"], "scripted"),
    (["--route", "fig5"], "--route"),                        # a scripted option alone: error
    (["--preset", "clean"], "--preset"),
    (["--scripted", "--airframe", "c172x"], "--airframe"),   # a closed-loop option: error
    (["--scripted", "--realtime"], "--realtime"),
])
def test_an_option_of_one_mode_never_switches_modes(argv, mode, monkeypatch, capsys):
    import sim.demo
    import sim.scripted_demo
    from sim import cmd_demo
    ran = []
    monkeypatch.setattr(sim.demo, "run_demo", lambda a: ran.append(("closed", a)) or 0)
    monkeypatch.setattr(sim.scripted_demo, "run_scripted_demo", lambda a: ran.append(("scripted", a)) or 0)
    rc = cmd_demo.run(_parse(argv))
    if mode.startswith("--"):         # an error naming the option
        assert rc == 2 and not ran
        err = capsys.readouterr().err
        assert "--scripted" in err and mode in err
    else:
        assert rc == 0 and [r[0] for r in ran] == [mode]
        a = ran[0][1]
        assert a.no_progress == ("--no-progress" in argv)
        if mode == "scripted":        # the scripted defaults filled in, the given ones kept
            assert (a.route, a.seconds, a.width, a.out) == ("fig5", 5.0, 480, "out/demo")


def test_a_failed_demo_leaves_the_previous_out_as_it_was(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text(json.dumps({"mission": "square", "mission_complete": True}))
    (out / "track.png").write_bytes(b"png")
    p = subprocess.run([sys.executable, "-m", "companion.cli", "demo", "--map", str(tmp_path / "no.png"),
                        "--out", str(out), "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300, env=dict(os.environ, MPLBACKEND="Agg"))
    assert p.returncode != 0
    assert json.loads((out / "metrics.json").read_text())["mission"] == "square"
    assert (out / "track.png").read_bytes() == b"png"
    failed = tmp_path / "out.failed"
    assert "does not exist" in (failed / "sim.log").read_text() and "out.failed" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out", "out.failed"]     # nothing left over


def _flightlog(tmp_path, odometry, n=(650, 900, 1000, 1400)):
    d = tmp_path / "flightlog"
    d.mkdir(parents=True)
    recs = [{"k": "start", "config": {"odometry": odometry, "adaptive": {"range_min": 700, "range_max": 1300,
                                                                      "mode": "in-frame"}}}]
    recs += [{"k": "est", "keyframe": True, "features": f} for f in n]
    (d / "flight-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return d


def test_demo_table_prints_what_a_reader_can_interpret(tmp_path):
    """Issue 11.12: the SURF band share only for SURF keypoints (with the KLT default it read
    0 % every time); the open loop's estimator row says why it is larger (GPS-aided EKF)."""
    from sim.report import format_table, keyframe_points
    klt = keyframe_points(_flightlog(tmp_path / "a", {"tracker": "klt", "klt": {"points": "shi-tomasi",
                                                                              "max_points": 400}}))
    surf = keyframe_points(_flightlog(tmp_path / "b", {"tracker": "surf", "detector": "surf"}))
    rows = {}
    for name, kp, nav in (("klt", klt, "ekf"), ("surf", surf, "ekf"), ("open", klt, "truth")):
        t = format_table({"nav": nav, "vo": {"keyframe_points": kp}, "estimator_error_m": {"mean": 0.5}})
        rows[name] = {ln.split("  ")[0]: ln for ln in t.splitlines()}
    k = rows["klt"]["keyframe points N"]
    assert "median 950 (650-1400) on 4 keyframes" in k and "%" not in k and "no adaptive SURF band" in k
    s = rows["surf"]["keyframe points N"]
    assert "50.0 % in the adaptive band [700, 1300]" in s and "SURF keypoints" in s
    assert "GPS-aided" in rows["open"]["estimator error vs truth, m"]
    assert "GPS" not in rows["klt"]["estimator error vs truth, m"]


def test_demo_table_gives_the_default_keyframes_band_and_threshold(tmp_path):
    """Issue 17: the default VO (KLT from adaptive-SURF keyframe points) has the SURF band and
    the eq. 2 threshold over its keyframes in the table."""
    from sim.report import format_table, keyframe_points
    d = _flightlog(tmp_path, {"tracker": "klt", "klt": {"points": "surf"}, "detector": "surf"})
    f = d / "flight-1.jsonl"
    recs = [json.loads(ln) for ln in f.read_text().splitlines()]
    for r, h in zip(recs[1:], (900.0, 1200.0, 1000.0, 1500.0)):
        r["threshold"] = h
    f.write_text("".join(json.dumps(r) + "\n" for r in recs))
    kp = keyframe_points(d)
    assert kp["surf"] and kp["threshold"] == {"median": 1100.0, "min": 900.0, "max": 1500.0}
    row = [ln for ln in format_table({"nav": "ekf", "vo": {"keyframe_points": kp}}).splitlines()
           if ln.startswith("keyframe points N")][0]
    assert "50.0 % in the adaptive band [700, 1300]" in row
    assert "Hessian threshold median 1100.0 (900.0-1500.0)" in row
