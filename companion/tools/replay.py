"""Run a visual odometry over a recorded or rendered flight (shell code: files, wall clock).

:func:`replay` feeds each frame of a :class:`companion.io.flight.Flight` to ``vo.process(frame, t,
attitude, altitude)`` exactly as the on-board service would, and collects the estimates.

What the VO gets at a frame captured at time t (seconds, the flight's clock):

* **attitude**: from a :class:`companion.core.attitude.AttitudeBuffer` holding the telemetry attitude
  samples stamped up to ``t + attitude_lookahead_s`` (default 0.05 s) and nothing later --
  what a real-time system has when it processes the frame after waiting for the next ATTITUDE
  message (20 ms at 50 Hz) plus transport. The buffer interpolates (slerp) between the samples
  around t. Samples are used as stamped: any latency in the telemetry (the hard preset's 10 ms)
  is the VO's problem, as on a real vehicle. If no sample is close enough the VO receives
  ``attitude=None`` and must say so in its status (NO_ATTITUDE).
* **altitude**: the raw altitude samples (rangefinder or relative altitude) linearly
  interpolated to t, glitches included (the VO must reject them); NaN when t is outside the
  altitude samples' span by more than ``altitude_tolerance_s``. Interpolation uses the one
  sample after t too (at most one rangefinder period, 50 ms at 20 Hz, in the future), which is
  the same wait as for the attitude.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.core.attitude import AttitudeBuffer, AttitudeUnavailable
from companion.core.types import Estimate

__all__ = ["ReplayResult", "replay", "replay_many", "inputs", "altitude_at", "result_quaternions",
           "replay_and_evaluate", "write_outputs", "json_safe"]


@dataclass
class ReplayResult:
    """Per-frame results of a replay (N frames).

    estimates: the N Estimate objects. t (N,) s; positions (N, 3) NED m (NaN where the status has
    no position); yaws (N,) rad; statuses: list of Status; features, thresholds, inliers (N,);
    keyframes (N,) bool; altitudes (N,) the altitude handed to the VO; wall_ms (N,) wall time of
    each ``process`` call; timings: summary {stage: {"mean_ms", "median_ms", "p90_ms"}} of the
    Estimate.timings plus "process" (wall) and "fps" (frames per second of process time).
    """
    estimates: list
    t: np.ndarray
    positions: np.ndarray
    yaws: np.ndarray
    statuses: list
    features: np.ndarray
    thresholds: np.ndarray
    keyframes: np.ndarray
    inliers: np.ndarray
    altitudes: np.ndarray
    wall_ms: np.ndarray
    timings: dict = field(default_factory=dict)
    vo_name: str = ""
    # with a map (replay(..., map_aid=...)): the VO's own positions (N, 3) before the fusion,
    # every fix attempt (companion.core.map.Fix) and its wall time (ms), the fusion's counters
    vo_positions: np.ndarray | None = None
    fixes: list = field(default_factory=list)
    fix_ms: list = field(default_factory=list)
    fix_stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: frames whose status carries a position."""
        return np.array([s.has_position for s in self.statuses], bool) & np.isfinite(self.positions).all(axis=1)

    def status_counts(self) -> dict:
        out: dict = {}
        for s in self.statuses:
            out[s.value] = out.get(s.value, 0) + 1
        return out


def altitude_at(t_samples: np.ndarray, alt_samples: np.ndarray, t: float, tolerance_s: float = 0.2) -> float:
    """Raw altitude linearly interpolated at t (NaN outside the samples' span + tolerance)."""
    if len(t_samples) == 0 or not (t_samples[0] - tolerance_s <= t <= t_samples[-1] + tolerance_s):
        return math.nan
    return float(np.interp(t, t_samples, alt_samples))


def _summary(values) -> dict:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return {"mean_ms": math.nan, "median_ms": math.nan, "p90_ms": math.nan}
    return {"mean_ms": float(a.mean()), "median_ms": float(np.median(a)),
            "p90_ms": float(np.percentile(a, 90))}


