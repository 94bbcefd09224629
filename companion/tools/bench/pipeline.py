"""companion bench pipeline: VO frames/s on one thread at 640x480 -- the paper mode (SURF on every
processed frame), KLT, the configured default -- with the OpenCV baseline on the same frames in the
same run; plus the robust estimators (clustered 1-point RANSAC vs cv2 RANSAC vs USAC_MAGSAC) on
the same synthetic match sets: time, inlier ratio, pose error.

Frames: a flight folder (``--flight``, e.g. a hard scripted flight) or, by default, a synthetic
planar flight (companion.core.odometry.synthetic; no files needed).
"""
from __future__ import annotations

import math
import time

import numpy as np

from companion.tools.bench import common


def add_arguments(p):
    p.add_argument("--flight", metavar="DIR", help="flight folder to take frames and telemetry from "
                   "(default: a synthetic planar flight)")
    p.add_argument("--frames", type=int, default=150, help="frames per mode (default 150)")
    p.add_argument("--modes", default="default,shi-tomasi,paper,baseline",
                   help="comma list of: default (the config's VO: KLT from adaptive-SURF keyframe "
                   "points), shi-tomasi (KLT from Shi-Tomasi keyframe corners, the default before "
                   "issue 17), surf-klt (KLT from adaptive-SURF keyframe points), klt (the KLT "
                   "tracker with the config's points), paper (SURF detected and matched on every "
                   "frame), fixed-low (paper with a fixed low threshold), baseline (ORB + OpenCV)")
    p.add_argument("--sequential", action="store_true", help="run the modes one after the other "
                   "(default: interleaved frame by frame, fair ratios on a shared machine)")
    p.add_argument("--block", type=int, default=1, metavar="N",
                   help="interleave the modes in turns of N frames each (default 1: frame by "
                   "frame). Frame by frame, every mode starts each frame with the caches the "
                   "other modes left (the paper mode streams ~10 MB per frame); a service runs "
                   "one VO, whose keyframe images stay cached between its frames: N = 10 keeps "
                   "that and still spreads a shared machine's load over all modes")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="clock of the per-stage times: wall, or this thread's CPU time (use on a "
                   "shared, loaded machine; frames/s are reported on both clocks either way)")
    p.add_argument("--estimator-trials", type=int, default=30, help="match sets per estimator")
    p.add_argument("--evaluate", metavar="DIR", help="instead: accuracy of the VO (and --odometry "
                   "overrides) and the baseline on this flight folder with ground truth, plus the "
                   "NEES of the VO's horizontal covariance")
    p.add_argument("--odometry", metavar="JSON", default="{}", help="[odometry] overrides for "
                   "--evaluate, e.g. '{\"tracker\": \"surf\"}' (the paper mode)")
    p.add_argument("--no-baseline", action="store_true", help="--evaluate: skip the baseline")
    p.add_argument("--eval-frames", type=int, default=None, help="--evaluate: only the first N frames")
    p.add_argument("--compare-modes", nargs="?", const=DEFAULT_COMPARE, default=None,
                   metavar="MODES", help="--evaluate: accuracy and ms/frame of several modes side "
                   "by side on the flight, interleaved frame by frame (comma list of "
                   f"{', '.join(COMPARE_MODES)}; default {DEFAULT_COMPARE})")


# --compare-modes: name -> ([odometry] overrides, [adaptive] overrides); "baseline" = the OpenCV one
COMPARE_MODES = {
    "keyframe": ({}, {}),                                                # the default config
    "fixed-1": ({"keyframe": {"policy": "fixed", "fixed_step": 1}}, {}),  # paper's frame-to-frame
    "fixed-5": ({"keyframe": {"policy": "fixed", "fixed_step": 5}}, {}),
    "paper": ({"tracker": "surf"}, {}),                                  # adaptive SURF every frame
    "paper-fixed-1": ({"tracker": "surf", "keyframe": {"policy": "fixed", "fixed_step": 1}}, {}),
    "fixed-low": ({"tracker": "surf"}, {"mode": "fixed", "initial": 50.0}),  # SURF, fixed low h
    "baseline": (None, None),
}
DEFAULT_COMPARE = "keyframe,fixed-1,fixed-5,paper,fixed-low,baseline"


