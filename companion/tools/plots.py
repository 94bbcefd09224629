"""Plots of replays (shell code; matplotlib with the Agg backend, files only).

:func:`plot_trajectory` writes trajectory.png: the estimate(s) over the ground truth seen from
above, and over time the position error, the feature count N with the detector's threshold (the
Hessian threshold with the adaptive band shaded, or the Shi-Tomasi quality level; keyframes), and the
altitude. Several runs (our VO and the baseline) share one figure.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["plot_trajectory"]

COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:purple"]


def _aligned(result, gt):
    """Estimate positions moved so the first valid one sits on the truth at that time (the same
    first-pose, translation-only alignment as companion.tools.evaluation)."""
    P = result.positions.copy()
    ok = np.isfinite(P).all(axis=1)
    if gt is None or not ok.any():
        return P, ok
    i0 = int(np.argmax(ok))
    g0 = np.array([np.interp(result.t[i0], gt[:, 0], gt[:, k]) for k in (1, 2, 3)])
    return P - P[i0] + g0, ok


def plot_trajectory(path, runs, groundtruth=None, title: str = "") -> Path:
    """Write a PNG. runs: list of (label, ReplayResult, metrics dict or None); groundtruth: None or
    (M, 8) TUM rows (NED). Returns the path."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    gt = None if groundtruth is None else np.asarray(groundtruth, float)
    if gt is not None and runs:                  # only the span that was replayed
        t0 = min(float(r.t[0]) for _, r, _ in runs if len(r))
        t1 = max(float(r.t[-1]) for _, r, _ in runs if len(r))
        sel = (gt[:, 0] >= t0 - 0.5) & (gt[:, 0] <= t1 + 0.5)
        gt = gt[sel] if sel.sum() >= 2 else gt
    fig = plt.figure(figsize=(15, 8.5), dpi=110)
    gs = GridSpec(3, 2, figure=fig, width_ratios=[1.0, 1.35], hspace=0.38, wspace=0.18,
                  left=0.05, right=0.94, top=0.87, bottom=0.07)
    ax_top = fig.add_subplot(gs[:, 0])
    ax_err = fig.add_subplot(gs[0, 1])
    ax_n = fig.add_subplot(gs[1, 1], sharex=ax_err)
    ax_z = fig.add_subplot(gs[2, 1], sharex=ax_err)

    # --- top view: east to the right, north up
    if gt is not None:
        ax_top.plot(gt[:, 2], gt[:, 1], color="k", lw=2.2, alpha=0.35, label="ground truth")
        ax_top.plot(gt[0, 2], gt[0, 1], "o", color="k", ms=7, label="start")
    for i, (label, res, m) in enumerate(runs):
        c = COLORS[i % len(COLORS)]
        P, ok = _aligned(res, gt)
        Pm = P.copy()
        Pm[~ok] = np.nan
        extra = ""
        if m and "final_drift_xy_pct" in m:        # the top view is horizontal: so is its drift
            extra = f" (drift {m['final_drift_xy_m']:.2f} m = {m['final_drift_xy_pct']:.3f} %)"
        elif m and "final_drift_pct" in m:
            extra = f" (3-D drift {m['final_drift_m']:.2f} m = {m['final_drift_pct']:.2f} %)"
        ax_top.plot(Pm[:, 1], Pm[:, 0], color=c, lw=1.2, label=f"{label}{extra}")
        kf = res.keyframes & ok
        ax_top.plot(P[kf, 1], P[kf, 0], ".", color=c, ms=3, alpha=0.6)
    ax_top.ticklabel_format(useOffset=False, style="plain")
    ax_top.set_xlabel("east [m]")
    ax_top.set_ylabel("north [m]")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.grid(alpha=0.3)
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("top view (dots: keyframes)", fontsize=10)

    # --- error over time
    for i, (label, res, m) in enumerate(runs):
        c = COLORS[i % len(COLORS)]
        if m and "errors" in m:
            ax_err.plot(m["errors"]["t"], m["errors"]["ate"], color=c, lw=1.0,
                        label=f"{label}: 3-D, ATE {m['ate_rmse_m']:.2f} m RMSE")
            if gt is not None:
                # horizontal: the 3-D error also holds the relief under the vehicle (the VO's z is
                # -AGL by contract, the truth's z is against the datum)
                P, ok = _aligned(res, gt)
                g = np.column_stack([np.interp(res.t, gt[:, 0], gt[:, k]) for k in (1, 2)])
                exy = np.where(ok, np.linalg.norm(P[:, :2] - g, axis=1), np.nan)
                ax_err.plot(res.t, exy, color=c, lw=1.0, ls="--", alpha=0.8,
                            label=f"{label}: horizontal, RMSE {np.sqrt(np.nanmean(exy ** 2)):.2f} m")
            lost = ~res.valid
            if lost.any():
                ax_err.plot(res.t[lost], np.zeros(lost.sum()), "x", color=c, ms=4,
                            label=f"{label}: {int(lost.sum())} frames without position")
    ax_err.set_ylabel("position error [m]")
    ax_err.grid(alpha=0.3)
    if ax_err.has_data():
        ax_err.legend(loc="upper left", fontsize=8)
    else:
        ax_err.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax_err.transAxes)
    ax_err.set_title("error over time (first-pose aligned, no scale)", fontsize=10)

    # --- N and threshold
    ax_h = ax_n.twinx()
    for i, (label, res, m) in enumerate(runs):
        c = COLORS[i % len(COLORS)]
        ax_n.plot(res.t, res.features, color=c, lw=0.8, label=f"{label}: N features")
        kf = res.keyframes
        ax_n.plot(res.t[kf], res.features[kf], "|", color=c, ms=6, alpha=0.8)
        if np.isfinite(res.thresholds).any():
            ax_h.plot(res.t, res.thresholds, color=c, lw=0.8, ls="--", alpha=0.8,
                      label=f"{label}: threshold")
    ax_n.set_ylabel("N (ticks: keyframes)")
    bands = {tuple(m["adaptive_band"]) for _, _, m in runs if (m or {}).get("adaptive_band")}
    for lo, hi in bands:          # eq. 2's target: N of the adaptive SURF detections in [lo, hi]
        ax_n.axhspan(lo, hi, color="0.85", alpha=0.5, lw=0, label=f"adaptive band [{lo}, {hi}]")
    # what the threshold is depends on the tracker: the SURF Hessian threshold, or the
    # Shi-Tomasi quality level (replay_and_evaluate's threshold_kind)
    kinds = sorted({(m or {}).get("threshold_kind") or "threshold" for _, _, m in runs})
    ax_h.set_ylabel(f"{' / '.join(kinds)} (dashed)")
    ax_n.grid(alpha=0.3)
    h1, l1 = ax_n.get_legend_handles_labels()
    h2, l2 = ax_h.get_legend_handles_labels()
    ax_n.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8, ncol=2)
    ax_n.set_title("feature count N and threshold", fontsize=10)

    # --- altitude
    if gt is not None:
        ax_z.plot(gt[:, 0], -gt[:, 3], color="k", lw=2.0, alpha=0.35, label="truth height (-z)")
    for i, (label, res, m) in enumerate(runs):
        c = COLORS[i % len(COLORS)]
        P, ok = _aligned(res, gt)
        z = np.where(ok, -P[:, 2], np.nan)
        ax_z.plot(res.t, z, color=c, lw=1.0, label=f"{label}: -z")
    if runs:
        ax_z.plot(runs[0][1].t, runs[0][1].altitudes, color="tab:red", lw=0.6, alpha=0.5,
                  label="altitude input (AGL, raw)")
    ax_z.set_ylabel("height [m]")
    ax_z.set_xlabel("time [s]")
    ax_z.grid(alpha=0.3)
    ax_z.legend(loc="best", fontsize=8, ncol=3, framealpha=0.6)
    ax_z.set_title("altitude", fontsize=10)

    if not title:
        title = "companion replay"
    lines = [title]
    for label, res, m in runs:
        if m and "ate_rmse_m" in m:
            # horizontal first (what the VO is judged by); 3-D adds the relief under the vehicle
            xy = (f"horizontal ATE {m['ate_xy_rmse_m']:.2f} m ({m['ate_xy_pct']:.3f} %), drift "
                  f"{m['final_drift_xy_m']:.2f} m ({m['final_drift_xy_pct']:.3f} %); "
                  if "ate_xy_rmse_m" in m else "")
            lines.append(f"{label}: {xy}3-D ATE {m['ate_rmse_m']:.2f} m ({m['ate_pct']:.2f} %), drift "
                         f"{m['final_drift_m']:.2f} m, max frame error {m['max_frame_error_m']:.2f} m; "
                         f"{m.get('keyframes', 0)} keyframes, "
                         f"{m.get('frames_lost', 0)} lost, over {m['path_length_m']:.0f} m")
    fig.suptitle("\n".join(lines), fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