def replay(flight, vo, progress: bool = True, attitude_lookahead_s: float = 0.05,
           altitude_tolerance_s: float = 0.2, attitude_buffer: AttitudeBuffer | None = None,
           start: int = 0, stop: int | None = None, desc: str | None = None,
           map_aid=None) -> ReplayResult:
    """Run ``vo`` over ``flight`` (frames[start:stop]) and collect the results.

    vo: anything with ``process(frame, t, attitude, altitude) -> Estimate`` (e.g.
    companion.core.odometry.VisualOdometry(config) or the OpenCV baseline). progress: tqdm bar on
    stderr. attitude_lookahead_s: telemetry stamped up to t + this is available at frame t (see
    the module docstring). attitude_buffer: the buffer to fill (default AttitudeBuffer with a
    capacity of 512 and the default 0.1 s tolerance). map_aid: a
    :class:`companion.core.map.MapAid`: fixes are tried when due, synchronously after the
    frame's ``process`` (their time is not in wall_ms but in ``fix_ms``), and the estimates are
    the fused ones (the VO's own in ``vo_positions``).
    """
    n = _n_frames(flight, start, stop)
    bar = _bar(progress, n, desc or f"replay {flight.root.name}")
    estimates: list[Estimate] = []
    alts, wall, vo_pos, fix_ms = [], [], [], []
    try:
        for t, img, att, alt in inputs(flight, attitude_lookahead_s, altitude_tolerance_s,
                                       attitude_buffer, start, stop):
            t0 = time.perf_counter()
            est = vo.process(img, t, att, alt)
            wall.append((time.perf_counter() - t0) * 1e3)
            if map_aid is not None:
                vo_pos.append(np.asarray(est.position, float).reshape(3) if est.status.has_position
                              else np.full(3, np.nan))
                job = map_aid.request(img, est, att)
                if job is not None:
                    t1 = time.perf_counter()
                    fx = map_aid.compute(job)
                    fix_ms.append((time.perf_counter() - t1) * 1e3)
                    map_aid.add(fx)
                est = map_aid.apply(est)
            estimates.append(est)
            alts.append(alt)
            if bar is not None:
                bar.update(1)
                if len(estimates) % 15 == 0:
                    fixes = "" if map_aid is None else \
                        f" fixes {map_aid.stats.counts.get('accepted', 0)}/{map_aid.stats.tried}"
                    bar.set_postfix_str(f"{est.status.value} N={est.features} inl={est.inliers}"
                                        + fixes, refresh=False)
    finally:
        if bar is not None:
            bar.close()
    res = _collect(estimates, alts, wall, type(vo).__name__)
    if map_aid is not None:
        res.vo_positions = np.asarray(vo_pos, float).reshape(-1, 3)
        res.fixes, res.fix_ms = list(map_aid.fixes), fix_ms
        res.fix_stats = map_aid.stats.to_dict()
        res.timings["fix"] = _summary(fix_ms)
    return res


def _n_frames(flight, start, stop) -> int:
    n_total = len(flight) if stop is None else min(stop, len(flight))
    return max(0, n_total - start)


def _bar(progress, n, desc):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=n, unit="frame", desc=desc, leave=False, dynamic_ncols=True)


