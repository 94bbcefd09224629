"""Judging a fault flight: which estimates the autopilot got were wrong, case by case.

An estimate (a VISION_POSITION_ESTIMATE as it arrived at the peer) is matched to its frame by
``usec`` (the frame's capture time in the autopilot's boot time: the service's ArduPilot time
base) and compared with the truth of that instant. The VO's frame is the truth's shifted by the
first estimate's horizontal offset (its origin is its first keyframe; its north is the
autopilot's, which the rig reports truly), one offset for the whole flight: after a reset an
autopilot takes the new positions as they come (ArduPilot's EKF3 and PX4's EKF2 reset their
position to the vision on a reset_counter change), so a re-initialised VO must still be right,
or say how unsure it is. **Wrong** = off from the truth by more than 3 sigma of the covariance it
was sent with on any of north, east, down (sigma = sqrt of the diagonal: elements 0, 6, 11).
Pure: no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Checked", "check_estimates", "case_rows", "summary_row", "SIGMAS"]

SIGMAS = 3.0


@dataclass(frozen=True)
class Checked:
    t: float             # simulated time of the frame (s)
    arrival: float       # simulated time when it arrived
    err: np.ndarray      # (3,) estimate - truth, NED m (after the frame offset)
    sigma: np.ndarray    # (3,) sent sigmas, m
    reset: int
    wrong: bool
    usec: int

    @property
    def ratio(self) -> float:
        """max |err| / sigma over the axes (> SIGMAS = wrong)."""
        return float(np.max(np.abs(self.err) / self.sigma))


def check_estimates(run) -> tuple[list[Checked], int, np.ndarray]:
    """(checked estimates in arrival order, estimates that matched no frame, the offset)."""
    out, unmatched = [], 0
    offset = None
    for item in run.vpe:
        arrival, m = item[0], item[1]
        t = run.t_of_usec(m.usec, arrival)
        if t is None:
            unmatched += 1
            continue
        tr = run.truth(t)
        p = np.array([m.x, m.y, m.z], float)
        if offset is None:
            offset = np.array([tr.pos[0] - p[0], tr.pos[1] - p[1], 0.0])
        cov = list(m.covariance)
        var = np.array([cov[0], cov[6], cov[11]], float)
        sig = np.sqrt(np.where(np.isfinite(var) & (var > 0), var, 0.0))
        err = p + offset - tr.pos
        wrong = (not np.all(np.isfinite(p))) or bool(np.any(np.abs(err) > SIGMAS * sig))
        out.append(Checked(t, arrival, err, np.maximum(sig, 1e-9), int(m.reset_counter), wrong,
                           int(m.usec)))
    return out, unmatched, (offset if offset is not None else np.zeros(3))


def _statuses(run, t0: float, t1: float) -> dict:
    counts: dict = {}
    for doc in run.telemetry.values():
        t = run.doc_time(doc)
        if t is not None and t0 <= t < t1:
            counts[doc["status"]] = counts.get(doc["status"], 0) + 1
    return counts


def case_rows(run, checked: list[Checked]) -> list[dict]:
    """One row per fault of ``run``: what went out from its start until the next fault began
    (or the flight ended), how much of it was wrong, when tracking came back."""
    faults = sorted(run.faults, key=lambda f: f.t0)
    rows = []
    for i, f in enumerate(faults):
        # the last case ends with the flight (what arrives after its last frame, e.g. the
        # service's "camera stalled" when the rig stops publishing, is not the case's)
        t_next = faults[i + 1].t0 if i + 1 < len(faults) else run.t_end
        during = [c for c in checked if f.t0 <= c.t < f.t1]
        after = [c for c in checked if f.t1 <= c.t < t_next]
        before = [c for c in checked if c.t < f.t0]
        reset0 = before[-1].reset if before else None
        # recovered: the first estimate after the fault that the VO tracked (status ok) again
        ok_after = sorted(_ok_times(run, f.t1, t_next))
        rec = round(ok_after[0] - f.t1, 3) if ok_after else None
        texts = [txt for (ts, txt) in run.statustext if f.t0 <= ts < min(t_next, f.t1 + 10.0)]
        resets = sorted({c.reset for c in during + after if c.t < f.t1 + 10.0})
        worst = max((c.ratio for c in during + after), default=float("nan"))
        rows.append(dict(
            case=f.name, injected=f.injected, t0=f.t0, t1=f.t1,
            status=_fmt_counts(_statuses(run, f.t0, f.t1)),
            statustext=" | ".join(dict.fromkeys(t.replace("companion: ", "") for t in texts)),
            reset=f"{reset0}->{','.join(map(str, resets))}" if resets else f"{reset0}",
            sent_fault=len(during), wrong_fault=sum(c.wrong for c in during),
            sent_after=len(after), wrong_after=sum(c.wrong for c in after),
            worst_ratio=worst, recovery_s=rec, recover_within_s=f.recover_within_s,
            recovered=rec is not None and rec <= f.recover_within_s,
            max_err_m=max((float(np.linalg.norm(c.err[:2])) for c in during + after), default=0.0)))
    return rows


def _ok_times(run, t0: float, t1: float):
    for doc in run.telemetry.values():
        if doc.get("status") == "ok" and doc.get("sent") == "vpe":
            t = run.doc_time(doc)
            if t is not None and t0 <= t < t1:
                yield t


def summary_row(run, checked: list[Checked]) -> dict:
    """The whole flight: estimates, wrong ones (in and out of faults), time order, frames
    unanswered, the process's end state."""
    # in time order: usec strictly increasing within one reset_counter (an autopilot reboot or a
    # clock stepping back restarts the series, with reset_counter + 1)
    in_order = all(b.usec > a.usec for a, b in zip(checked, checked[1:]) if a.reset == b.reset)
    outside = [c for c in checked if not any(f.t0 <= c.t < f.t1 for f in run.faults)]
    return dict(estimates=len(checked), wrong=sum(c.wrong for c in checked),
                wrong_outside_faults=sum(c.wrong for c in outside), in_time_order=in_order,
                frames=len(run.frames), unanswered=len(run.unanswered),
                crashed=run.exit_code is not None, exit_code=run.exit_code)


def _fmt_counts(c: dict) -> str:
    return " ".join(f"{k}:{v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1])) or "-"
