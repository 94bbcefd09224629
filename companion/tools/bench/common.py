"""Shared benchmark helpers: timing on one thread, tables, environment record.

Speed is measured here, never in tests. Every benchmark reports ratios against a baseline
measured in the same run, because these machines are noisy.
"""
from __future__ import annotations

import os
import platform
import resource
import statistics
import time
from typing import Callable


def single_thread() -> None:
    """Pin OpenCV and numba to one thread for a fair one-thread figure."""
    import cv2
    cv2.setNumThreads(1)
    try:
        import numba
        numba.set_num_threads(1)
    except Exception:  # pragma: no cover - numba without threading layer
        pass


def time_ms(fn: Callable[[], object], repeat: int = 15, warmup: int = 2) -> dict:
    """Median / p10 / p90 wall time in ms of ``fn()`` over ``repeat`` runs after ``warmup``."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return {"median_ms": statistics.median(ts), "p10_ms": ts[len(ts) // 10],
            "p90_ms": ts[min(len(ts) - 1, (9 * len(ts)) // 10)], "runs": repeat}


def rss_mb() -> float:
    """Peak resident set size of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the OS picks it; a race with other processes is
    possible but harmless for a benchmark)."""
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def paced(rate_hz: float, stop, emit: Callable[[int, float], object]) -> None:
    """``emit(i, t)`` at ``rate_hz`` (i = 0, 1, ...; t = time.monotonic() at the call), on a
    fixed schedule (a late call does not shift the next ones), until ``stop`` (a
    threading.Event) is set: a camera stand-in's clock."""
    import time
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    i = 0
    while not stop.is_set():
        wait = t_next - time.monotonic()
        if wait > 0:
            stop.wait(wait)
        emit(i, time.monotonic())
        i += 1
        t_next += period


def cpu_model() -> str:
    """The CPU's model name as Linux reports it (x86: "model name"; arm64: the board "Model"
    line when there is one, e.g. "Raspberry Pi 4 Model B Rev 1.4", plus the core type from
    "CPU part", e.g. Cortex-A72), else platform.processor(); "unknown" if nothing says."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                k, sep, v = line.partition(":")
                if sep and k.strip() not in fields:
                    fields[k.strip()] = v.strip()
    except OSError:
        pass
    if fields.get("model name"):
        name = fields["model name"]
        if fields.get("cpu family") and fields.get("model"):     # x86: family/model identify the generation
            name += f" (family {fields['cpu family']} model {fields['model']})"
        return name
    parts = {"0xd03": "Cortex-A53", "0xd04": "Cortex-A35", "0xd05": "Cortex-A55",
             "0xd07": "Cortex-A57", "0xd08": "Cortex-A72", "0xd09": "Cortex-A73",
             "0xd0b": "Cortex-A76", "0xd0c": "Neoverse-N1", "0xd0d": "Cortex-A77",
             "0xd41": "Cortex-A78", "0xd40": "Neoverse-V1", "0xd49": "Neoverse-N2"}
    core = parts.get(fields.get("CPU part", "").lower(), "")
    name = " ".join(v for v in (fields.get("Model", ""), core) if v)
    return name or platform.processor() or "unknown"


def environment() -> dict:
    """What a figure depends on: the CPU (model, architecture, count), the library versions,
    the load average when the benchmark ended (the machines are shared) and the time."""
    import cv2
    import numpy
    try:
        import numba
        nb = numba.__version__
    except Exception:
        nb = None
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:                      # pragma: no cover - not on Linux
        load = None
    return {"cpu_model": cpu_model(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "load_average": load, "python": platform.python_version(), "numpy": numpy.__version__,
            "opencv": cv2.__version__, "numba": nb, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}


def env_line(env: dict) -> str:
    """One line for a table title: CPU model, architecture, cores, load average."""
    load = env.get("load_average")
    return (f"CPU {env.get('cpu_model')} ({env.get('machine')}, {env.get('cpus')} cores), load "
            + ("/".join(f"{v:.1f}" for v in load) if load else "n/a"))


def table(rows: list[dict], columns: list[str], title: str = "") -> str:
    """A plain-text table of ``rows`` (dicts) with the given columns; floats to 3 significant."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)
    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c)
              for i, c in enumerate(columns)]
    out = [title] if title else []
    out.append("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    out.append("  ".join("-" * w for w in widths))
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(out)