def inputs(flight, attitude_lookahead_s: float = 0.05, altitude_tolerance_s: float = 0.2,
           attitude_buffer: AttitudeBuffer | None = None, start: int = 0, stop: int | None = None):
    """Yield ``(t, frame, attitude or None, altitude)`` per frame of ``flight`` (frames[start:stop])
    exactly as :func:`replay` hands them to ``vo.process`` (see the module docstring)."""
    if not attitude_lookahead_s >= 0:
        raise ValueError(f"attitude_lookahead_s = {attitude_lookahead_s!r} must be >= 0 s")
    tel = flight.telemetry
    ta, rpy = tel.attitude_samples()
    th, hh = tel.altitude_samples()
    buf = attitude_buffer if attitude_buffer is not None else AttitudeBuffer()
    k = 0                       # next attitude sample to push
    last_pushed = -math.inf
    for t, img in flight.iter_frames(start, stop):
        while k < len(ta) and ta[k] <= t + attitude_lookahead_s:
            if ta[k] > last_pushed:          # the buffer rejects repeated stamps
                buf.push(ta[k], *rpy[k])
                last_pushed = ta[k]
            k += 1
        try:
            att = buf.at(t)
        except AttitudeUnavailable:
            att = None
        yield t, img, att, altitude_at(th, hh, t, altitude_tolerance_s)


def replay_many(flight, vos: dict, progress: bool = True, attitude_lookahead_s: float = 0.05,
                altitude_tolerance_s: float = 0.2, start: int = 0, stop: int | None = None,
                desc: str | None = None) -> dict:
    """Run several VOs ``{name: vo}`` over the same flight, **interleaved frame by frame** (each
    frame goes to every VO once, the order rotating), so that the load of a shared machine
    weighs on all of them alike and their ms/frame compare. Same inputs as :func:`replay`.
    Returns ``{name: ReplayResult}``."""
    names = list(vos)
    n = _n_frames(flight, start, stop)
    bar = _bar(progress, n, desc or f"replay {flight.root.name} x{len(names)}")
    acc = {m: ([], [], []) for m in names}
    try:
        for i, (t, img, att, alt) in enumerate(inputs(flight, attitude_lookahead_s,
                                                      altitude_tolerance_s, None, start, stop)):
            k = i % len(names)
            for m in names[k:] + names[:k]:
                t0 = time.perf_counter()
                est = vos[m].process(img, t, att, alt)
                w = (time.perf_counter() - t0) * 1e3
                acc[m][0].append(est)
                acc[m][1].append(alt)
                acc[m][2].append(w)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return {m: _collect(e, a, w, type(vos[m]).__name__) for m, (e, a, w) in acc.items()}


def _collect(estimates, alts, wall, name) -> ReplayResult:
    N = len(estimates)
    pos = np.full((N, 3), np.nan)
    yaws = np.full(N, np.nan)
    for i, e in enumerate(estimates):
        if e.status.has_position:
            pos[i] = np.asarray(e.position, float).reshape(3)
            yaws[i] = e.yaw
    stages: dict = {}
    for e in estimates:
        for k, v in (e.timings or {}).items():
            stages.setdefault(k, []).append(v)
    timings = {k: _summary(v) for k, v in stages.items()}
    timings["process"] = _summary(wall)
    total_s = float(np.sum(wall)) / 1e3 if wall else 0.0
    timings["fps"] = N / total_s if total_s > 0 else math.nan
    return ReplayResult(
        estimates=estimates,
        t=np.array([e.t for e in estimates], float),
        positions=pos, yaws=yaws,
        statuses=[e.status for e in estimates],
        features=np.array([e.features for e in estimates], int),
        thresholds=np.array([e.threshold for e in estimates], float),
        keyframes=np.array([bool(e.keyframe) for e in estimates], bool),
        inliers=np.array([e.inliers for e in estimates], int),
        altitudes=np.asarray(alts, float), wall_ms=np.asarray(wall, float),
        timings=timings, vo_name=name)


def result_quaternions(result: ReplayResult, flight) -> np.ndarray:
    """(N, 4) qx qy qz qw for estimate.tum: the estimate's yaw with the telemetry roll/pitch
    (interpolated at the frame times; identity roll/pitch where unavailable)."""
    from companion.io.flight import quat_xyzw_from_euler
    ta, rpy = flight.telemetry.attitude_samples()
    if len(ta):
        roll = np.interp(result.t, ta, rpy[:, 0])
        pitch = np.interp(result.t, ta, rpy[:, 1])
    else:
        roll = pitch = np.zeros(len(result))
    yaw = np.where(np.isfinite(result.yaws), result.yaws, 0.0)
    return quat_xyzw_from_euler(roll, pitch, yaw)