def _frames(args, cam):
    if args.flight:
        from companion.io.flight import load_flight
        from companion.tools.replay import altitude_at
        fl = load_flight(args.flight)
        ta, rpy = fl.telemetry.attitude_samples()
        th, hh = fl.telemetry.altitude_samples()
        out = []
        from companion.core.types import Attitude
        for t, img in fl.iter_frames(0, args.frames):
            a = Attitude(*(float(np.interp(t, ta, rpy[:, k])) for k in range(3)))
            out.append((img, t, a, altitude_at(th, hh, t)))
        return out, fl.camera, str(args.flight)
    from companion.core.odometry.synthetic import PlanarWorld, make_flight, procedural_texture
    world = PlanarWorld(procedural_texture(2048, seed=1), 0.05)
    seq = make_flight("line", args.frames, cam, world, seed=3, speed=6.0, altitude=25.0,
                      att_noise_deg=0.25, att_lag_s=0.01, alt_noise=0.05, pixel_noise=2.0,
                      yaw_rate_dps=5.0)
    return [(s.frame, s.t, s.attitude, s.altitude) for s in seq], cam, "synthetic line 6 m/s at 25 m"


STAGE_CLOCK = {"clock": time.perf_counter}   # the VO stopwatch's clock (--clock)


def _make(mode, cfg, cam):
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.baseline import BaselineOdometry
    clock = STAGE_CLOCK["clock"]
    if mode == "baseline":
        return BaselineOdometry(cfg, cam, clock=clock)
    if mode == "paper":
        return VisualOdometry(cfg.replace(odometry={"tracker": "surf"}), cam, clock=clock)
    if mode == "klt":
        return VisualOdometry(cfg.replace(odometry={"tracker": "klt"}), cam, clock=clock)
    if mode in ("surf-klt", "shi-tomasi"):     # KLT from SURF keyframe points / corners
        od = {"tracker": "klt", "klt": {"points": "surf" if mode == "surf-klt" else "shi-tomasi"}}
        return VisualOdometry(cfg.replace(odometry=od), cam, clock=clock)
    if mode == "fixed-low":
        return VisualOdometry(cfg.replace(odometry={"tracker": "surf"},
                                          adaptive={"mode": "fixed", "initial": 50.0}), cam,
                              clock=clock)
    return VisualOdometry(cfg, cam, clock=clock)


