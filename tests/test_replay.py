"""Replay shell and evaluation.

The evaluation is checked against plain numpy on synthetic trajectories with known errors; the
replay shell against a recording test double (in this file only: it returns the ground truth and
records what the VO was handed). The end-to-end test renders a tiny flight and runs the real VO.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.tools.evaluation import ate_numpy, evaluate
from companion.io.flight import FlightWriter, load_flight, quat_xyzw_from_euler
from companion.core.geometry import Camera
from companion.tools.replay import replay, replay_many
from companion.core.types import Estimate, Status


def _gt_loop(n=600, radius=40.0, seconds=60.0):
    t = np.linspace(0, seconds, n)
    a = 2 * np.pi * t / seconds
    P = np.stack([radius * np.sin(a), radius * (1 - np.cos(a)) + 3 * t, -20 - 0.1 * t], axis=1)
    yaw = a
    gt = np.zeros((n, 8))
    gt[:, 0] = t
    gt[:, 1:4] = P
    gt[:, 4:] = quat_xyzw_from_euler(0.05 * np.sin(a), -0.03 * np.ones(n), yaw)
    return gt, yaw


def test_ate_matches_numpy_and_known_errors():
    gt, yaw = _gt_loop()
    t, P = gt[:, 0], gt[:, 1:4]
    rng = np.random.default_rng(0)
    drift = np.stack([0.02 * t, -0.01 * t, 0.0 * t], axis=1)
    est = P + np.array([100.0, -50.0, 3.0]) + drift + rng.normal(0, 0.05, P.shape)
    m = evaluate(t, est, yaw, gt)
    ref = ate_numpy(est, P)
    assert m["ate_rmse_m"] == pytest.approx(ref["rmse"], rel=1e-9)
    assert m["ate_max_m"] == pytest.approx(ref["max"], rel=1e-9)
    assert m["final_drift_m"] == pytest.approx(ref["final"], rel=1e-9)
    L = float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())
    assert m["path_length_m"] == pytest.approx(L, rel=1e-9)
    assert m["final_drift_pct"] == pytest.approx(100 * ref["final"] / L, rel=1e-9)
    # the drift is known: |(0.02, -0.01)| * 60 s = 1.342 m at the end (plus noise)
    assert abs(m["final_drift_m"] - math.hypot(1.2, 0.6)) < 0.2
    # a constant offset alone is no error at all
    m0 = evaluate(t, P + np.array([5.0, 6.0, 7.0]), yaw, gt)
    assert m0["ate_rmse_m"] < 1e-9 and m0["final_drift_m"] < 1e-9


def test_rpe_scale_error_and_single_frame_glitch():
    gt, yaw = _gt_loop(n=1200)
    t, P = gt[:, 0], gt[:, 1:4]
    est = P[0] + 1.01 * (P - P[0])                 # 1 % scale error
    m = evaluate(t, est, yaw, gt)
    assert m["rpe10_rmse_m"] == pytest.approx(0.10, rel=0.08)
    assert m["rpe10_pct"] == pytest.approx(1.0, rel=0.08)
    assert m["max_frame_error_m"] < 0.01
    glitch = P.copy()
    glitch[500] += [0.0, 0.0, 5.0]                 # one frame 5 m off (rangefinder glitch)
    mg = evaluate(t, glitch, yaw, gt)
    assert mg["max_frame_error_m"] == pytest.approx(5.0, rel=1e-6)
    assert mg["max_frame_error_t"] == pytest.approx(t[500]) or mg["max_frame_error_t"] == pytest.approx(t[501])


def test_se3_first_pose_alignment_removes_a_rigid_motion():
    gt, yaw = _gt_loop()
    t, P = gt[:, 0], gt[:, 1:4]
    c, s = math.cos(0.3), math.sin(0.3)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    est = P @ Rz.T + [10, 20, 0]
    m = evaluate(t, est, yaw + 0.3, gt)
    assert m["ate_se3_rmse_m"] < 1e-6                 # evo's align_origin undoes it exactly
    assert m["ate_rmse_m"] > 5.0                      # translation-only does not


def test_lost_frames_are_counted_not_evaluated():
    gt, yaw = _gt_loop()
    t, P = gt[:, 0], gt[:, 1:4]
    est = P.copy()
    est[100:110] = np.nan
    st = [Status.OK] * len(t)
    st[0] = Status.INIT
    for i in range(100, 110):
        st[i] = Status.LOST
    kf = np.zeros(len(t), bool)
    kf[::50] = True
    m = evaluate(t, est, yaw, gt, statuses=st, keyframes=kf)
    assert m["frames_lost"] == 10 and m["frames_not_evaluated"] == 10
    assert m["keyframes"] == 12 and m["ate_rmse_m"] < 1e-9
    assert m["status_counts"] == {"init": 1, "ok": len(t) - 11, "lost": 10}


# ------------------------------------------------------------------------------------------------
class RecordingTruthVO:
    """Test double (tests only): returns the ground-truth position and records its inputs."""

    def __init__(self, gt):
        self.gt = gt
        self.calls = []

    def process(self, frame, t, attitude, altitude):
        self.calls.append((frame.copy(), t, attitude, altitude))
        p = np.array([np.interp(t, self.gt[:, 0], self.gt[:, k]) for k in (1, 2, 3)])
        st = Status.INIT if len(self.calls) == 1 else Status.OK
        if attitude is None:
            st = Status.NO_ATTITUDE
        return Estimate(t=t, position=p, yaw=attitude.yaw if attitude else 0.0,
                        covariance=np.full(21, np.nan), status=st, keyframe=len(self.calls) % 5 == 1,
                        features=700 + len(self.calls), threshold=400.0, inliers=100,
                        timings={"detect": 1.0})


def _flight(tmp_path, n=20):
    cam = Camera(32, 24, 30.0, 30.0, 15.5, 11.5)
    rng = np.random.default_rng(2)
    gt, yaw = _gt_loop(n=200, seconds=2.0)
    with FlightWriter(tmp_path, cam) as w:
        for i in range(n):
            w.add_frame(0.05 * i + 0.013, rng.integers(0, 255, (24, 32), dtype=np.uint8))
        rows = []
        for k in range(0, 11):                       # attitude every 0.1 s: roll 0, then a step
            tk = 0.1 * k
            rows.append((tk, dict(roll=0.0 if tk <= 0.5 + 1e-9 else 1.0, pitch=0.01 * k, yaw=0.3)))
        for k in range(0, 21):                       # altitude at 20 Hz, one glitch
            tk = 0.05 * k
            rows.append((tk + 0.001, dict(altitude=20.0 + tk if k != 7 else 2.0)))
        for tk, kw in sorted(rows, key=lambda r: r[0]):
            w.add_telemetry(tk, **kw)
        for row in gt:
            w.add_groundtruth(row[0], row[1:4], row[4:])
    return load_flight(tmp_path)


def test_replay_feeds_interpolated_telemetry_without_future_samples(tmp_path):
    f = _flight(tmp_path)
    frames = dict((round(t, 3), img) for t, img in f.iter_frames())
    vo = RecordingTruthVO(f.groundtruth)
    res = replay(f, vo, progress=False, attitude_lookahead_s=0.05)
    assert len(res) == len(f) == len(vo.calls)
    by_t = {round(c[1], 3): c for c in vo.calls}
    np.testing.assert_array_equal(by_t[0.013][0], frames[0.013])
    # the first frame only has the sample at t = 0 (held); then pitch = 0.1 t, interpolated or
    # extrapolated at the constant rate
    assert vo.calls[0][2].pitch == 0.0
    for frame, t, att, alt in vo.calls[1:10]:
        assert att.pitch == pytest.approx(0.1 * t, abs=1e-6), t
    # at t = 0.513 the roll step (stamped 0.6) is 0.087 s ahead: beyond the 0.05 s lookahead,
    # so the VO must not see it; at t = 0.563 it is 0.037 s ahead and interpolated
    assert by_t[0.513][2].roll == pytest.approx(0.0, abs=1e-9)
    assert by_t[0.563][2].roll == pytest.approx(0.63, abs=1e-3)
    # altitude: raw linear interpolation, glitch included
    assert by_t[0.113][3] == pytest.approx(20.112, abs=1e-6)
    assert by_t[0.363][3] < 15.0                      # next to the 2.0 m glitch at 0.351
    assert res.keyframes.sum() == 4 and res.features[0] == 701
    assert res.timings["detect"]["mean_ms"] == 1.0 and res.timings["process"]["mean_ms"] > 0
    # no lookahead: the frame at 0.963 is past the last sample (1.0 is after it) and gets extrapolated
    vo0 = RecordingTruthVO(f.groundtruth)
    replay(f, vo0, progress=False, attitude_lookahead_s=0.0)
    c0 = {round(c[1], 3): c for c in vo0.calls}
    assert c0[0.563][2].roll == pytest.approx(0.0, abs=1e-9)


def test_replay_many_feeds_every_vo_the_same_inputs_as_replay(tmp_path):
    f = _flight(tmp_path)
    ref = RecordingTruthVO(f.groundtruth)
    replay(f, ref, progress=False)
    vos = {"a": RecordingTruthVO(f.groundtruth), "b": RecordingTruthVO(f.groundtruth)}
    res = replay_many(f, vos, progress=False)
    assert set(res) == {"a", "b"}
    for name, vo in vos.items():
        assert len(vo.calls) == len(ref.calls) == len(res[name])
        for (fa, ta, aa, ha), (fb, tb, ab, hb) in zip(vo.calls, ref.calls):
            np.testing.assert_array_equal(fa, fb)
            assert ta == tb and ha == hb and (aa is None) == (ab is None)
            if aa is not None:
                assert (aa.roll, aa.pitch, aa.yaw) == (ab.roll, ab.pitch, ab.yaw)
        assert res[name].keyframes.sum() == 4 and np.all(res[name].wall_ms > 0)


def test_replay_command_writes_outputs(tmp_path, monkeypatch, capsys):
    """The command's output stage (estimate.tum, metrics.json, trajectory.png) on a truth VO."""
    from companion.tools import replay as cmd
    f = _flight(tmp_path / "flight")
    vo = RecordingTruthVO(f.groundtruth)
    res, m = cmd.replay_and_evaluate(f, vo, "truth", progress=False)
    out = tmp_path / "out"
    doc = cmd.write_outputs(out, f, [("truth", res, m)], title="test")
    assert (out / "trajectory.png").stat().st_size > 10_000
    est = np.loadtxt(out / "estimate.tum")
    assert est.shape == (len(f), 8)
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == doc
    assert on_disk["ate_rmse_m"] < 1e-6 and on_disk["frames"] == len(f)
    assert on_disk["keyframes"] == 4


# ------------------------------------------------------------------------------------------------
def test_end_to_end_rendered_flight_real_vo(tmp_path, capsys):
    """Render a tiny hard flight (fig3: 15 m, tilting, 8 s at 10 fps, 240x180), replay it with
    the real VO through the CLI, and check the outputs and the accuracy."""
    from companion.cli import main
    from sim.flights import generate_flight
    cam = Camera(240, 180, 187.5, 187.5, 119.5, 89.5)
    flight = generate_flight("fig3", tmp_path / "fig3", seed=0, preset="hard", fps=10, duration=8.0,
                             camera=cam, progress=False)
    capsys.readouterr()
    assert main(["replay", str(flight), "--json", "--out", str(tmp_path / "vo")]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m == json.loads((tmp_path / "vo" / "metrics.json").read_text())
    assert m["frames"] == 81 and m["frames_lost"] <= 4
    assert m["path_length_m"] > 10
    assert m["ate_rmse_m"] < 0.5 and m["final_drift_m"] < 0.6 and m["max_frame_error_m"] < 0.5
    assert 1 <= m["keyframes"] < 40
    # the default's N is an adaptive SURF count: its band goes with it (shaded in the plot)
    assert m["threshold_kind"] == "Hessian threshold" and m["adaptive_band"] == [700, 1300]
    est = np.loadtxt(tmp_path / "vo" / "estimate.tum")
    assert len(est) == m["frames"] - m["frames_lost"]
    assert (tmp_path / "vo" / "trajectory.png").stat().st_size > 20_000
    # the baseline runs over the same flight
    assert main(["replay", str(flight), "--baseline", "--json", "--no-plot"]) == 0
    mb = json.loads(capsys.readouterr().out)
    assert "adaptive_band" not in mb
    assert mb["vo"] == "baseline" and mb["frames"] == 81 and math.isfinite(mb["ate_rmse_m"])
    assert (flight / "replay-baseline" / "estimate.tum").is_file()


def test_scripted_demo_small(tmp_path, capsys):
    """companion demo (scripted) end to end, small: both VOs, the table, the outputs, the cache."""
    from companion.cli import main
    args = ["demo", "--scripted", "--route", "fig3", "--seconds", "4", "--fps", "10", "--width", "240", "--height",
            "180", "--out", str(tmp_path / "demo"), "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    lines = [l for l in out.splitlines() if l.startswith(("vo ", "baseline "))]
    assert len(lines) == 2, out
    doc = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert set(doc) == {"vo", "baseline"}
    assert doc["vo"]["frames"] == 41 and doc["vo"]["ate_rmse_m"] < 0.5
    for name in ("trajectory.png", "estimate-vo.tum", "estimate-baseline.tum"):
        assert (tmp_path / "demo" / name).is_file()
    assert main(args + ["--no-baseline"]) == 0                 # the flight is reused
    out = capsys.readouterr().out
    assert "using the flight rendered before" in out
    single = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert single["vo"] == "vo" and single["frames"] == 41            # one run: a flat document


# ---- issue 11: what the replay command says about unusable inputs ----------------------------
def _flight_with(tmp_path, altitude, n=12, nan_attitude_every=0):
    """A tiny flight whose telemetry rows carry ``altitude`` (a number or a cell text)."""
    cam = Camera(32, 24, 30.0, 30.0, 15.5, 11.5)
    rng = np.random.default_rng(4)
    with FlightWriter(tmp_path, cam) as w:
        for i in range(n):
            w.add_frame(0.1 * i + 0.01, rng.integers(0, 255, (24, 32), dtype=np.uint8))
        for k in range(n + 1):
            w.add_telemetry(0.1 * k, roll=0.0, pitch=0.0, yaw=0.3, altitude=20.0)
    lines = (tmp_path / "telemetry.csv").read_text().splitlines()
    rows = [lines[0]]
    for k, ln in enumerate(lines[1:]):
        cells = ln.split(",")
        cells[4] = str(altitude)
        if nan_attitude_every and k % nan_attitude_every == 0:
            cells[1:4] = ["nan", "nan", "nan"]
        rows.append(",".join(cells))
    (tmp_path / "telemetry.csv").write_text("\n".join(rows) + "\n")
    return tmp_path


@pytest.mark.parametrize("altitude", [-5.0, "nan"])
def test_replay_without_usable_altitude_says_why_and_fails(tmp_path, altitude, capsys):
    from companion.cli import main
    flight = _flight_with(tmp_path / "f", altitude)
    assert main(["replay", str(flight), "--no-plot", "--no-progress"]) == 1
    cap = capsys.readouterr()
    assert "bad_altitude 12" in cap.out                       # the summary names the statuses
    assert "no frame got a position" in cap.err and "altitude" in cap.err
    assert json.loads((flight / "replay" / "metrics.json").read_text())["status_counts"] == {"bad_altitude": 12}


@pytest.mark.parametrize("n", [-3, 0])
def test_replay_frames_must_be_at_least_one(tmp_path, n, capsys):
    from companion.cli import main
    flight = _flight_with(tmp_path / "f", 20.0)
    assert main(["replay", str(flight), f"--frames={n}", "--no-progress"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert not (flight / "replay").exists()                   # nothing overwritten


def test_telemetry_nan_cells_are_counted_and_said_inf_is_refused(tmp_path, capsys):
    from companion.cli import main
    from companion.io.flight import FlightFormatError
    flight = _flight_with(tmp_path / "f", "nan", nan_attitude_every=2)
    tel = load_flight(flight).telemetry
    assert tel.nan_cells == 13 + 7 * 3                         # every altitude, every 2nd attitude
    main(["replay", str(flight), "--no-plot", "--no-progress"])
    assert "34 cells written as NaN, read as no sample" in capsys.readouterr().out
    for bad in ("inf", "-inf"):
        f2 = _flight_with(tmp_path / f"g{bad}", bad)
        with pytest.raises(FlightFormatError, match=r"telemetry.csv:2: altitude = '-?inf': expected a finite"):
            load_flight(f2)


def test_the_threshold_is_named_for_what_it_is():
    """Issue 11.11: the plot's right axis said "Hessian threshold" with the KLT tracker, whose
    threshold is the Shi-Tomasi quality level."""
    from companion.config import Config
    from companion.core.odometry import make_estimator
    from companion.tools.replay import threshold_kind
    want = {("klt", "shi-tomasi", "surf"): "Shi-Tomasi quality level",
            ("klt", "surf", "surf"): "Hessian threshold",
            ("surf", "shi-tomasi", "surf"): "Hessian threshold",
            ("surf", "shi-tomasi", "orb"): "ORB detector threshold"}
    for (tracker, points, det), kind in want.items():
        cfg = Config().replace(odometry={"tracker": tracker, "klt": {"points": points}, "detector": det})
        assert threshold_kind(make_estimator("companion", cfg)) == kind, (tracker, points, det)


def test_replay_summary_leads_with_the_horizontal_error():
    """Issue 11.12: the headline "final drift" was 3-D (relief included: 1.57 m against 0.17 m
    horizontal, which was not printed)."""
    from companion.commands.replay import format_metrics
    m = dict(vo="vo", frames=100, path_length_m=1700.0, duration_s=170.0, ate_rmse_m=0.9, ate_pct=0.05,
             ate_xy_rmse_m=0.28, ate_xy_pct=0.016, final_drift_m=1.57, final_drift_pct=0.09,
             final_drift_xy_m=0.17, final_drift_xy_pct=0.01, z_rmse_m=0.85, max_frame_error_m=0.2,
             max_frame_error_t=3.0, keyframes=10, frames_lost=0, ms_per_frame=20.0)
    text = format_metrics(m)
    drift = next(ln for ln in text.splitlines() if "final drift" in ln)
    assert drift.index("horizontal 0.170 m") < drift.index("3-D 1.570 m")
    assert "z RMSE 0.850 m" in text and "ATE RMSE      horizontal 0.280 m" in text
