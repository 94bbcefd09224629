"""`companion demo`: the sim and the companion service as two processes on free loopback ports,
a progress bar, then the table (sim/report.py); ``python -m sim.demo --compare`` / ``--budget``
run sim/compare.py / sim/budget.py."""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from sim.options import add_world_arguments, world_flags
from sim.report import format_table, keyframe_points

__all__ = ["run_demo", "add_demo_arguments", "build_commands", "free_port", "main"]

VEHICLE = "uav1"


def free_port(kind=socket.SOCK_DGRAM) -> int:
    """A port that is free on 127.0.0.1 right now (UDP for MAVLink, TCP for Zenoh)."""
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def add_demo_arguments(p) -> None:
    add_world_arguments(p, demo=True)
    p.add_argument("--attitude-source", choices=("ATTITUDE", "AHRS2", "IMU"), default=None,
                   help="what the companion de-tilts with (default: its config, ATTITUDE)")
    p.add_argument("--config", metavar="FILE", help="companion TOML (also gives the camera the sim renders)")
    p.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                   help="companion config override, passed to `companion run --set`")
    p.add_argument("--out", default=None, help="output folder (default out/)")
    p.add_argument("--json", action="store_true", help="print metrics.json instead of the table")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--dashboard", action="store_true", help="also start `companion dashboard` on "
                   "the sim's and the companion's telemetry (frames on) and print its URL")
    p.add_argument("--dashboard-http", metavar="HOST:PORT", default="127.0.0.1:8080",
                   help="where --dashboard serves the page (default 127.0.0.1:8080)")


def _stop_process(proc: subprocess.Popen, sig=signal.SIGTERM, wait_s: float = 5.0) -> int | None:
    """Signal one child by PID, wait, then SIGKILL it if it is still there."""
    if proc.poll() is not None:
        return proc.returncode
    try:
        os.kill(proc.pid, sig)
    except ProcessLookupError:
        return proc.poll()
    try:
        return proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        try:
            os.kill(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        return proc.wait(5.0)


def _cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) a child has used so far (Linux /proc), None if unknown."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return round((int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK"), 2)
    except (OSError, IndexError, ValueError):
        return None


def _tail(path: Path, n: int = 8) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return "\n".join("    " + ln for ln in lines[-n:])


def build_commands(args, out: Path, pm: int, pz: int) -> tuple[list, list]:
    from sim.fixedwing import resolve_mission
    from sim.missions import time_limit
    py = sys.executable
    mission = resolve_mission(getattr(args, "airframe", "f450"), args.mission)
    seconds = args.seconds if args.seconds else time_limit(mission, getattr(args, "arm_delay", 5.0))[1]
    world = vars(args).copy()
    world.update(mission=mission.name, seconds=f"{seconds:.1f}")
    sim_cmd = [py, "-m", "sim", *world_flags(argparse.Namespace(**world)),
               "--mavlink-port", str(pm), "--zenoh-port", str(pz), "--vehicle", VEHICLE,
               "--out", str(out), "--progress-jsonl"]
    if args.config:
        sim_cmd += ["--camera-config", args.config]
    comp_cmd = [py, "-m", "companion.cli", "run", "--mavlink", f"udpout:127.0.0.1:{pm}",
                "--frames", f"zenoh:companion/{VEHICLE}/camera/down",
                "--zenoh-connect", f"tcp/127.0.0.1:{pz}", "--log-dir", str(out / "flightlog")]
    sets = list(args.set)
    if not args.realtime:
        comp_cmd.append("--lockstep")
    else:
        # realtime: the companion's per-frame VO telemetry tells the sim which frames it
        # processed (the others were dropped while its VO was busy). Its rate limit must not
        # hold any back: after a busy spell two results can come < 5 ms apart (120 Hz lost 12
        # of 3320 at 30 fps)
        comp_cmd.append("--telemetry")
        if not any(s.startswith("telemetry.rate_hz") for s in sets):
            sets.append("telemetry.rate_hz=1000")
    if args.config:
        comp_cmd += ["--config", args.config]
    if getattr(args, "autopilot", "ardupilot") != "ardupilot":
        comp_cmd += ["--autopilot", args.autopilot]       # the companion's [mavlink] autopilot
    if getattr(args, "airframe", "f450") != "f450" and not any("range_tilt_correction" in s for s in sets):
        sets.append("mavlink.range_tilt_correction=true")     # 30 deg banks: de-tilt the range
    if args.attitude_source:
        sets.append(f"attitude.source={args.attitude_source}")
    if getattr(args, "dashboard", False):
        # the companion's telemetry listens on a port of its own that the dashboard connects to
        # (Zenoh peers do not relay here: the dashboard connects to the sim and the companion)
        args.telemetry_port = free_port(socket.SOCK_STREAM)
        if "--telemetry" not in comp_cmd:
            comp_cmd.append("--telemetry")
        sets.append(f'telemetry.listen=["tcp/127.0.0.1:{args.telemetry_port}"]')
        if not any(s.startswith("telemetry.frame_hz") for s in sets):
            sets.append("telemetry.frame_hz=2")
    for s in sets:
        comp_cmd += ["--set", s]
    return sim_cmd, comp_cmd


