"""The table `companion demo` prints from a run's metrics.json (and the keyframe points it reads
from the companion's flight log)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["format_table", "keyframe_points"]


def _frames_row(m: dict) -> str:
    """published / processed / dropped, and where the drops happened. Lockstep: dropped = frames
    the companion did not answer within the timeout. Realtime: frames the companion never
    processed (its one-frame mailbox replaced them while the VO was busy, or they were lost on
    the bus), plus the frames the sim did not render because it ran behind the wall clock."""
    fr, vo = m.get("frames") or {}, m.get("vo") or {}
    pub, ans = fr.get("published") or 0, fr.get("answered") or 0
    if m.get("clock") == "realtime":
        skipped = fr.get("render_skipped") or 0
        if not vo:
            return (f"{pub} / ? / ?  (the companion sent no VO telemetry: run it with --telemetry so "
                    f"the sim can count the frames it processed; {skipped} not rendered)")
        return (f"{pub} / {ans} / {max(0, pub - ans) + skipped}  ({max(0, pub - ans)} not processed by the "
                f"companion -- its own count {vo.get('dropped', '-')} --, {skipped} not rendered: sim "
                f"behind the wall clock, at most {fr.get('realtime_behind_max_s', '-')} s; "
                f"{fr.get('realtime_slipped_s', '-')} s given up)")
    return f"{pub} / {ans} / {(fr.get('unanswered') or 0) + (vo.get('dropped') or 0)}"


def _fps_row(m: dict) -> str:
    fr = m.get("frames") or {}
    wall = m.get("flight_wall_s") or m.get("wall_s")
    if not wall:
        return "-"
    return (f"{(fr.get('answered') or 0) / wall:.1f} over {wall:.0f} s of flight "
            f"({m.get('sim_time_s', 0) / wall:.2f}x real time)")


def _band_row(vo: dict) -> str:
    """N on the keyframes; the share in the adaptive SURF band only when they are SURF keypoints
    (Shi-Tomasi corners or ORB have no such band: a 0 % would say nothing)."""
    kp = vo.get("keyframe_points") or {}
    if not kp:
        return "- (no flight log)"
    n = f"median {kp.get('median')} ({kp.get('min')}-{kp.get('max')}) on {kp.get('keyframes')} keyframes"
    if not kp.get("surf"):
        return f"{n}  -- {kp.get('detector')}"
    lo, hi = kp.get("band") or ("-", "-")
    th = kp.get("threshold")
    h = f", Hessian threshold median {th['median']} ({th['min']}-{th['max']})" if th else ""
    return f"{n}, {kp.get('in_band_pct')} % in the adaptive band [{lo}, {hi}]{h}  -- {kp.get('detector')}"


def keyframe_points(flightlog_dir: Path) -> dict:
    """Keypoint counts N on the companion's keyframes, from its flight log (``est`` records),
    against its adaptive SURF band ([adaptive] range_min..range_max, from the log's config), and
    what detected them: the band is the SURF detector's target, so it says nothing when the
    keyframe points are Shi-Tomasi corners (odometry.klt.points) or ORB (the baseline)."""
    cfg, n, th = {}, [], []
    for f in sorted(Path(flightlog_dir).glob("*.jsonl")):
        with open(f, errors="replace") as fh:
            for ln in fh:
                try:
                    r = json.loads(ln)
                except ValueError:
                    continue
                if r.get("k") == "start":          # a new run in the same folder: only the last
                    cfg, n, th = r.get("config") or {}, [], []
                elif r.get("k") == "est" and r.get("keyframe") and r.get("features") is not None:
                    n.append(int(r["features"]))
                    th.append(r.get("threshold"))
    if not cfg and not n:
        return {}
    od, ad, op = cfg.get("odometry", {}), cfg.get("adaptive", {}), cfg.get("output", {})
    lo, hi = ad.get("range_min", 700), ad.get("range_max", 1300)
    surf = False
    if op.get("estimator") == "baseline":
        det = "ORB (the OpenCV baseline): no adaptive SURF band"
    elif (od.get("tracker", "klt") == "klt"
          and od.get("klt", {}).get("points", "surf") == "shi-tomasi"):
        det = (f"Shi-Tomasi corners of the KLT tracker (at most odometry.klt.max_points = "
               f"{od.get('klt', {}).get('max_points')}): no adaptive SURF band "
               "(odometry.klt.points=surf has one)")
    else:
        surf = od.get("detector", "surf") == "surf"
        det = f"{od.get('detector', 'surf').upper()} keypoints, adaptive mode {ad.get('mode')}"
    a = np.array(n, float)
    h = np.array([v for v in th if isinstance(v, (int, float)) and np.isfinite(v)], float)
    thr = dict(median=round(float(np.median(h)), 1), min=round(float(h.min()), 1),
               max=round(float(h.max()), 1)) if surf and len(h) else None
    return dict(threshold=thr, keyframes=len(n), median=int(np.median(a)) if len(a) else None,
                min=int(a.min()) if len(a) else None, max=int(a.max()) if len(a) else None,
                band=[lo, hi], in_band_pct=round(100.0 * float(np.mean((a >= lo) & (a <= hi))), 1) if len(a) else None,
                detector=det, surf=surf)


def format_table(m: dict) -> str:
    def g(d, *ks, fmt="{}"):
        for k in ks:
            if not isinstance(d, dict) or d.get(k) is None:
                return "-"
            d = d[k]
        return fmt.format(d)
    vo, lat = m.get("vo", {}), m.get("latency_ms", {})
    rows = [
        ("mission", f"{m.get('mission')} ({m.get('clock')}, {m.get('nav')}) -- {m.get('stop_reason')}"),
        ("waypoints reached", f"{m.get('waypoints_reached')}/{m.get('waypoints_total')}"),
        ("estimator error vs truth, m", f"mean {g(m, 'estimator_error_m', 'mean')}  max "
                                         f"{g(m, 'estimator_error_m', 'max')}  final {g(m, 'estimator_error_m', 'final')}  "
                                         f"(horizontal mean {g(m, 'estimator_error_m', 'horizontal_mean')}  max "
                                         f"{g(m, 'estimator_error_m', 'horizontal_max')})" + (
                                         "  -- open loop: the stand-in EKF is GPS-aided (the vehicle flies "
                                         "on the truth), so this is the GPS's error, not vision's: see the "
                                         "VO row" if m.get("nav") == "truth" else "")),
        ("VO error vs truth, m", f"mean {g(m, 'vision', 'error_mean_m')}  max {g(m, 'vision', 'error_max_m')}  "
                                  f"(horizontal mean {g(m, 'vision', 'error_horizontal_mean_m')}  max "
                                  f"{g(m, 'vision', 'error_horizontal_max_m')})"),
        ("EKF tilt error, deg", f"rms {g(m, 'attitude_error_deg', 'ekf_tilt_rms')}  max "
                                 f"{g(m, 'attitude_error_deg', 'ekf_tilt_max')}  (AHRS2 rms "
                                 f"{g(m, 'attitude_error_deg', 'ahrs2_tilt_rms')})"),
        ("landing error, m", g(m, "landing_error_m") if m.get("landing_error_m") is not None or not m.get("turns")
         else "- (the fixed-wing does not land)"),
        ("path length, m", g(m, "path_length_m")),
        ("frames published / processed / dropped", _frames_row(m)),
        ("estimates fused / rejected / resets", "- (open loop: flown on the truth, the estimates only logged: "
                                                 f"{g(m, 'vision', 'received')} received)" if m.get("nav") == "truth" else
                                                 f"{g(m, 'vision', 'fused')} / {g(m, 'vision', 'rejected')} / "
                                                 f"{g(m, 'vision', 'resets')}"),
        ("longest without an estimate, s", f"{g(m, 'vision', 'gap_max_s')}  (below 3 m: "
                                           f"{g(m, 'vision', 'gap_max_below_3m_s')})"),
        ("fps (processed frames per wall s)", _fps_row(m)),
        ("latency frame -> VPE, ms", f"p50 {lat.get('p50')}  p99 {lat.get('p99')}  (published -> "
                                      f"received by the stand-in, wall)"),
        ("keyframe points N", _band_row(vo)),
        ("keyframes", g(vo, "keyframes")),
        ("estimates malformed / non-monotonic / late", f"{g(m, 'link', 'malformed')} / "
                                                        f"{g(m, 'link', 'non_monotonic')} / {g(m, 'link', 'usec_late')}"),
        ("wall time, s", g(m, "demo_wall_s")),
        ("sim loop: physics / render / waiting, s", f"{g(m, 'profile', 'physics_s')} / "
                                                     f"{g(m, 'profile', 'render_s')} / {g(m, 'profile', 'wait_answer_s')}"),
        ("CPU: sim / companion, s (VO wall s)", f"{g(m, 'profile', 'sim_cpu_s')} / {g(m, 'profile', 'companion_cpu_s')} "
                                          f"({g(m, 'profile', 'vo_s')})"),
    ]
    tu = m.get("turns") or {}
    if tu:       # fixed-wing: the banked turns vs the straight legs
        def ts(key):
            d = tu.get(key) or {}
            return "  ".join(f"{k} {g(d, k, 'mean')} / {g(d, k, 'max')}" for k in ("turns", "straight"))
        fw = m.get("fixed_wing") or {}
        rows[2:2] = [("fixed-wing: bank max / median in turns, deg", f"{fw.get('bank_max_deg')} / "
                      f"{fw.get('bank_in_turns_median_deg')}  cross-track mean {g(fw, 'cross_track_m', 'mean')} "
                      f"max {g(fw, 'cross_track_m', 'max')} m"),
                     ("VO horiz. error mean / max, m (origin on truth)", ts("vo_horizontal_m") +
                      f"  final {g(tu, 'vo_horizontal_m', 'final_pct_of_path')} % of path"),
                     ("EKF horiz. error mean / max, m", ts("ekf_horizontal_m"))]
    ld = m.get("land_detector")
    if ld is not None or m.get("failsafe"):
        # the stand-in's failsafe, and in PX4 mode its land detector (a normal flight: 1 / 1)
        at = rows.index(next(r for r in rows if r[0].startswith("landing error")))
        rows[at + 1:at + 1] = [("autopilot stand-in: failsafe", m.get("failsafe") or "none")]
        if ld is not None:
            rows[at + 2:at + 2] = [("PX4 land detector: landings / take-offs", f"{ld.get('landings')} / "
                                    f"{ld.get('takeoffs')}")]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