def _summary(mode, ts, cpu, stat, feats, stages, n_frames) -> dict:
    """One mode's figures: frames/s (wall and thread CPU), per-frame p50/p90, and per VO stage
    (the names of the VO's Stopwatch laps) the mean ms per frame and p50/p90 over the frames
    the stage ran in (keyframe-only stages run in a few)."""
    ts = np.asarray(ts)
    per_stage = {}
    for k, v in stages.items():
        v = np.asarray(v)
        per_stage[k] = {"mean_per_frame_ms": float(v.sum()) / n_frames, "frames": int(len(v)),
                        "p50_ms": float(np.percentile(v, 50)), "p90_ms": float(np.percentile(v, 90))}
    return {"mode": mode, "median_ms": float(np.median(ts)), "mean_ms": float(ts.mean()),
            "p90_ms": float(np.percentile(ts, 90)), "fps": 1000.0 / float(ts.mean()),
            "cpu_mean_ms": float(np.mean(cpu)), "cpu_fps": 1000.0 / float(np.mean(cpu)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p90_ms": float(np.percentile(cpu, 90)),
            "tracked_pct": 100.0 * float(np.mean(stat)), "features_mean": float(np.mean(feats)),
            "stages_mean_ms": {k: d["mean_per_frame_ms"] for k, d in per_stage.items()},
            "stages": per_stage}


def _warm(modes, cfg, cam, frames):
    """numba compile / caches on a few frames with throw-away instances."""
    for m in modes:
        warm = _make(m, cfg, cam)
        for f in frames[:3]:
            warm.process(*f)


def _run_modes(modes, cfg, cam, frames, interleaved=True, block=1):
    """All modes on the same frames. Interleaved (default): in turns of ``block`` frames (1:
    frame by frame), every mode once per turn with the order rotating, so that the load of a
    shared machine weighs on all modes alike; else one mode after the other."""
    vos = {m: _make(m, cfg, cam) for m in modes}
    acc = {m: {"ts": [], "cpu": [], "stat": [], "feats": [], "stages": {}} for m in modes}

    def step(m, f):
        t0, c0 = time.perf_counter(), time.thread_time()
        e = vos[m].process(*f)
        a = acc[m]
        a["ts"].append((time.perf_counter() - t0) * 1e3)
        a["cpu"].append((time.thread_time() - c0) * 1e3)
        a["stat"].append(e.status.has_position)
        a["feats"].append(e.features)
        for key, v in e.timings.items():
            a["stages"].setdefault(key, []).append(v)

    if interleaved:
        _warm(modes, cfg, cam, frames)
        block = max(1, int(block))
        for i in range(0, len(frames), block):
            k = (i // block) % len(modes)
            for m in modes[k:] + modes[:k]:
                for f in frames[i:i + block]:
                    step(m, f)
    else:
        for m in modes:
            _warm([m], cfg, cam, frames)
            for f in frames:
                step(m, f)
    return [_summary(m, acc[m]["ts"], acc[m]["cpu"], acc[m]["stat"], acc[m]["feats"],
                     acc[m]["stages"], len(frames)) for m in modes]


def _estimators(trials):
    from companion.core.odometry.estimators import apply, estimate
    rng = np.random.default_rng(0)
    rows = []
    for outl in (0.3, 0.5, 0.7):
        acc = {m: {"ms": [], "err": [], "inl": []} for m in ("clustered", "ransac", "magsac")}
        for k in range(trials):
            a = math.radians(rng.uniform(-10, 10))
            s = rng.uniform(0.9, 1.1)
            M = np.array([[s * math.cos(a), -s * math.sin(a), rng.uniform(-80, 80)],
                          [s * math.sin(a), s * math.cos(a), rng.uniform(-80, 80)], [0, 0, 1]])
            n = 400
            src = rng.uniform([0, 0], [640, 480], (n, 2))
            dst = apply(M, src) + rng.normal(0, 0.5, (n, 2))
            bad = rng.random(n) < outl
            dst[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
            prior = np.array([[s * math.cos(a + 0.005), -s * math.sin(a + 0.005), 0],
                              [s * math.sin(a + 0.005), s * math.cos(a + 0.005), 0], [0, 0, 1]])
            corners = np.array([[0, 0], [640, 0], [0, 480], [640, 480]], float)
            for m in acc:
                t0 = time.perf_counter()
                fit = estimate(m, src, dst, 2.0, prior)
                acc[m]["ms"].append((time.perf_counter() - t0) * 1e3)
                err = float(np.abs(apply(fit.M, corners) - apply(M, corners)).max()) if fit.ok else 1e9
                acc[m]["err"].append(err)
                acc[m]["inl"].append(fit.n_inliers / n)
        for m, d in acc.items():
            rows.append({"estimator": m, "outliers": outl, "median_ms": float(np.median(d["ms"])),
                         "corner_err_px_median": float(np.median(d["err"])),
                         "corner_err_px_max": float(np.max(d["err"])),
                         "inlier_ratio": float(np.mean(d["inl"])), "true_inlier_ratio": 1 - outl,
                         "failures": int(np.sum(np.array(d["err"]) > 2.0))})
    return rows


def _gt_at(gt, t):
    """(N, 3) ground-truth NED positions linearly interpolated at times t."""
    return np.stack([np.interp(t, gt[:, 0], gt[:, k]) for k in (1, 2, 3)], 1)


def _horizontal(r, gt) -> dict:
    """Horizontal (north/east) error figures, first-pose aligned: the largest absolute error
    and the largest error of one frame's step (the 3-D ones mix the VO's z = -AGL with the
    truth's NED z over the relief)."""
    ok = np.isfinite(r.positions[:, 0]) & (r.t >= gt[0, 0]) & (r.t <= gt[-1, 0])
    if ok.sum() < 2:
        return {}
    p = r.positions[ok, :2]
    g = _gt_at(gt, r.t[ok])[:, :2]
    e = (p - p[0]) - (g - g[0])
    en = np.linalg.norm(e, axis=1)
    step = np.linalg.norm(np.diff(e, axis=0), axis=1)
    return {"max_error_xy_m": float(en.max()), "max_frame_error_xy_m": float(step.max()),
            "max_frame_error_xy_t": float(r.t[ok][1:][int(np.argmax(step))])}


def _accuracy(r, gt, ms=None) -> dict:
    """The figures of one replay against the ground truth (evaluation.evaluate + horizontal)."""
    from companion.tools.evaluation import evaluate
    m = evaluate(r.t, r.positions, r.yaws, gt, statuses=r.statuses, keyframes=r.keyframes)
    m.pop("errors", None)
    keep = {k: m[k] for k in ("frames", "frames_lost", "keyframes", "path_length_m", "ate_rmse_m",
                              "ate_pct", "final_drift_m", "final_drift_pct", "max_frame_error_m",
                              "ate_xy_rmse_m", "ate_xy_pct", "final_drift_xy_m",
                              "final_drift_xy_pct") if k in m}
    keep.update(_horizontal(r, gt))
    keep["ms_per_frame"] = float(np.mean(r.wall_ms))
    keep["median_ms"] = float(np.median(r.wall_ms))
    return keep


def compare_modes(path, modes: str = DEFAULT_COMPARE, n=None, odometry=None) -> dict:
    """Several modes (COMPARE_MODES; ``odometry`` overrides apply to all VO modes) on one flight
    folder with ground truth, interleaved frame by frame (companion.tools.replay.replay_many): drift,
    ATE, max step (horizontal), keyframes and ms/frame side by side, ratios to "keyframe"."""
    from companion.config import Config
    from companion.io.flight import load_flight, read_tum
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.baseline import BaselineOdometry
    from companion.tools.replay import replay_many
    names = [m.strip() for m in modes.split(",") if m.strip()]
    bad = [m for m in names if m not in COMPARE_MODES]
    if bad:
        raise SystemExit(f"companion bench pipeline: unknown mode(s) {bad} for --compare-modes; "
                         f"choose from {', '.join(COMPARE_MODES)}")
    common.single_thread()
    fl = load_flight(path)
    gt = read_tum(f"{path}/groundtruth.tum")
    vos = {}
    for m in names:
        od, ad = COMPARE_MODES[m]
        if od is None:
            vos[m] = BaselineOdometry(Config(), fl.camera)
        else:
            cfg = Config().replace(odometry={**(odometry or {}), **od}, **({"adaptive": ad} if ad else {}))
            vos[m] = VisualOdometry(cfg, fl.camera)
    res = replay_many(fl, vos, progress=True, stop=n)
    rows = []
    for m in names:
        row = {"mode": m, **_accuracy(res[m], gt)}
        rows.append(row)
    ref = next((r for r in rows if r["mode"] == "keyframe"), rows[0])
    for r in rows:
        r["x_ms"] = r["ms_per_frame"] / ref["ms_per_frame"]
        r["x_drift_xy"] = r["final_drift_xy_m"] / max(ref["final_drift_xy_m"], 1e-9)
        r["x_ate_xy"] = r["ate_xy_rmse_m"] / max(ref["ate_xy_rmse_m"], 1e-9)
    print(common.table(rows, ["mode", "frames", "frames_lost", "keyframes", "final_drift_xy_m",
                              "final_drift_xy_pct", "ate_xy_pct", "max_frame_error_xy_m",
                              "max_error_xy_m", "ms_per_frame", "median_ms", "x_ms",
                              "x_drift_xy", "x_ate_xy"],
                       f"modes on {path}, interleaved frame by frame, one thread (_xy = "
                       f"horizontal; x_ = ratio to {ref['mode']})"))
    doc = {"flight": str(path), "odometry_overrides": odometry or {}, "modes": rows}
    fl_low = next((r for r in rows if r["mode"] == "fixed-low"), None)
    paper = next((r for r in rows if r["mode"] == "paper"), None)
    if fl_low and paper:
        doc["fixed_low_over_adaptive_ms"] = fl_low["ms_per_frame"] / paper["ms_per_frame"]
        print(f"\nfixed low threshold / adaptive (paper mode) ms per frame: "
              f"{doc['fixed_low_over_adaptive_ms']:.2f}; ATE xy {fl_low['ate_xy_pct']:.3f} % vs "
              f"{paper['ate_xy_pct']:.3f} %")
    return doc


def evaluate_flight(path, n=None, odometry=None, baseline=True) -> dict:
    """VO (config defaults + ``odometry`` overrides) and baseline accuracy on a flight folder, via
    companion.tools.replay/companion.tools.evaluation; NEES = mean over frames of e_x^2/var_x (per axis,
    after removing the first pose), 1 for an honest covariance."""
    from companion.config import Config
    from companion.io.flight import load_flight, read_tum
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.baseline import BaselineOdometry
    from companion.tools.replay import replay
    fl = load_flight(path)
    gt = read_tum(f"{path}/groundtruth.tum")
    cfg = Config().replace(odometry=odometry) if odometry else Config()
    cands = [("vo", VisualOdometry(cfg, fl.camera))]
    if baseline:
        cands.append(("baseline", BaselineOdometry(Config(), fl.camera)))
    out = {"flight": str(path), "odometry_overrides": odometry or {}}
    for name, vo in cands:
        r = replay(fl, vo, progress=True, stop=n)
        keep = _accuracy(r, gt)
        keep.pop("median_ms", None)
        if name == "vo":
            gi = _gt_at(gt, r.t)
            ok = np.isfinite(r.positions[:, 0])
            i0 = int(np.flatnonzero(ok)[0])
            err = (r.positions[:, :2] - r.positions[i0, :2]) - (gi[:, 0:2] - gi[i0, 0:2])
            var = np.array([e.covariance[0] for e in r.estimates])
            good = ok & np.isfinite(var) & (var > 0)
            keep["nees_per_axis"] = float(np.mean((err[good] ** 2).sum(1) / var[good] / 2.0))
            keep["sigma_xy_median_m"] = float(np.median(np.sqrt(var[good])))
        out[name] = keep
    rows = [dict(mode=k, **v) for k, v in out.items() if isinstance(v, dict) and "frames" in v]
    print(common.table(rows, ["mode", "frames", "keyframes", "path_length_m", "final_drift_xy_m",
                              "final_drift_xy_pct", "ate_xy_pct", "max_frame_error_xy_m",
                              "max_error_xy_m", "final_drift_pct", "ate_pct", "max_frame_error_m",
                              "ms_per_frame", "nees_per_axis"],
                       f"accuracy on {path} (_xy = horizontal; the others 3-D, whose z mixes "
                       "the VO's -AGL with the truth's NED z over the relief)"))
    return out


def run(args) -> dict:
    import json
    from companion.config import Config
    if args.evaluate and args.compare_modes:
        return compare_modes(args.evaluate, args.compare_modes, args.eval_frames,
                             json.loads(args.odometry))
    if args.evaluate:
        return evaluate_flight(args.evaluate, args.eval_frames, json.loads(args.odometry),
                               not args.no_baseline)
    from companion.core.geometry import Camera
    common.single_thread()
    STAGE_CLOCK["clock"] = time.thread_time if args.clock == "cpu" else time.perf_counter
    cfg = Config()
    cam = Camera.from_config(cfg.camera)
    frames, cam, source = _frames(args, cam)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    rows = _run_modes(modes, cfg, cam, frames, interleaved=not args.sequential, block=args.block)
    base = next((r for r in rows if r["mode"] == "baseline"), None)
    for r in rows:
        r["x_baseline_fps"] = r["fps"] / base["fps"] if base else float("nan")
        # the same ratio on thread CPU time: on a shared machine, time the process was
        # preempted counts in the wall-clock means but not here
        r["x_baseline_cpu"] = r["cpu_fps"] / base["cpu_fps"] if base else float("nan")
    fixed = next((r for r in rows if r["mode"] == "fixed-low"), None)
    paper = next((r for r in rows if r["mode"] == "paper"), None)
    env = common.environment()
    order = ("one mode after the other" if args.sequential else "interleaved frame by frame"
             if args.block <= 1 else f"interleaved in turns of {args.block} frames")
    print(common.table(rows, ["mode", "fps", "median_ms", "p90_ms", "x_baseline_fps", "cpu_fps",
                              "cpu_median_ms", "cpu_p90_ms", "x_baseline_cpu", "tracked_pct",
                              "features_mean"],
                       f"VO pipeline, one thread, {cam.width}x{cam.height}, {len(frames)} frames of "
                       f"{source}, {order}; {common.env_line(env)}"))
    srows = [{"mode": r["mode"], "stage": k, "frames": d["frames"], "mean_ms_per_frame": d["mean_per_frame_ms"],
              "p50_ms": d["p50_ms"], "p90_ms": d["p90_ms"]}
             for r in rows for k, d in r["stages"].items() if k != "total"]
    if srows:
        print()
        print(common.table(srows, ["mode", "stage", "frames", "mean_ms_per_frame", "p50_ms", "p90_ms"],
                           f"VO stages, {args.clock} clock (the VO's own stopwatch; p50/p90 over "
                           "the frames the stage ran in)"))
    est = _estimators(args.estimator_trials)
    print()
    print(common.table(est, ["estimator", "outliers", "median_ms", "corner_err_px_median",
                             "corner_err_px_max", "inlier_ratio", "true_inlier_ratio", "failures"],
                       "robust estimators on 400 synthetic matches (0.5 px noise), same sets"))
    doc = {"bench": "pipeline", "source": source, "frames": len(frames), "stage_clock": args.clock,
           "order": order, "block": 0 if args.sequential else max(1, args.block),
           "modes": rows,
           "estimators": est, "environment": env}
    if fixed and paper:
        doc["fixed_low_over_adaptive_ms"] = fixed["mean_ms"] / paper["mean_ms"]
        print(f"\nfixed low threshold / adaptive (paper mode) ms per frame: {doc['fixed_low_over_adaptive_ms']:.2f}")
    return doc
