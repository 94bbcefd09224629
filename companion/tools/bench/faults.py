"""companion bench faults: every fault case of issue 13 against the REAL service process.

``companion run --lockstep`` as a subprocess, frames over real Zenoh from companion's own
synthetic world (companion.tools.faults.world), a pymavlink autopilot peer on a real UDP socket
(companion.tools.faults.peer); each case injects its fault and the judge counts the estimates the
autopilot got during it and after it, and how many were wrong (off from the truth by more than 3
sigma of the covariance they were sent with). Then the scenarios that are not one fault window:
overload (60 fps, a CPU hog), soak, power cut, Zenoh peers, bad config and files
(companion.tools.faults.scenarios). A table and JSON; docs/reliability.md says what each case
promises, docs/results.md (issue 13) has the figures.

``--quick`` is the bounded version CI runs (tests/reliability runs the same code).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time

from companion.tools.bench.common import env_line, environment, table

GROUP_NAMES = ("frames", "attitude", "altitude", "texture", "fuzz")
SCENARIOS = ("overload", "soak", "powercut", "zenoh", "badfiles")


def add_arguments(p):
    p.add_argument("--cases", default=",".join(GROUP_NAMES + SCENARIOS),
                   help="comma-separated groups/scenarios (default all): "
                        + ", ".join(GROUP_NAMES + SCENARIOS))
    p.add_argument("--quick", action="store_true", help="the bounded version (what CI runs)")
    p.add_argument("--gap", type=float, default=6.0, help="clean flight between two faults, s")
    p.add_argument("--fps", type=float, default=10.0, help="camera rate of the lockstep flights")
    p.add_argument("--fuzz-per-frame", type=int, default=100, help="fuzz datagrams per frame")
    p.add_argument("--fuzz-seconds", type=float, default=100.0,
                   help="fuzzed flight time, s (x fps x per-frame = datagrams; default 100 000)")
    p.add_argument("--soak-seconds", type=float, default=3600.0, help="soak: simulated flight, s")
    p.add_argument("--overload-seconds", type=float, default=30.0, help="overload: wall s at 60 fps")
    p.add_argument("--workdir", default="", help="keep the runs' logs here (default: a temp dir)")


CASE_COLS = ["case", "injected", "status", "statustext", "reset", "sent_fault", "wrong_fault",
             "sent_after", "wrong_after", "worst_ratio", "recovery_s", "recovered"]


def run(args) -> dict:
    from companion.tools.faults import run_group
    from companion.tools.faults.scenarios import progress_printer
    from companion.tools.faults import scenarios
    names = [n.strip() for n in args.cases.split(",") if n.strip()]
    bad = [n for n in names if n not in GROUP_NAMES + SCENARIOS]
    if bad:
        raise SystemExit(f"companion bench faults: unknown case group(s) {bad}; want "
                         f"{', '.join(GROUP_NAMES + SCENARIOS)}")
    q = args.quick
    load0 = os.getloadavg()
    out: dict = {"groups": {}, "scenarios": {}}
    rows = []
    tmp = None if args.workdir else tempfile.TemporaryDirectory(prefix="bench-faults-")
    base = args.workdir or tmp.name
    t_all = time.monotonic()

    try:
        for name in names:
            t0 = time.monotonic()
            wd = os.path.join(base, name)
            print(f"bench faults: {name} ...", file=sys.stderr)
            if name in GROUP_NAMES:
                kw = {}
                if name == "fuzz":
                    kw = dict(per_frame=args.fuzz_per_frame,
                              seconds=10.0 if q else args.fuzz_seconds)
                r = run_group(name, wd, gap=4.0 if q else args.gap, fps=args.fps,
                              progress=progress_printer(name, 15.0), **kw)
                r["summary"]["wall_s"] = round(time.monotonic() - t0, 1)
                r["summary"]["packets_injected"] = r["run"].packets_injected
                r["summary"]["proc"] = scenarios.flat(r["run"].proc)
                out["groups"][name] = dict(rows=r["rows"], summary=r["summary"])
                rows += r["rows"]
            else:
                fn = getattr(scenarios, name)
                res = fn(wd, quick=q, args=args)
                res["wall_s"] = round(time.monotonic() - t0, 1)
                out["scenarios"][name] = res
                rows += res.get("rows", [])
    finally:
        if tmp is not None:
            tmp.cleanup()
    env = dict(environment(), loadavg_start=list(load0))
    title = (f"bench faults{' --quick' if q else ''}: every case against `companion run` "
             f"(lockstep {args.fps:g} fps unless said); wrong = off the truth by > 3 sigma sent. "
             + env_line(env))
    print(table(rows, CASE_COLS, title))
    for name, g in out["groups"].items():
        s = g["summary"]
        print(f"  {name}: {s['estimates']} estimates, {s['wrong']} wrong "
              f"({s['wrong_outside_faults']} outside faults), in time order {s['in_time_order']}, "
              f"crashed {s['crashed']}, frames unanswered {s['unanswered']}, "
              f"RSS {s['proc'].get('rss_mb_start')}->{s['proc'].get('rss_mb_end')} MiB, "
              f"fds {s['proc'].get('fds_start')}->{s['proc'].get('fds_end')}, "
              f"threads {s['proc'].get('threads_start')}->{s['proc'].get('threads_end')}, "
              f"{s['wall_s']} s")
    for name, r in out["scenarios"].items():
        print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in r.items() if k not in ("rows", "detail")))
    out["environment"] = env
    out["args"] = vars(args)
    out["wall_s"] = round(time.monotonic() - t_all, 1)
    return out

