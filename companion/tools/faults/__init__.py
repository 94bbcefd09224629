"""Fault injection against the real service (issue 13): the rig (the service process between a
known world and a real autopilot peer), the fault cases, the judge, and the scenarios that are
not a fault window (power cut, soak, overload, Zenoh peers, bad files). docs/reliability.md.

``run_group(name, workdir)`` flies one group of cases and returns its rows.
"""
from __future__ import annotations

from .cases import GROUPS
from .judge import case_rows, check_estimates, summary_row
from .rig import Rig

__all__ = ["run_group", "GROUPS"]


def run_group(name: str, workdir: str, gap: float = 6.0, fps: float = 10.0, sets: tuple = (),
              progress=None, **kw) -> dict:
    """Fly group ``name`` (companion.tools.faults.cases.GROUPS) against a fresh service process
    in ``workdir``: {"rows": per case, "summary": the flight, "run": the Run, "proc": samples}."""
    flight, faults, opts = GROUPS[name](gap, **kw)
    rig = Rig(workdir, flight=flight, fps=fps, sets=sets, water=opts.get("water", ()),
              progress=progress)
    try:
        rig.start()
        run = rig.fly(opts["seconds"], faults)
    finally:
        rig.close()
    checked, unmatched, _ = check_estimates(run)
    rows = case_rows(run, checked)
    summary = summary_row(run, checked)
    summary["unmatched"] = unmatched
    summary["exit_code_after_sigterm"] = rig.proc.returncode if rig.proc else None
    return dict(rows=rows, summary=summary, run=run, checked=checked)
