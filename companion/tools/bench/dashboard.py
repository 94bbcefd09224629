"""companion bench dashboard: N vehicles publishing at H Hz into one `companion dashboard`, the
page open in headless chromium: update lag publish -> page, the server's CPU and RSS over time.

Setup (all real, on 127.0.0.1): the dashboard server in its own process (`companion dashboard`);
N vehicles = N Telemetry objects of the on-board service (companion.service.telemetry, real Zenoh
sessions, CongestionControl.DROP) in this process publishing ``vo`` at H Hz (~0.7 kB each, fields
as the service fills them, moving on circles), ``status`` at 1 Hz and ``sim/truth`` at 10 Hz; the
page in Debian's chromium (Playwright).

* **lag publish -> page**: for the newest ``vo`` of each vehicle drawn in a redraw of the page,
  page clock - the message's ``wall`` (same machine, same clock). The page redraws at most 10
  times a second, so ~50 ms of it is that cadence by design.
* **baseline (same run)**: the same messages' lag publish -> a plain Zenoh subscriber in this
  process (the floor: transport + JSON); the page's lag is reported against it.
* **server CPU / RSS**: the dashboard process's CPU time (utime + stime) per second and VmRSS,
  sampled every second; "flat" = the last third's mean against the first third's, and the RSS
  slope in MiB per minute, measured after a warm-up that fills the server's bounded history
  (``--history`` messages per vehicle; the RSS when the page opened is reported too).
"""
from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time

from companion.tools.bench.common import environment, free_port, table


def add_arguments(p):
    p.add_argument("--vehicles", type=int, default=5)
    p.add_argument("--hz", type=float, default=30.0, help="vo messages per vehicle per second")
    p.add_argument("--seconds", type=float, default=20.0,
                   help="measurement time after a 5 s warm-up (the issue's figure: 60)")
    p.add_argument("--history", type=int, default=600,
                   help="the dashboard's --history (vo messages kept per vehicle); the warm-up "
                        "lasts until it is full (5 s + history / hz), so that flat RSS means no leak")
    p.add_argument("--screenshot", metavar="PNG", help="also save the page at the end")


def _proc(pid: int) -> tuple[float, float]:
    """(CPU seconds, RSS MiB) of a process (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        st = f.read().rsplit(")", 1)[1].split()
    cpu = (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")
    rss = 0.0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
    return cpu, rss


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.processor() or "?"


def _pct(xs, q):
    if not xs:
        return math.nan
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q / 100 * len(xs)))]


def _publishers(tels, hz, stop, sent):
    """One thread: every vehicle's vo at hz, status at 1 Hz, truth at 10 Hz."""
    from companion.service.telemetry import encode_doc
    period = 1.0 / hz
    t0 = time.monotonic()
    k = 0
    truth_pubs = [t.session.declare_publisher(f"companion/{t.vehicle}/sim/truth") for t in tels]
    while not stop.is_set():
        t_next = t0 + k * period
        dt = t_next - time.monotonic()
        if dt > 0:
            time.sleep(dt)
        t = k * period
        for i, tel in enumerate(tels):
            a = 0.05 * t + i
            pos = [15 * math.cos(a) + 40 * i, 15 * math.sin(a), -20.0 - i]
            tel.publish(time.monotonic() + 1e6 * k, dict(
                t=t, t_ap=t, seq=k, wire_seq=k, t_frame=t, status="ok", pos=pos, yaw=a,
                sigma=[0.31, 0.29, 0.5], features=900 + (k % 300), threshold=312.5, inliers=250,
                keyframe=k % 10 == 0, reset=0, sent="vpe", fps=hz, dropped=0, vo_ms=14.2,
                latency_ms=21.0, latency_from="capture", link=True, att=[0.01, -0.02, a],
                alt=dict(source="DISTANCE_SENSOR", value=20.0 + i), ap_pos=[pos[0] + 0.2, pos[1], pos[2]],
                ap_t=t, clock="timesync", lockstep=False, mode="ours/klt/in-frame/ATTITUDE",
                band=[700, 1300]))
            sent[0] += 1
            if k % max(1, int(hz / 10)) == 0:
                truth_pubs[i].put(encode_doc(tel.vehicle, dict(t=t, pos=[pos[0] + 0.3, pos[1] - 0.2, pos[2]],
                                                               vel=[0, 0, 0], att=[0, 0, a])))
            if k % max(1, int(hz)) == 0:
                tel.status(dict(t=t, version="bench", uptime_s=t, config="bench", cpu_pct=0.0, rss_mb=0.0))
        k += 1
    for p in truth_pubs:
        p.undeclare()


