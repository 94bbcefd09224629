"""companion bench NAME: speed/memory benchmarks, a table and JSON, ratios against a baseline
measured in the same run. Each benchmark is companion/tools/bench/<name>.py with add_arguments(p)
and run(args) -> dict (the JSON document)."""
from __future__ import annotations

import argparse
import importlib
import json
import sys

BENCHES = {
    "rectify": "perspective correction per 640x480 frame vs cv2.warpPerspective",
    "surf": "our SURF detect/describe vs ORB(1000), adaptive modes",
    "pipeline": "VO frames/s: paper mode, default mode, OpenCV baseline",
    "service": "service latency frame -> estimate on the wire, CPU share, RSS",
    "map": "one map-aided fix per search radius vs the VO's frame time; map package sizes",
    "clock": "clock mapping error against a drifting / ArduPilot-back-dated autopilot peer",
    "vectorize": "which numba kernel loops LLVM vectorises here and on Pi cores (Cortex-A72/A76)",
    "dashboard": "companion dashboard: N vehicles at H Hz, lag publish -> page, server CPU/RSS",
    "faults": "issue 13: faults, fuzz, overload, soak, power cut against companion run; wrong estimates",
}


def add_arguments(p):
    p.add_argument("name", choices=list(BENCHES) + ["all"], help="; ".join(f"{k}: {v}" for k, v in BENCHES.items()))
    p.add_argument("--json", metavar="FILE", help="also write the JSON document to FILE ('-' = stdout only)")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark")


def run(args) -> int:
    if args.name == "all" and args.rest:
        # `all` runs each benchmark with its defaults; its options belong to one benchmark
        lines = ["companion bench all: every benchmark with its defaults (" + ", ".join(BENCHES) + ").",
                 "Options are per benchmark: companion bench NAME --help, e.g.:"]
        lines += [f"  companion bench {k:<9} {v}" for k, v in BENCHES.items()]
        helping = any(a in ("-h", "--help") for a in args.rest)
        if not helping:
            lines.insert(0, f"companion bench all: takes no options (got {' '.join(args.rest)})")
        print("\n".join(lines), file=sys.stdout if helping else sys.stderr)
        return 0 if helping else 2
    names = list(BENCHES) if args.name == "all" else [args.name]
    docs = {}
    for name in names:
        mod = importlib.import_module(f"companion.tools.bench.{name}")
        p = argparse.ArgumentParser(prog=f"companion bench {name}")
        mod.add_arguments(p)
        sub = p.parse_args(args.rest if args.name != "all" else [])
        docs[name] = mod.run(sub)
    doc = docs[names[0]] if len(names) == 1 else docs
    text = json.dumps(doc, indent=1, default=float)
    if args.json == "-":
        print(text)
    elif args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    else:
        print(text)
    return 0
