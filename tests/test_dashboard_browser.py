"""`companion dashboard` end to end in a real headless browser (Debian's chromium driven by
Playwright; never Playwright's own browser download): two short SITL flights (JSBSim + the
stand-in autopilot + `companion run` with telemetry and frames on, lockstep) as vehicles uav1
and uav2 into one dashboard on one Zenoh session; the page's plots are read back and compared
with what the vehicles published; then malformed payloads, an unknown schema version and the
vehicles stopping must show as error rows / stale or gone markers without breaking the page or
the server; finally a flight log replayed with the time slider. A screenshot of the live page is
saved (tmp dir, and out/test-artifacts/dashboard.png).

`make test` installs chromium where it is missing (apt, as root); the test skips with the reason
only where no chromium can be found."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("jsbsim")
pytest.importorskip("starlette")
pytest.importorskip("uvicorn")
pytest.importorskip("playwright")
from companion.tools.dashboard.browser import find_chromium, open_page  # noqa: E402

if find_chromium() is None:
    pytest.skip("no chromium on this machine (apt-get install chromium; `make test` does it as root)",
                allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
ARTIFACTS = ROOT / "out" / "test-artifacts"


def free_port(kind=socket.SOCK_STREAM):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def stop(p, sig=signal.SIGTERM, wait=15.0):
    if p.poll() is None:
        os.kill(p.pid, sig)
        try:
            p.wait(wait)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5)
    return p.returncode


def start_dashboard(tmp, *args):
    port = free_port()
    log = open(tmp / f"dashboard-{port}.log", "w")
    p = subprocess.Popen([PY, "-m", "companion.cli", "dashboard", "--http", f"127.0.0.1:{port}",
                          "--stale-s", "2", *args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
    url = f"http://127.0.0.1:{port}/"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        try:
            with urllib.request.urlopen(url + "state", timeout=2) as r:
                return p, url, json.loads(r.read())
        except OSError:
            if p.poll() is not None:
                raise AssertionError((tmp / f"dashboard-{port}.log").read_text())
            time.sleep(0.2)
    raise AssertionError("the dashboard did not answer")


def server_state(url):
    with urllib.request.urlopen(url + "state", timeout=5) as r:
        return json.loads(r.read())


def start_vehicle(tmp, name, dash_ep):
    """`python -m sim` + `companion run` for one vehicle; both connect to the dashboard."""
    pm, pz, pt = free_port(socket.SOCK_DGRAM), free_port(), free_port()
    slog = open(tmp / f"sim-{name}.log", "w")
    sim = subprocess.Popen([PY, "-m", "sim", "--mavlink-port", str(pm), "--zenoh-port", str(pz),
                            "--vehicle", name, "--fps", "10", "--mission", "short", "--seconds", "60",
                            "--out", str(tmp / f"out-{name}"), "--seed", name[-1]],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=slog, start_new_session=True)
    clog = open(tmp / f"companion-{name}.log", "w")
    comp = subprocess.Popen([PY, "-m", "companion.cli", "run", "--mavlink", f"udpout:127.0.0.1:{pm}",
                             "--frames", f"zenoh:companion/{name}/camera/down",
                             "--zenoh-connect", f"tcp/127.0.0.1:{pz}", "--lockstep", "--telemetry",
                             "--set", f"telemetry.vehicle={name}",
                             "--set", f'telemetry.listen=["tcp/127.0.0.1:{pt}"]',
                             "--set", "telemetry.frame_hz=2",
                             "--log-dir", str(tmp / f"log-{name}")],
                            cwd=ROOT, stdout=clog, stderr=subprocess.STDOUT, start_new_session=True)
    return sim, comp, [f"tcp/127.0.0.1:{pz}", f"tcp/127.0.0.1:{pt}"]


def wait_page(page, cond_js, timeout_s=240.0, what=""):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if page.evaluate(cond_js):
            return
        page.wait_for_timeout(250)
    raise AssertionError(f"page never showed {what or cond_js}")


def test_two_sitl_vehicles_live_then_bad_input_then_gone(tmp_path):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    from companion.io.zenoh_session import open_session
    dash_port = free_port()
    vehicles = {}
    for name in ("uav1", "uav2"):
        vehicles[name] = start_vehicle(tmp_path, name, f"tcp/127.0.0.1:{dash_port}")
    connect = [ep for v in vehicles.values() for ep in v[2]]
    dash, url, _ = start_dashboard(tmp_path, "--listen", f"tcp/127.0.0.1:{dash_port}",
                                   *[a for ep in connect for a in ("--connect", ep)])
    # what the vehicles publish, seen by a session of our own connected to them (and to the
    # dashboard, which gets the bad input from it later: Zenoh peers do not relay here)
    sess = open_session(["tcp/127.0.0.1:0"], connect + [f"tcp/127.0.0.1:{dash_port}"])
    last: dict = {}

    def on_vo(s):
        try:
            last[str(s.key_expr).split("/")[1]] = json.loads(s.payload.to_bytes())
        except ValueError:
            pass                                # our own bad input below
    sub = sess.declare_subscriber("companion/*/vo", on_vo)
    try:
        with open_page(url, 1400, 1100) as page:
            # (the top view's positions lag the results -- a result without a position, e.g.
            # before tracking starts after take-off, adds none: wait for them too, not just
            # assert; on a slow machine the assert below came 3-13 positions short)
            wait_page(page, """(() => { const a = dash.shown('uav1'), b = dash.shown('uav2');
                return a && b && a.points > 30 && b.points > 30 && a.topTruth > 10 && b.topTruth > 10
                       && a.topPoints > 30 && b.topPoints > 30
                       && a.err != null && a.frameLoaded && a.map; })()""",
                      what="both vehicles with 30 results and 30 positions, truth, error, a frame "
                           "and the map")
            page.wait_for_timeout(500)
            page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
            shutil.copy(tmp_path / "dashboard.png", ARTIFACTS / "dashboard.png")
            a1 = page.evaluate("dash.shown('uav1')")
            # plots update: more points a moment later (the flights go on)
            wait_page(page, f"dash.shown('uav1').points > {a1['points']}", 60, "new points")
            for name in ("uav1", "uav2"):
                s = page.evaluate(f"dash.shown('{name}')")
                assert s["bandMin"] == 700 and s["bandMax"] == 1300
                assert s["features"] > 50 and s["inliers"] > 10 and s["threshold"] is not None
                assert 0 < s["alt"] < 30 and 0 < s["altSource"] < 30 and 0 <= s["truthAlt"] < 30
                assert s["err"] < 3.0 and s["sigma"] > 0
                assert s["topPoints"] > 30 and s["topTruth"] > 10
                assert s["fps"] > 0 and s["events"] > 0
                assert name in s["rowText"] and "live" in s["rowText"]
            tops = {t["label"]: t["n"] for t in page.evaluate("dash.topSeries()")}
            assert tops["uav1 estimate"] > 30 and tops["uav2 estimate"] > 30          # two tracks
            assert tops["uav1 truth"] > 10 and tops["uav2 truth"] > 10
            # the flights end: the page's last values are the last ones published
            for name in ("uav1", "uav2"):
                sim, comp, _ = vehicles[name]
                assert sim.wait(300) == 0, (tmp_path / f"sim-{name}.log").read_text()[-2000:]
            page.wait_for_timeout(1500)
            for name in ("uav1", "uav2"):
                s, d = page.evaluate(f"dash.shown('{name}')"), last[name]
                assert s["features"] == d["features"] and s["inliers"] == d["inliers"]
                if d.get("pos"):
                    assert s["alt"] == pytest.approx(-d["pos"][2])
                assert s["topAutopilot"] > 10          # LOCAL_POSITION_NED from the stand-in
            # bad input: never crashes the page or the server, shown as error rows
            bad = sess.declare_publisher("companion/uav1/vo")
            bad.put(b"this is not json")
            bad.put(json.dumps({"v": 99, "vehicle": "uav1", "t": 1.0, "status": "ok"}).encode())
            bad.put(json.dumps({"v": 1, "vehicle": "uav1", "t": 1.0, "status": "ok", "pos": "north"}).encode())
            sess.put("companion/uavX/status", b"[1, 2, 3]")
            sess.put("garbage/key", b"\x00\x01")
            wait_page(page, """(() => { const e = dash.shown('uav1').errors.join(' | ');
                return e.includes('not JSON') && e.includes('v=99') && e.includes("'pos'")
                       && dash.shown('uavX') && dash.shown('uavX').errors.length == 1; })()""",
                      60, "the three error rows and the fourth vehicle's")
            assert server_state(url)["stats"]["errors"] >= 4
            assert page.errors == [] and page.evaluate("dash.S.bad") == 0
            # the companions stop: their liveliness tokens go, the page marks them
            for name in ("uav1", "uav2"):
                stop(vehicles[name][1])
            wait_page(page, "dash.shown('uav1').gone && dash.shown('uav2').gone", 60, "GONE markers")
            wait_page(page, "dash.shown('uavX').stale", 30, "a stale marker")
            assert "GONE" in page.evaluate("dash.shown('uav1').rowText")
            page.screenshot(path=str(ARTIFACTS / "dashboard-gone.png"), full_page=True)
            assert page.errors == []
        assert dash.poll() is None                 # the server survived all of it
    finally:
        sub.undeclare()
        sess.close()
        for sim, comp, _ in vehicles.values():
            stop(sim, signal.SIGINT)
            stop(comp)
        stop(dash, signal.SIGINT)
    # the flight log of uav1 in --replay: the slider scrubs through it
    dash2, url2, st = start_dashboard(tmp_path, "--replay", str(tmp_path / "log-uav1"))
    try:
        assert st["hello"]["mode"] == "replay" and st["hello"]["replay"]["items"] > 30
        with open_page(url2, 1400, 900) as page:
            wait_page(page, "dash.shown('uav1') && dash.shown('uav1').points > 30", 60, "the replay")
            n_all = page.evaluate("dash.shown('uav1').points")
            page.fill("#slider", "300")
            page.dispatch_event("#slider", "input")
            wait_page(page, f"dash.shown('uav1').points < {n_all}", 10, "the slider's cut")
            n_cut = page.evaluate("dash.shown('uav1').points")
            assert 0.1 * n_all < n_cut < 0.6 * n_all
            page.click("#play")
            wait_page(page, f"dash.shown('uav1').points > {n_cut}", 30, "playing on")
            assert page.errors == []
    finally:
        stop(dash2, signal.SIGINT)