def dashboard_command(args, pz: int) -> list[str]:
    """`companion dashboard` connected to the sim's Zenoh port and the companion's telemetry."""
    return [sys.executable, "-m", "companion.cli", "dashboard", "--http", args.dashboard_http,
            "--listen", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",
            "--connect", f"tcp/127.0.0.1:{pz}", "--connect", f"tcp/127.0.0.1:{args.telemetry_port}"]


def run_demo(args) -> int:
    """Start both processes, show progress, print the table; 0 = mission flown.

    The run is written into a new folder beside the output folder (``out.run-STAMP``) and
    replaces ``out/`` only once it has results (metrics.json: a complete run, a missed waypoint
    or Ctrl-C); a run that fails before that (bad --map, a crash) leaves ``out/`` as it was and
    keeps its logs in ``out.failed/``."""
    import shutil
    final = Path(args.out or "out")
    final.parent.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    stage = final.parent / f"{final.name}.run-{stamp}-{os.getpid()}"
    rc = _run_demo(argparse.Namespace(**dict(vars(args), out=str(stage))), final)
    if not stage.exists():
        return rc
    if (stage / "metrics.json").exists():
        old = final.parent / f".{final.name}.old-{stamp}-{os.getpid()}"
        if final.exists():
            final.rename(old)
        stage.rename(final)
        shutil.rmtree(old, ignore_errors=True)
        if not args.json:
            print(f"wrote {final}/: track.png, estimate.tum, groundtruth.tum, vo.tum, metrics.json, "
                  f"sim.log, companion.log, flightlog/", file=sys.stderr)
    else:
        failed = final.parent / f"{final.name}.failed"
        shutil.rmtree(failed, ignore_errors=True)
        stage.rename(failed)
        print(f"companion demo: no results; {final}/ is left as it was, this run's logs are in "
              f"{failed}/", file=sys.stderr)
    return rc


