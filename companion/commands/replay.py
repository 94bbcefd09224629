"""companion replay FLIGHT: run the VO over a flight folder, write estimate.tum, metrics.json and
trajectory.png, and print the metrics (``--json``: metrics.json on stdout)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "format_metrics"]


def add_arguments(p):
    p.add_argument("flight", help="flight folder (camera.yaml, frames.csv, telemetry.csv or .tlog, "
                   "optional groundtruth.tum; see docs/flight-format.md)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: FLIGHT/replay, or "
                   "FLIGHT/replay-baseline with --baseline)")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout (and nothing else)")
    p.add_argument("--config", metavar="FILE", help="companion TOML config for the VO (the camera "
                   "section is taken from the flight's camera.yaml)")
    p.add_argument("--baseline", action="store_true", help="run the OpenCV baseline "
                   "(ORB + estimateAffinePartial2D) instead of our VO")
    p.add_argument("--frames", type=int, metavar="N", help="only the first N frames")
    p.add_argument("--map", metavar="MAPDIR", help="map package (companion map build) for "
                   "map-aided fixes (default: [map] dir of --config); the flight needs a "
                   "georef.yaml. Also writes estimate-vo.tum (the VO alone), fixes.csv and "
                   "error_vs_distance.png")
    p.add_argument("--lookahead", type=float, default=0.05, metavar="S",
                   help="telemetry stamped up to t + S is available at frame t (default 0.05 s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip trajectory.png")


_STATUS_WHY = {
    "bad_altitude": "the altitude handed to the VO was not usable (NaN, <= 0, out of the telemetry's "
                    "time span, or implausible): check the altitude column / DISTANCE_SENSOR",
    "no_attitude": "no attitude at the frame times: check roll, pitch, yaw in the telemetry and "
                   "that its times overlap the frames'",
    "blank": "the frames are empty, uniform or without texture",
    "bad_frame": "the frames have the wrong size or dtype for camera.yaml, or NaN pixels",
    "bad_time": "frame times do not increase",
    "frozen": "the same image repeated while time goes on: a stuck camera or driver buffer",
    "lost": "too few features matched between frames",
}


def _statuses(m: dict) -> str:
    counts = m.get("status_counts") or {}
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))


def _telemetry_note(m: dict) -> str:
    n = m.get("telemetry_nan_cells") or 0
    return (f"\n  telemetry     {n} cells written as NaN, read as no sample (like empty cells)"
            if n else "")


def format_metrics(m: dict) -> str:
    if "ate_rmse_m" not in m:
        return (f"{m.get('vo')}: {m.get('frames')} frames, {m.get('keyframes')} keyframes, "
                f"{m.get('frames_lost')} without position (statuses: {_statuses(m)})"
                + (f"; {m['note']}" if m.get("note") else "") + _telemetry_note(m))
    rpe = f"{m['rpe10_rmse_m']:.3f} m ({m['rpe10_pct']:.2f} %)" if "rpe10_rmse_m" in m else "n/a"
    return "\n".join([
        f"{m['vo']}: {m['frames']} frames over {m['path_length_m']:.0f} m in {m['duration_s']:.0f} s",
        f"  ATE RMSE      horizontal {m['ate_xy_rmse_m']:.3f} m ({m['ate_xy_pct']:.3f} % of path); "
        f"3-D {m['ate_rmse_m']:.3f} m ({m['ate_pct']:.3f} %)",
        f"  final drift   horizontal {m['final_drift_xy_m']:.3f} m ({m['final_drift_xy_pct']:.3f} % of "
        f"path); 3-D {m['final_drift_m']:.3f} m",
        f"                (3-D adds the height: z is the altitude source's height above the ground "
        f"below, which over relief is not the truth's; z RMSE {m['z_rmse_m']:.3f} m)",
        f"  RPE per 10 m  {rpe}",
        f"  max frame err {m['max_frame_error_m']:.3f} m  (at t = {m['max_frame_error_t']:.2f} s)",
        f"  keyframes {m.get('keyframes')}, frames without position {m.get('frames_lost')}"
        + (f" ({_statuses(m)})" if m.get("frames_lost") else "") + f", {m['ms_per_frame']:.1f} ms/frame",
    ]) + _telemetry_note(m)


def run(args) -> int:
    from companion.config import ConfigError, load_config
    from companion.io.flight import FlightFormatError, load_flight
    if args.frames is not None and args.frames < 1:
        print(f"companion replay: --frames {args.frames}: expected a number of frames >= 1 (omit it "
              f"for the whole flight)", file=sys.stderr)
        return 2
    try:
        flight = load_flight(args.flight)
    except FlightFormatError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config) if args.config else None
    except ConfigError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    from companion.core.odometry import make_estimator
    from companion.tools.replay import replay_and_evaluate, write_outputs
    kind = "baseline" if args.baseline else "vo"
    try:
        vo = make_estimator("baseline" if args.baseline else "companion", cfg, camera=flight.camera)
    except ConfigError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.flight) / ("replay-baseline" if args.baseline else "replay")
    aid = None
    mapdir = args.map or (cfg.map.dir if cfg is not None else "")
    if mapdir:
        from companion.io.mapfile import MapFormatError, load_map
        from companion.tools.mapaid import make_map_aid
        try:
            aid = make_map_aid(flight, load_map(mapdir), cfg)
        except (MapFormatError, ValueError) as e:
            print(f"companion replay: {e}", file=sys.stderr)
            return 2
    try:
        res, m = replay_and_evaluate(flight, vo, kind, progress=not args.no_progress and not args.json,
                                     lookahead=args.lookahead, stop=args.frames, map_aid=aid)
    except FlightFormatError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    m["status_counts"] = res.status_counts()
    m["telemetry_nan_cells"] = int(getattr(flight.telemetry, "nan_cells", 0))
    if aid is not None:
        from companion.tools.mapaid import write_map_outputs
        out.mkdir(parents=True, exist_ok=True)
        write_map_outputs(out, flight, res, m, aid, plot=not args.no_plot)
    doc = write_outputs(out, flight, [(kind, res, m)], title=f"companion replay {flight.root.name} ({kind})",
                        plot=not args.no_plot)
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(format_metrics(m))
        if aid is not None:
            from companion.tools.mapaid import format_map
            print(format_map(m["map"]))
        print(f"wrote {out}/estimate.tum, metrics.json" + ("" if args.no_plot else ", trajectory.png")
              + ("" if aid is None else ", estimate-vo.tum, fixes.csv"
                 + ("" if args.no_plot else ", error_vs_distance.png")))
    if not res.valid.any():
        counts = res.status_counts()
        why = "; ".join(f"{k}: {_STATUS_WHY[k]}" for k in counts if k in _STATUS_WHY)
        print(f"companion replay: no frame got a position ({_statuses(m)})" + (f" -- {why}" if why else ""),
              file=sys.stderr)
        return 1
    return 0