def run(args) -> dict:
    from companion.io.zenoh_session import open_session
    from companion.service.telemetry import Telemetry
    from companion.tools.dashboard.browser import find_chromium, open_page
    if find_chromium() is None:
        why = "needs chromium (apt-get install chromium; `make test` installs it as root)"
        print(f"companion bench dashboard: skipped: {why}", file=sys.stderr)
        return dict(skipped=why, args=vars(args), environment=environment())
    zport, hport = free_port(), free_port()
    dash = subprocess.Popen([sys.executable, "-m", "companion.cli", "dashboard",
                             "--listen", f"tcp/127.0.0.1:{zport}", "--http", f"127.0.0.1:{hport}",
                             "--history", str(args.history)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    line = dash.stderr.readline()
    if "http://" not in line:
        raise SystemExit(f"companion bench dashboard: the dashboard did not start: {line}{dash.stderr.read()}")
    threading.Thread(target=lambda: [None for _ in dash.stderr], daemon=True).start()
    url = f"http://127.0.0.1:{hport}/"
    ep = [f"tcp/127.0.0.1:{zport}"]
    # the baseline subscriber listens like the dashboard; the vehicles connect to both (Zenoh
    # peers do not relay for each other here)
    blisten = f"tcp/127.0.0.1:{free_port()}"
    base = open_session([blisten])
    base_lag: list[float] = []
    tels = [Telemetry(f"bench{i + 1}", connect=ep + [blisten], rate_hz=1e6) for i in range(args.vehicles)]
    base_sub = base.declare_subscriber("companion/*/vo", lambda s: base_lag.append(
        time.time() - json.loads(s.payload.to_bytes())["wall"]))
    stop = threading.Event()
    sent = [0]
    samples = []
    out = {}
    try:
        with open_page(url, 1400, 1000) as page:
            th = threading.Thread(target=_publishers, args=(tels, args.hz, stop, sent), daemon=True)
            th.start()
            t_end = time.monotonic() + 60
            while page.evaluate("dash.S.order.length") < args.vehicles:
                if time.monotonic() > t_end:
                    raise SystemExit("companion bench dashboard: the page did not show every vehicle")
                time.sleep(0.2)
            rss_open = _proc(dash.pid)[1]
            time.sleep(5.0 + args.history / args.hz)           # warm-up: the history fills
            page.evaluate("dash.S.lag.length = 0")
            base_lag.clear()
            n0, w0 = sent[0], time.monotonic()
            c_prev, _ = _proc(dash.pid)
            t_prev = time.monotonic()
            from tqdm import tqdm
            for _ in tqdm(range(int(args.seconds)), desc="bench dashboard", unit="s", file=sys.stderr):
                time.sleep(max(0.0, 1.0 - (time.monotonic() - t_prev)))
                c, rss = _proc(dash.pid)
                now = time.monotonic()
                samples.append(dict(t=now - w0, cpu_pct=100.0 * (c - c_prev) / (now - t_prev), rss_mb=rss))
                c_prev, t_prev = c, now
            wall = time.monotonic() - w0
            lag = page.evaluate("dash.S.lag.slice()")
            shown = page.evaluate("dash.S.order.map(n => dash.shown(n).points)")
            items, bad = page.evaluate("dash.S.items"), page.evaluate("dash.S.bad")
            busy = page.evaluate("({msg_ms: dash.S.msgMs, draw_ms: dash.S.drawMs, draws: dash.S.drawCalls})")
            if args.screenshot:
                page.screenshot(path=args.screenshot, full_page=True)
            out.update(page_errors=page.errors)
            stop.set()
            th.join(5)
    finally:
        stop.set()
        base_sub.undeclare()
        base.close()
        for t in tels:
            t.close()
        dash.terminate()
        try:
            dash.wait(10)
        except subprocess.TimeoutExpired:
            dash.kill()
    third = max(1, len(samples) // 3)
    cpu = [s["cpu_pct"] for s in samples]
    rss = [s["rss_mb"] for s in samples]
    slope = (rss[-1] - rss[0]) / max(1e-9, samples[-1]["t"] - samples[0]["t"]) * 60 if len(rss) > 1 else math.nan
    lag_ms, base_ms = [1e3 * x for x in lag], [1e3 * x for x in base_lag]
    rows = [
        dict(path="Zenoh subscriber (baseline)", messages=len(base_ms), p50_ms=_pct(base_ms, 50),
             p95_ms=_pct(base_ms, 95), max_ms=max(base_ms) if base_ms else math.nan, p95_vs_base=1.0),
        dict(path="page (publish -> drawn)", messages=len(lag_ms), p50_ms=_pct(lag_ms, 50),
             p95_ms=_pct(lag_ms, 95), max_ms=max(lag_ms) if lag_ms else math.nan,
             p95_vs_base=_pct(lag_ms, 95) / _pct(base_ms, 95) if base_ms else math.nan),
    ]
    server = dict(rss_mb_page_open=rss_open, cpu_pct_mean=statistics.fmean(cpu), cpu_pct_first_third=statistics.fmean(cpu[:third]),
                  cpu_pct_last_third=statistics.fmean(cpu[-third:]), rss_mb_start=rss[0], rss_mb_end=rss[-1],
                  rss_mb_max=max(rss), rss_slope_mb_per_min=slope)
    print(table(rows, ["path", "messages", "p50_ms", "p95_ms", "max_ms", "p95_vs_base"],
                f"dashboard: {args.vehicles} vehicles x {args.hz:g} Hz for {args.seconds:g} s "
                f"({(sent[0] - n0) / wall:.0f} vo/s published)"))
    print(table([dict(server="companion dashboard", **{k: v for k, v in server.items()})],
                ["server"] + list(server), "server process (sampled every 1 s)"))
    return dict(rows=rows, server=server, samples=samples, published_per_s=(sent[0] - n0) / wall,
                page=dict(items=items, page_errors_counted=bad, points_per_vehicle=shown, busy=busy, **out),
                args=vars(args), environment=dict(environment(), cpu_model=_cpu_model(),
                                                  load_avg=os.getloadavg()))