def _run_demo(args, final: Path) -> int:
    from sim.fixedwing import resolve_mission
    try:
        mission = resolve_mission(getattr(args, "airframe", "f450"), args.mission)
    except ValueError as e:
        print(f"companion demo: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pm, pz = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    sim_cmd, comp_cmd = build_commands(args, out, pm, pz)
    (out / "commands.txt").write_text(" ".join(sim_cmd) + "\n" + " ".join(comp_cmd) + "\n")
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    sim_log, comp_log = open(out / "sim.log", "w"), open(out / "companion.log", "w")
    procs: list[subprocess.Popen] = []
    interrupted = False
    quiet = args.json
    t0 = time.monotonic()
    # SIGTERM / SIGHUP (a service manager, a closed terminal, `kill PID`) stop the demo like
    # Ctrl-C: the children (own sessions) are stopped in the finally below, never orphaned.
    # SIGINT is set too: a demo started from a script's background job (`cmd &` in a
    # non-interactive shell) inherits SIGINT ignored, which Python keeps, and a Ctrl-C or
    # `kill -INT` would be lost -- the mission flown to its end. An inherited SIGHUP ignore
    # (`nohup`) is kept.
    def _as_interrupt(signum, frame):
        raise KeyboardInterrupt
    old_handlers = {}
    dash_log = None
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            if sig == signal.SIGHUP and signal.getsignal(sig) == signal.SIG_IGN:
                continue
            old_handlers[sig] = signal.signal(sig, _as_interrupt)
    try:
        # own sessions: a terminal Ctrl-C reaches only us; we stop the children in order
        sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=sim_log, env=env, text=True,
                               start_new_session=True)
        procs.append(sim)
        comp = subprocess.Popen(comp_cmd, stdout=comp_log, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        procs.append(comp)
        if getattr(args, "dashboard", False):
            dash_log = open(out / "dashboard.log", "w")
            dash = subprocess.Popen(dashboard_command(args, pz), stdout=dash_log, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
            procs.append(dash)
            print(f"companion demo: dashboard at http://{args.dashboard_http}/ (pid {dash.pid}; after "
                  f"the flight: companion dashboard --replay {final}/flightlog)", file=sys.stderr)
        if not quiet:
            print(f"companion demo: {mission.description}; sim pid {sim.pid} (MAVLink udp 127.0.0.1:{pm}, "
                  f"Zenoh tcp/127.0.0.1:{pz}), companion pid {comp.pid}; logs in {out}/ (becomes "
                  f"{final}/ at the end)", file=sys.stderr)
        last = {}

        def reader():
            for line in sim.stdout:
                try:
                    last.update(json.loads(line))
                except ValueError:
                    pass
        th = threading.Thread(target=reader, daemon=True)
        th.start()
        bar = None
        if not quiet and not getattr(args, "no_progress", False):
            from tqdm import tqdm
            from sim.missions import time_limit
            est = time_limit(mission, getattr(args, "arm_delay", 5.0))[0]
            bar = tqdm(total=round(est), unit="sim s", file=sys.stderr,
                       bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}] {postfix}")
        comp_dead_reported = False
        # a terminal gets 4 updates a second; a log file (not a tty) one every 5 s
        every = 0.25 if sys.stderr.isatty() else 5.0
        t_bar = 0.0
        while sim.poll() is None:
            time.sleep(0.25)
            if bar is not None and "t" in last and time.monotonic() - t_bar >= every:
                t_bar = time.monotonic()
                bar.n = min(float(last["t"]), bar.total)
                bar.set_postfix_str(f"{last.get('phase', '')}: waypoint {last.get('wp', 0)}/{last.get('n_wp', 0)} "
                                    f"frames {last.get('answered', 0)}/{last.get('frames', 0)} processed, "
                                    f"EKF err {last.get('est_err', 0):.2f} m", refresh=False)
                bar.refresh()
            elif bar is not None and "t" not in last and time.monotonic() - t_bar >= every:
                # before the first frame: say what the wait is for (from the sim's log)
                t_bar = time.monotonic()
                try:
                    log_txt = (out / "sim.log").read_text(errors="replace")
                except OSError:
                    log_txt = ""
                bar.set_postfix_str("making the mission's terrain tiles" if "companion connected" in log_txt
                                    else "starting the sim and the companion", refresh=False)
                bar.refresh()
            if comp.poll() is not None and not comp_dead_reported:
                comp_dead_reported = True
                print(f"\ncompanion demo: the companion exited early (status {comp.returncode}); "
                      f"last lines of {out}/companion.log:\n{_tail(out / 'companion.log')}", file=sys.stderr)
                _stop_process(sim, signal.SIGINT, 15.0)
        if bar is not None:
            bar.close()
        th.join(2.0)
    except KeyboardInterrupt:
        interrupted = True
        print("\ncompanion demo: interrupted -- stopping the sim (it writes what it has) and the "
              "companion", file=sys.stderr)
    finally:
        cpu = {}
        for name, p in zip(("sim", "companion"), procs):
            cpu[name] = _cpu_s(p.pid)
        if procs:
            _stop_process(procs[0], signal.SIGINT, 20.0)      # sim: writes its outputs on SIGINT
        for p in procs[1:]:
            _stop_process(p, signal.SIGTERM, 5.0)
        sim_log.close()
        comp_log.close()
        if dash_log is not None:
            dash_log.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    wall = time.monotonic() - t0
    mpath = out / "metrics.json"
    if not mpath.exists():
        print(f"companion demo: the sim wrote no metrics; last lines of its log (sim.log):\n"
              f"{_tail(out / 'sim.log')}", file=sys.stderr)
        return 130 if interrupted else 1
    metrics = json.loads(mpath.read_text())
    metrics["demo_wall_s"] = round(wall, 1)
    metrics.setdefault("profile", {})["companion_cpu_s"] = cpu.get("companion")
    metrics["companion_cmd"] = " ".join(comp_cmd)
    try:
        kp = keyframe_points(out / "flightlog")
        if kp:
            metrics.setdefault("vo", {})["keyframe_points"] = kp
    except OSError:
        pass
    mpath.write_text(json.dumps(metrics, indent=1))
    if args.json:
        print(json.dumps(metrics, indent=1))
    else:
        print(format_table(metrics))
    if interrupted:
        return 130
    ok = metrics.get("mission_complete") and metrics.get("waypoints_reached") == metrics.get("waypoints_total")
    return 0 if ok else 1


def main(argv=None) -> int:
    """``python -m sim.demo [demo options]``: the demo (as ``companion demo``); with ``--compare
    VARIANT ...`` the side-by-side runs of sim/compare.py, with ``--budget`` the error budget of
    sim/budget.py."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--budget" in argv:
        from sim.budget import main as budget_main
        return budget_main(argv)
    if "--compare" in argv:
        from sim.compare import main as compare_main
        return compare_main(argv)
    p = argparse.ArgumentParser(prog="python -m sim.demo", description="closed-loop SITL demo (as "
                                "`companion demo`); --compare VARIANT ... runs several settings side "
                                "by side (sim/compare.py), --budget the EKF / timing error budget "
                                "(sim/budget.py)")
    add_demo_arguments(p)
    return run_demo(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