def json_safe(v):
    """Plain JSON types (NaN/inf -> None, numpy -> Python)."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_safe(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def threshold_kind(vo) -> str:
    """What the per-frame ``threshold`` of this VO's estimates is (for plot labels)."""
    cfg = getattr(vo, "config", None)
    od = getattr(cfg, "odometry", None)
    if od is None or type(vo).__name__ == "BaselineOdometry":    # ORB, no threshold reported
        return "detector threshold"
    if od.tracker == "klt" and od.klt.points == "shi-tomasi":
        return "Shi-Tomasi quality level"
    return "Hessian threshold" if od.detector == "surf" else f"{od.detector.upper()} detector threshold"


def replay_and_evaluate(flight, vo, label: str, progress: bool = True, lookahead: float = 0.05,
                        stop=None, map_aid=None):
    """(ReplayResult, metrics dict) for one VO over one flight (with a MapAid: of the fused
    output; the VO alone under "vo_only")."""
    from companion.tools.evaluation import evaluate
    t0 = time.perf_counter()
    res = replay(flight, vo, progress=progress, attitude_lookahead_s=lookahead, stop=stop,
                 desc=label, map_aid=map_aid)
    wall = time.perf_counter() - t0
    m: dict = {"vo": label, "vo_class": res.vo_name, "flight": str(flight.root),
               "frames": len(res), "threshold_kind": threshold_kind(vo)}
    if m["threshold_kind"] == "Hessian threshold":          # N is an adaptive SURF count
        ad = vo.config.adaptive
        m["adaptive_band"] = [int(ad.range_min), int(ad.range_max)]
    if flight.groundtruth is not None and res.valid.sum() >= 2:
        m.update(evaluate(res.t, res.positions, res.yaws, flight.groundtruth,
                          statuses=res.statuses, keyframes=res.keyframes))
    else:
        m["frames_lost"] = int(len(res) - res.valid.sum())
        m["keyframes"] = int(res.keyframes.sum())
        m["status_counts"] = res.status_counts()
        if flight.groundtruth is None:
            m["note"] = "no groundtruth.tum: no accuracy metrics"
    if map_aid is not None and flight.groundtruth is not None and \
            np.isfinite(res.vo_positions).all(axis=1).sum() >= 2:
        vo_only = evaluate(res.t, res.vo_positions, res.yaws, flight.groundtruth)
        m["vo_only"] = {k: v for k, v in vo_only.items() if k != "errors"}
    m["timings"] = res.timings
    m["ms_per_frame"] = res.timings["process"]["mean_ms"]
    m["replay_wall_s"] = wall
    if flight.meta:
        m["flight_meta"] = flight.meta
    return res, m


def write_outputs(out: Path, flight, runs, title: str = "", plot: bool = True) -> dict:
    """Write estimate(-LABEL).tum per run, metrics.json and trajectory.png. runs: list of
    (label, ReplayResult, metrics). One run -> estimate.tum and a flat metrics.json; several ->
    estimate-LABEL.tum and metrics.json {label: metrics}."""
    from companion.io.flight import write_tum
    out.mkdir(parents=True, exist_ok=True)
    for label, res, m in runs:
        name = "estimate.tum" if len(runs) == 1 else f"estimate-{label}.tum"
        ok = res.valid
        q = result_quaternions(res, flight)
        write_tum(out / name, res.t[ok], res.positions[ok], q[ok])
        m["estimate_file"] = str(out / name)
    if plot:
        from companion.tools.plots import plot_trajectory
        plot_trajectory(out / "trajectory.png", runs, flight.groundtruth, title=title)
    docs = {label: json_safe({k: v for k, v in m.items() if k != "errors"}) for label, _, m in runs}
    doc = docs[runs[0][0]] if len(runs) == 1 else docs
    (out / "metrics.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc
