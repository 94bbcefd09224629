"""The cases of issue 13 that are not one fault window of a flight: overload, soak, power cut,
Zenoh peers, bad config and files. Each ``name(workdir, quick, args)`` -> a dict (its figures,
``rows`` for the bench's table, ``detail``). ``quick`` = the bounded version CI runs.

Behaviour is what the tests assert (counts, order, recovery); wall-clock figures (latency,
CPU) are measured here for the benchmark only.
"""
from __future__ import annotations

import glob
import os
import subprocess
import sys
import threading
import time

import numpy as np

from companion.io import framewire

from .judge import case_rows, check_estimates, summary_row
from .rig import Fault, Rig, proc_stats

__all__ = ["overload", "soak", "powercut", "zenoh", "badfiles", "flat"]


def flat(samples: list, frac: float = 0.2, settle_s: float = 5.0) -> dict:
    """RSS / fds / threads of the service (samples (t, rss, fds, threads)): the median of the
    first and of the last ``frac`` of the samples after the start-up (the first 10 % of the
    flight, at least ``settle_s``: the VO's buffers, the frame publisher's shared-memory pool
    mapped at the first frame), and their growth."""
    if len(samples) < 4:
        return dict(samples=len(samples))
    t_settle = max(settle_s, samples[0][0] + 0.1 * (samples[-1][0] - samples[0][0]))
    s = [x for x in samples if x[0] >= t_settle]
    if len(s) < 4:
        s = samples[len(samples) // 2:]
    n = max(1, int(len(s) * frac))
    a, b = np.array(s[:n]), np.array(s[-n:])
    return dict(samples=len(samples),
                rss_mb_start=round(float(np.median(a[:, 1])), 1),
                rss_mb_end=round(float(np.median(b[:, 1])), 1),
                rss_growth_mb=round(float(np.median(b[:, 1]) - np.median(a[:, 1])), 1),
                rss_mb_max=round(float(np.max(np.array(s)[:, 1])), 1),
                fds_start=int(a[0, 2]), fds_end=int(b[-1, 2]), fds_max=int(np.max(np.array(s)[:, 2])),
                threads_start=int(a[0, 3]), threads_end=int(b[-1, 3]))


def _row(case, injected, **kw):
    return dict(case=case, injected=injected, **kw)


# ------------------------------------------------------------------------------ soak
def soak(workdir: str, quick: bool = True, args=None) -> dict:
    """A long lockstep flight: RSS flat within 10 MB, no fd or thread growth, the flight log
    complete (one ``est`` record per frame the service answered, and its ``stop``)."""
    from companion.service.flightlog import read_log
    seconds = 30.0 if quick else float(getattr(args, "soak_seconds", 3600.0))
    rig = Rig(workdir, progress=progress_printer("soak"))
    try:
        rig.start()
        run = rig.fly(seconds)
        code = rig.stop()
    finally:
        rig.close()
    checked, unmatched, _ = check_estimates(run)
    summ = summary_row(run, checked)
    recs = list(read_log(rig.log_dir))
    est = [r for r in recs if r.get("k") == "est"]
    answered = len(run.telemetry)
    res = dict(simulated_s=seconds, wall_s_flight=round(run.wall_s, 1),
               speed_x_realtime=round(seconds / max(run.wall_s, 1e-9), 2),
               estimates=summ["estimates"], wrong=summ["wrong"], in_time_order=summ["in_time_order"],
               answered=answered, est_records=len(est),
               log_complete=len(est) == answered and any(r.get("k") == "stop" for r in recs),
               exit_code=code, **flat(run.proc))
    res["rows"] = [_row("soak", f"{seconds:g} s of lockstep flight", status=f"exit {code}",
                        statustext="", reset="", sent_fault=summ["estimates"],
                        wrong_fault=summ["wrong"], sent_after="", wrong_after="",
                        worst_ratio=max((c.ratio for c in checked), default=float("nan")),
                        recovery_s="", recovered=res["log_complete"])]
    return res


# ------------------------------------------------------------------------------ power cut
def powercut(workdir: str, quick: bool = True, args=None) -> dict:
    """``kill -9`` mid-flight, then a full restart: the flight log readable up to the last
    second before the kill; ``companion replay`` takes the frames it logged; the restarted
    service rejoins the autopilot with a reset_counter different from the last one it sent,
    and what it sends then is not outside its covariance."""
    from companion.service.flightlog import read_log
    before_s, after_s = (12.0, 12.0) if quick else (40.0, 30.0)
    rig = Rig(workdir, sets=("log.frames_every=2",), progress=progress_printer("powercut"))
    out: dict = {}
    try:
        rig.start()
        run = rig.fly(before_s)
        last_answer = max((d.get("t_frame") or 0.0) for d in run.telemetry.values())
        rig.kill()
        t_kill = rig.t_sim
        recs = list(read_log(rig.log_dir))
        est = [r for r in recs if r.get("k") == "est" and r.get("t_ap") is not None]
        last_logged = max(r["t_ap"] for r in est) if est else float("nan")
        out.update(records_read=len(recs), est_records=len(est),
                   log_lag_s=round(last_answer - last_logged, 3))
        frames_dirs = sorted(glob.glob(os.path.join(rig.log_dir, "frames-*")))
        rp = None
        if frames_dirs:
            rp = subprocess.run([sys.executable, "-m", "companion.cli", "replay", frames_dirs[-1],
                                 "--no-plot", "--no-progress", "--out",
                                 os.path.join(workdir, "replay")],
                                capture_output=True, text=True, timeout=1800)
        out.update(replay_exit=None if rp is None else rp.returncode,
                   replay_says=(rp.stdout.strip().splitlines() or [""])[-1][:200] if rp else
                   "no frames folder", replay_err=(rp.stderr.strip().splitlines() or [""])[-1][:300]
                   if rp and rp.returncode else "")
        reset_before = run.vpe[-1][1].reset_counter if run.vpe else None
        n_before = len(run.vpe)
        restart = Fault("power cut: restart", t_kill, t_kill + after_s,
                        f"kill -9 at {t_kill:.0f} s, restarted", promise="rejoins, reset bumped")
        t_restart = time.monotonic()
        rig.start()
        run = rig.fly(after_s, [restart], run=run)
        new = run.vpe[n_before:]
        # wall time from the restart to the first estimate at the autopilot (the process's
        # start-up: imports, the VO kernels from the numba cache, the links): machine-dependent,
        # the bench's figure, never asserted
        out["restart_to_first_estimate_wall_s"] = round(new[0][2] - t_restart, 1) if new else None
        resets_after = sorted({m.reset_counter for _, m, *_ in new})
        out.update(reset_before=reset_before, resets_after=resets_after,
                   rejoined=bool(new), reset_bumped=bool(new) and reset_before is not None
                   and new[0][1].reset_counter != reset_before)
        rig.stop()
    finally:
        rig.close()
    checked, _, _ = check_estimates(run)
    rows = case_rows(run, checked)
    after = [c for c in checked if c.t >= t_kill]
    out.update(estimates_after=len(after), wrong_after=sum(c.wrong for c in after),
               wrong_before=sum(c.wrong for c in checked if c.t < t_kill))
    first_ok = min((c.t for c in after), default=None)
    for r in rows:
        r["injected"] = (f"kill -9 at {t_kill:.0f} s, restart; log lag {out['log_lag_s']} s, "
                         f"replay exit {out['replay_exit']}, restart -> first estimate "
                         f"{out['restart_to_first_estimate_wall_s']} s wall")
        r["sent_fault"], r["wrong_fault"] = len(after), out["wrong_after"]
        r["sent_after"] = r["wrong_after"] = ""
        r["recovery_s"] = None if first_ok is None else round(first_ok - t_kill, 2)
        r["recovered"] = bool(out.get("reset_bumped")) and out["replay_exit"] == 0
    out["rows"] = rows
    return out


# ------------------------------------------------------------------------------ Zenoh peers
def zenoh(workdir: str, quick: bool = True, args=None) -> dict:
    """Dashboard subscribers on the service's telemetry that stall (a callback that sleeps),
    and that come and go (a session opened and closed every second): the service neither
    blocks (every frame answered) nor leaks (fds, threads, RSS)."""
    from companion.io.zenoh_session import open_session
    from .rig import _free_port
    seconds = 12.0 if quick else 60.0
    tport = _free_port()
    rig = Rig(workdir, sets=(f'telemetry.listen=["tcp/127.0.0.1:{tport}"]',),
              progress=progress_printer("zenoh"))
    ep = [f"tcp/127.0.0.1:{tport}"]
    got = {"stalled": 0, "churn": 0, "sessions": 0}
    stop = threading.Event()

    def stalled_cb(sample):
        got["stalled"] += 1
        time.sleep(0.5)             # a dashboard that cannot keep up

    def churn():
        while not stop.is_set():
            s = None
            try:
                s = open_session(["tcp/127.0.0.1:0"], ep)
                sub = s.declare_subscriber("companion/uav1/vo", lambda smp: got.__setitem__(
                    "churn", got["churn"] + 1))
                got["sessions"] += 1
                stop.wait(1.0)
                sub.undeclare()
            except Exception:
                stop.wait(0.5)
            finally:
                if s is not None:       # closed also when declaring failed (no session leak)
                    try:
                        s.close()
                    except Exception:
                        pass
    slow = None
    try:
        rig.start()
        slow = open_session(["tcp/127.0.0.1:0"], ep)
        slow_sub = slow.declare_subscriber("companion/uav1/vo", stalled_cb)
        th = threading.Thread(target=churn, daemon=True)
        th.start()
        f = Fault("zenoh: slow + churning dashboards", 0.0, seconds,
                  "a subscriber sleeping 0.5 s per sample, another session opened/closed every 1 s")
        run = rig.fly(seconds, [f])
        # lockstep may fly faster than the churn's 1 s cycle: on until it came and went 3 times
        t_end = time.monotonic() + 120.0
        while got["sessions"] < 3 and rig.alive() and time.monotonic() < t_end:
            f.t1 += 1.0
            run = rig.fly(1.0, [f], run=run)
        stop.set()
        th.join(10.0)
        slow_sub.undeclare()
        slow.close()
        slow = None
        # after they are gone: fly on, the service still answers every frame
        run = rig.fly(3.0 if quick else 5.0, run=run)
        rig.stop()
    finally:
        stop.set()
        if slow is not None:
            slow.close()
        rig.close()
    checked, _, _ = check_estimates(run)
    summ = summary_row(run, checked)
    res = dict(frames=summ["frames"], unanswered=summ["unanswered"], estimates=summ["estimates"],
               wrong=summ["wrong"], slow_samples=got["stalled"], churn_sessions=got["sessions"],
               churn_samples=got["churn"], crashed=summ["crashed"], **flat(run.proc))
    rows = case_rows(run, checked)
    for r in rows:
        r["status"] = f"unanswered {summ['unanswered']}/{summ['frames']}"
        r["recovered"] = summ["unanswered"] == 0 and not summ["crashed"]
    res["rows"] = rows
    return res


# ------------------------------------------------------------------------------ overload
def overload(workdir: str, quick: bool = True, args=None) -> dict:
    """Real time, 60 fps, with a CPU hog pinned to the service's core: latency (frame published
    -> its estimate at the autopilot), drops, memory, time order. Not lockstep: frames the VO
    has no time for are replaced in the service's one-frame mailbox and counted."""
    seconds = 10.0 if quick else float(getattr(args, "overload_seconds", 30.0))
    fps = 60.0
    cpu = {0}
    rig = Rig(workdir, fps=fps, lockstep=False, cpus=cpu,
              extra_args=("--telemetry", "--set", "telemetry.rate_hz=1000"))
    hog = None
    published = {}
    try:
        rig.start()
        code = "import os\nos.sched_setaffinity(0, {0})\nwhile True:\n    pass\n"
        hog = subprocess.Popen([sys.executable, "-c", code])
        t0 = time.monotonic()
        dt = 1.0 / fps
        k = 0
        late = 0
        run = rig.run = None
        from .rig import Run
        run = Run(faults=[], fps=fps, truth=rig.flight.truth, log_dir=rig.log_dir)
        last = -1e9
        last_k = -1                     # the seq of the last frame published
        while True:
            now = time.monotonic() - t0
            if now >= seconds or not rig.alive():
                break
            t_k = k * dt
            if t_k > now + 1e-3:
                time.sleep(min(t_k - now, dt))
                continue
            if now - t_k > dt:          # behind: skip to the present (a camera does not queue)
                k = int(now / dt)
                late += 1
                continue
            rig.t_sim = t_k
            rig.peer.t_sim = t_k
            rig._sensors_until(t_k, [])
            img = rig.world.render(rig.flight.truth(t_k))
            usec = int(round(rig.peer.boot_time(t_k) * 1e6))
            run.add_frame(usec, k, t_k)
            published[usec] = t0 + t_k
            rig._publish(framewire.encode(img, usec, k, framewire.CLOCK_AUTOPILOT))
            last_k = k
            k += 1
            if now - last > 1.0:
                last = now
                st = proc_stats(rig.proc.pid)
                if st is not None:
                    run.proc.append((t_k, *st))
        hog.kill()
        hog.wait(10)
        hog = None
        # wait (bounded, generous: a busy machine drains slowly) for the answer to the last frame
        # published: the mailbox keeps the newest frame, so once it is answered every earlier one
        # was processed or counted as dropped in the telemetry the service sent with it
        t_drain = time.monotonic() + 60.0
        with rig._cv:
            while (last_k >= 0 and last_k not in rig._answers and rig.alive()
                   and time.monotonic() < t_drain):
                rig._cv.wait(0.5)
            run.telemetry.update(rig._answers)
        run.vpe = rig.peer.vpes()
        run.t_end = seconds
        run.exit_code = None if rig.alive() else rig.proc.returncode
        rig.stop()
    finally:
        if hog is not None:
            hog.kill()
        rig.close()
    lat = np.array([(item[2] - published[item[1].usec]) * 1e3 for item in run.vpe
                    if item[1].usec in published])
    checked, _, _ = check_estimates(run)
    summ = summary_row(run, checked)
    docs = sorted(run.telemetry.values(), key=lambda d: d.get("seq") or 0)
    dropped = docs[-1].get("dropped") if docs else None
    res = dict(fps_in=fps, seconds=seconds, frames_published=len(published), processed=len(docs),
               dropped_by_service=dropped, estimates=summ["estimates"], wrong=summ["wrong"],
               in_time_order=summ["in_time_order"], crashed=summ["crashed"],
               latency_p50_ms=round(float(np.percentile(lat, 50)), 1) if len(lat) else None,
               latency_p99_ms=round(float(np.percentile(lat, 99)), 1) if len(lat) else None,
               latency_max_ms=round(float(lat.max()), 1) if len(lat) else None,
               hog="one busy-loop process pinned to CPU 0 with the service", **flat(run.proc))
    res["rows"] = [_row("overload", f"60 fps real time {seconds:g} s + CPU hog on the service's core",
                        status=f"processed {res['processed']}/{res['frames_published']}",
                        statustext=f"p50 {res['latency_p50_ms']} ms p99 {res['latency_p99_ms']} ms",
                        reset="", sent_fault=summ["estimates"], wrong_fault=summ["wrong"],
                        sent_after="", wrong_after="",
                        worst_ratio=max((c.ratio for c in checked), default=float("nan")),
                        recovery_s="", recovered=summ["in_time_order"] and not summ["crashed"])]
    return res


# ------------------------------------------------------------------------------ bad files
def badfiles(workdir: str, quick: bool = True, args=None) -> dict:
    """Every error path of check-config, flight folders and .tlog input through the real CLI:
    a non-zero exit, no traceback, and one line that names the problem."""
    from concurrent.futures import ThreadPoolExecutor
    from .badinput import CASES, run_case
    # each case is its own `companion` process (mostly its import time): a few at once
    with ThreadPoolExecutor(max_workers=4) as pool:
        rows = list(pool.map(lambda c: run_case(workdir, *c), CASES))
    failures = [r for r in rows if not r["ok"]]
    res = dict(cases=len(rows), ok=sum(r["ok"] for r in rows), failures=[
        dict(case=r["case"], exit=r["exit"], line=r["line"]) for r in failures], detail=rows)
    res["rows"] = [_row("bad files", f"{len(rows)} broken configs, flight folders, .tlog files",
                        status=f"{res['ok']}/{len(rows)} clear one-line errors",
                        statustext="", reset="", sent_fault="", wrong_fault="", sent_after="",
                        wrong_after="", worst_ratio="", recovery_s="", recovered=not failures)]
    return res


def progress_printer(name, every_s=30.0):
    """A Rig ``progress`` callback: '<name>: t/t_stop s simulated' on stderr, at most every ``every_s``."""
    last = [0.0]

    def f(t, t_stop):
        now = time.monotonic()
        if now - last[0] > every_s:
            last[0] = now
            print(f"  {name}: {t:.0f}/{t_stop:.0f} s simulated", file=sys.stderr)
    return f
