"""The on-board service against a real MAVLink peer on 127.0.0.1 (tests/test_service_peer.py):
the wiring of its parts, end to end over real sockets.

The VO here is a stand-in estimator defined in this file (tests only): its position is a known
function of the capture time, so what reaches the wire can be checked exactly (time base, units,
frames, covariance, reset_counter). The output rules themselves (covariance, lost, inflate,
jumps, landed hold, fill) are tested as the pure unit they are in tests/test_output.py; the
MAVLink encoding in tests/test_mavlink_out.py. The real VO's closed loop is tested by the SITL.
"""
from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from companion.config import Config
from companion.service import Service
from companion.core.types import Estimate, Status
from tests.test_service_peer import M, Peer

T0 = time.monotonic()
NAN3 = np.full(3, np.nan)


def cov_diag(sx, sy, sz, sa=0.02):
    c = np.zeros(21)
    c[0], c[6], c[11] = sx * sx, sy * sy, sz * sz
    c[15] = c[18] = c[20] = sa * sa
    return c


class StandIn:
    """Stand-in for companion.core.odometry.VisualOdometry (tests only). x = t - T0 (so the capture
    time can be read back from the position), y = 2, z = -altitude, yaw 0.5.
    ``script(t) -> dict`` may override status / position / covariance / reset_counter."""

    def __init__(self, script=None):
        self.script = script or (lambda t: {})
        self.calls = []

    def process(self, frame, t, attitude, altitude):
        self.calls.append((t, attitude, altitude, frame.shape))
        if attitude is None:
            return Estimate(t, NAN3, math.nan, np.full(21, np.nan), Status.NO_ATTITUDE)
        assert all(math.isfinite(v) for v in (attitude.roll, attitude.pitch, attitude.yaw))
        if not (math.isfinite(altitude) and altitude > 0):
            return Estimate(t, NAN3, math.nan, np.full(21, np.nan), Status.BAD_ALTITUDE)
        d = dict(status=Status.OK, position=np.array([t - T0, 2.0, -altitude]),
                 covariance=cov_diag(0.3, 0.3, 0.4), reset_counter=0, velocity=np.array([1.0, 0, 0]))
        d.update(self.script(t))
        return Estimate(t, d["position"], 0.5, d["covariance"], d["status"], features=800,
                        threshold=400.0, inliers=300, inlier_ratio=0.8,
                        reset_counter=d["reset_counter"], velocity=d["velocity"])


def make_cfg(peer, **sections):
    base = dict(mavlink={"url": f"udpout:127.0.0.1:{peer.port}", "timesync_hz": 10.0},
                camera={"width": 64, "height": 48}, output={"fill": "none"})
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return Config().replace(**base)


def run_service(cfg, estimator, during, frames="synthetic:64x48@30", **kw):
    async def main():
        svc = Service(cfg, estimator=estimator, frames=frames, **kw)
        stop = asyncio.Event()
        task = asyncio.create_task(svc.run(stop))
        try:
            await during(svc)
        finally:
            stop.set()
            await asyncio.wait_for(task, 5.0)
        return svc
    return asyncio.run(main())


def until(cond, timeout=60.0, settle=0.2):
    """``during`` that waits (bounded, generous: a busy machine is slow) until ``cond(svc)``,
    then ``settle`` seconds for the messages on their way. Counts are asserted this way, never
    as "at least N in T seconds"."""
    async def during(svc):
        t_end = time.monotonic() + timeout
        while not cond(svc) and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        await asyncio.sleep(settle)
    return during


def n_msgs(peer, name):
    return len(peer.msgs(name))


def test_streams_timesync_and_estimates_on_the_wire():
    peer = Peer(boot_age=123.456)
    est = StandIn()
    try:
        svc = run_service(make_cfg(peer), est,
                          until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") > 40))
        # stream requests: ATTITUDE >= 50 Hz and DISTANCE_SENSOR, to the autopilot found
        reqs = {int(m.param1): m.param2 for m in peer.msgs("COMMAND_LONG")
                if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert reqs[M.MAVLINK_MSG_ID_ATTITUDE] <= 20000
        assert M.MAVLINK_MSG_ID_DISTANCE_SENSOR in reqs
        assert all(m.target_system == 1 and m.target_component == 1 for m in peer.msgs("COMMAND_LONG"))
        # heartbeat as an onboard controller, component 197, the autopilot's system id
        hb = peer.msgs("HEARTBEAT")
        assert hb and hb[0].type == M.MAV_TYPE_ONBOARD_CONTROLLER
        assert {(m.get_srcSystem(), m.get_srcComponent()) for m in hb} == {(1, 197)}
        # TIMESYNC: offset within 1 ms of the truth (peer boot0)
        assert svc.clock.source == "timesync"
        assert abs(svc.clock.offset() - peer.boot0) < 1e-3, (svc.clock.offset() - peer.boot0)
        # estimates: fields, units, frames, time base (autopilot boot time for ArduPilot)
        vpe = peer.timed("VISION_POSITION_ESTIMATE")
        assert len(vpe) > 40
        # time base of each estimate: the peer and the service share one process (GIL), so one
        # early estimate, stamped while the filter had few TIMESYNC samples, may be a little
        # further off than the settled offset asserted above: median 0.5 ms, none beyond 2 ms
        tb_err = [abs(m.usec / 1e6 - (T0 + m.x - peer.boot0)) for _, m in vpe]
        assert float(np.median(tb_err)) < 5e-4 and max(tb_err) < 2e-3, (np.median(tb_err), max(tb_err))
        for t_recv, m in vpe:
            t_capture = T0 + m.x                           # the stand-in's x encodes its t
            assert t_recv >= t_capture        # after capture (how soon: `companion bench service`)
            r, p, _ = peer.attitude(m.usec / 1e6)
            # cm -> m, NED; the 20 m slant range de-tilted to a height (range_tilt_correction)
            assert m.y == pytest.approx(2.0)
            assert m.z == pytest.approx(-20.0 * math.cos(r) * math.cos(p), abs=2e-3)
            assert m.z > -20.0 + 1e-4 or abs(r) + abs(p) < 3e-3
            assert m.roll == pytest.approx(r, abs=2e-3) and m.pitch == pytest.approx(p, abs=2e-3)
            assert m.yaw == pytest.approx(0.5)
            assert m.covariance[0] == pytest.approx(0.09, rel=1e-5)
            assert m.covariance[11] == pytest.approx(0.16, rel=1e-5)
            assert m.reset_counter == 0
        usecs = [m.usec for _, m in vpe]
        assert usecs == sorted(usecs)
        # the stand-in got the altitude in metres and the attitude at the frame time
        # (the first DISTANCE_SENSOR waits for a second one to confirm it: NaN for the first
        # frame or two with an attitude, then always the height)
        calls = [(a, alt) for _, a, alt, _ in est.calls if a is not None]
        n0 = next(i for i, (_, alt) in enumerate(calls) if math.isfinite(alt))
        assert n0 <= 3 and all(not math.isfinite(alt) for _, alt in calls[:n0])
        assert all(alt == pytest.approx(20.0 * math.cos(a.roll) * math.cos(a.pitch))
                   for a, alt in calls[n0:])
        assert est.calls[-1][3] == (48, 64)
        # the output policy's STATUSTEXT reached the wire (the first tracked estimate)
        assert "companion: VO tracking" in [m.text for m in peer.msgs("STATUSTEXT")]
    finally:
        peer.close()


def test_px4_time_base_is_companion_clock_and_timesync_answered():
    peer = Peer()
    try:
        async def during(svc):
            await until(lambda svc: svc.autopilot.target_found)(svc)      # it listens to us now
            peer.send(M.MAVLink_timesync_message(0, 777))
            await until(lambda svc: any(m.ts1 == 777 for m in peer.msgs("TIMESYNC"))
                        and n_msgs(peer, "VISION_POSITION_ESTIMATE") > 0)(svc)
        svc = run_service(make_cfg(peer, mavlink={"autopilot": "px4"}), StandIn(), during)
        assert svc.time_base == "companion"
        answers = [m for m in peer.msgs("TIMESYNC") if m.ts1 == 777]
        assert len(answers) == 1 and abs(answers[0].tc1 / 1e9 - time.monotonic()) < 5.0
        vpe = peer.timed("VISION_POSITION_ESTIMATE")
        assert vpe
        for t_recv, m in vpe:                           # usec = companion monotonic capture time
            # x travels as float32: allow its rounding (grows with the time since T0)
            assert abs(m.usec / 1e6 - (T0 + m.x)) < 1e-5 + float(np.spacing(np.float32(m.x)))
    finally:
        peer.close()


def test_bad_input_garbage_other_systems_nan_attitude_nan_covariance():
    rng = np.random.default_rng(3)
    other = M.MAVLink(None, srcSystem=2, srcComponent=1)

    def script(t):
        return dict(covariance=np.full(21, np.nan)) if int((t - T0) * 10) % 2 else {}

    async def during(svc):
        for _ in range(60):                      # "the first autopilot heard" is system 1 here
            if svc.autopilot.target_found:
                break
            await asyncio.sleep(0.05)
        for i in range(40):
            peer.send_raw(bytes(rng.integers(0, 256, 60, dtype=np.uint8)))          # garbage
            peer.send_raw(b"\xfd\x10" + bytes(rng.integers(0, 256, 20, dtype=np.uint8)))
            peer.send(M.MAVLink_attitude_message(int(peer.tb() * 1000), 1.0, 1.0, 1.0, 0, 0, 0), other)
            peer.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 4, 3), other)
            peer.send(M.MAVLink_attitude_message(int(peer.tb() * 1000) + 1, math.nan, 0.0, 0.0, 0, 0, 0))
            await asyncio.sleep(0.05)
        n0 = n_msgs(peer, "VISION_POSITION_ESTIMATE")        # kept running after the garbage:
        await until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") > n0 + 10
                    and svc.stats["cov_replaced"] > 0)(svc)
    peer = Peer()
    est = StandIn(script)
    try:
        svc = run_service(make_cfg(peer), est, during)
        assert svc.link.stats["rx_bad"] > 10
        assert svc.stats["other_systems"] >= 40
        assert svc.stats["att_rejected"] >= 35   # (the first may come before the autopilot is found)
        assert svc.autopilot.target == (1, 1)
        vpe = peer.msgs("VISION_POSITION_ESTIMATE")
        assert len(vpe) > 10
        for m in vpe:
            assert all(math.isfinite(c) for c in m.covariance)  # never NaN on the wire
            assert abs(m.roll) < 0.1 and abs(m.pitch) < 0.1    # never system 2's attitude
        assert svc.stats["cov_replaced"] > 0
        replaced = [m for m in vpe if m.covariance[0] > 1.0]
        # fallback: 2 m floor + (20 m * 1.5 deg)^2
        want = 2.0 ** 2 + (20.0 * math.radians(1.5)) ** 2
        assert replaced and all(m.covariance[0] == pytest.approx(want, rel=1e-4) for m in replaced)
    finally:
        peer.close()


def test_configured_target_system_ignores_an_autopilot_that_speaks_first():
    other = M.MAVLink(None, srcSystem=2, srcComponent=1)

    async def during(svc):
        for _ in range(30):
            peer.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 4, 3), other)
            peer.send(M.MAVLink_attitude_message(int(peer.tb() * 1000), 1.0, 1.0, 1.0, 0, 0, 0), other)
            await asyncio.sleep(0.05)
    peer = Peer()
    try:
        svc = run_service(make_cfg(peer, mavlink={"target_system": 1}), StandIn(), during)
        assert svc.autopilot.target == (1, 1)
        vpe = peer.msgs("VISION_POSITION_ESTIMATE")
        assert vpe and all(abs(m.roll) < 0.1 for m in vpe)
        assert all(m.target_system == 1 for m in peer.msgs("COMMAND_LONG"))
    finally:
        peer.close()


def test_signing_on_refuses_unsigned_and_signs_everything(tmp_path):
    key = bytes(range(32))
    kf = tmp_path / "key.bin"
    kf.write_bytes(key)
    peer = Peer(key=key)                              # signed autopilot: works
    try:
        svc = run_service(make_cfg(peer, mavlink={"signing_key": str(kf)}), StandIn(),
                          until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") > 20
                                and peer.mav.signing.goodsig_count > 20))
        assert len(peer.msgs("VISION_POSITION_ESTIMATE")) > 20
        assert peer.mav.signing.goodsig_count > 20 and peer.mav.signing.badsig_count == 0
        assert svc.link.stats["rx_rejected_signing"] == 0
    finally:
        peer.close()
    peer = Peer(key=None)                             # unsigned autopilot: refused
    try:
        svc = run_service(make_cfg(peer, mavlink={"signing_key": str(kf)}), StandIn(),
                          until(lambda svc: svc.link is not None and svc.link.stats["rx_rejected_signing"] > 20))
        assert svc.link.stats["rx_rejected_signing"] > 20
        assert not svc.autopilot.target_found and len(svc.attitude.buffer) == 0
        assert not peer.msgs("VISION_POSITION_ESTIMATE")
    finally:
        peer.close()
    peer = Peer(key=None)                             # signing off: unsigned works
    try:
        svc = run_service(make_cfg(peer), StandIn(),
                          until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") > 0))
        assert svc.autopilot.target_found and peer.msgs("VISION_POSITION_ESTIMATE")
    finally:
        peer.close()


def test_autopilot_reboot_rerequests_streams_and_bumps_reset_counter():
    peer = Peer(boot_age=300.0)
    holder = {}

    async def during(svc):
        await until(lambda svc: n_msgs(peer, "COMMAND_LONG") > 0
                    and n_msgs(peer, "VISION_POSITION_ESTIMATE") > 0)(svc)
        n_req = len([m for m in peer.msgs("COMMAND_LONG")])
        holder["n_req"] = n_req
        await asyncio.get_running_loop().run_in_executor(None, peer.reboot, 5.0, 0.5)
        holder["boot0"] = peer.boot0

        def done(svc):
            if abs(svc.clock.offset() - peer.boot0) < 1e-3:
                holder["converged"] = True
            return (svc.stats["reboots"] >= 1 and n_msgs(peer, "COMMAND_LONG") > n_req
                    and any(m.usec / 1e6 < 100 for m in peer.msgs("VISION_POSITION_ESTIMATE"))
                    and abs(svc.clock.offset() - peer.boot0) < 1e-3)
        await until(done)(svc)
    try:
        svc = run_service(make_cfg(peer), StandIn(), during)
        assert svc.stats["reboots"] == 1
        assert len(peer.msgs("COMMAND_LONG")) > holder["n_req"]           # re-requested
        vpe = peer.msgs("VISION_POSITION_ESTIMATE")
        after = [m for m in vpe if m.usec / 1e6 < 100]                      # new boot time base
        assert after and {m.reset_counter for m in after} == {1}
        # the clock converged on the new boot to 1 ms; by the end of the run a later TIMESYNC
        # round trip stretched by a busy machine may have moved it by a few ms (2.9 ms seen at
        # load 18): still the new boot's time base (the old one was ~295 s away)
        assert holder.get("converged") and abs(svc.clock.offset() - holder["boot0"]) < 1.0
    finally:
        peer.close()


def test_heartbeat_loss_then_back_rerequests_streams_and_never_sends_stale_positions():
    peer = Peer()
    marks = {}

    async def during(svc):
        await until(lambda svc: n_msgs(peer, "COMMAND_LONG") > 0
                    and n_msgs(peer, "VISION_POSITION_ESTIMATE") > 0)(svc)
        marks["n_req"] = len(peer.msgs("COMMAND_LONG"))
        peer.mute = True                                   # autopilot silent (cable pulled)
        t_mute = time.monotonic()
        await until(lambda svc: svc.stats["link_lost"] >= 1)(svc)
        await asyncio.sleep(max(0.0, 2.0 - (time.monotonic() - t_mute)))   # silent >= 2 s
        marks["lost"] = svc.stats["link_lost"]
        marks["vpe_during"] = len(peer.msgs("VISION_POSITION_ESTIMATE"))
        peer.mute = False
        await until(lambda svc: n_msgs(peer, "COMMAND_LONG") > marks["n_req"]
                    and n_msgs(peer, "VISION_POSITION_ESTIMATE") > marks["vpe_during"] + 5)(svc)
    try:
        cfg = make_cfg(peer, mavlink={"timeout_s": 1.0})
        svc = run_service(cfg, StandIn(), during)
        assert marks["lost"] == 1, (marks, svc.stats)
        assert len(peer.msgs("COMMAND_LONG")) > marks["n_req"], (marks, svc.stats)  # re-requested when back
        # while the autopilot was silent its attitude went stale: no estimate can be made
        vpe = peer.timed("VISION_POSITION_ESTIMATE")
        assert len(vpe) > marks["vpe_during"], (marks, svc.stats)       # flowing again after
        usecs = [m.usec for _, m in vpe]
        gaps = np.diff(usecs) / 1e6
        assert gaps.max() > 1.5, (sorted(gaps)[-3:], marks)            # the silent period
    finally:
        peer.close()


def test_tcp_link_reconnects_after_the_peer_drops():
    peer = Peer(mode="tcp")

    marks = {}

    async def during(svc):
        await until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") > 0)(svc)
        await asyncio.get_running_loop().run_in_executor(None, peer.reboot, 150.0, 0.3)
        marks["back"] = time.monotonic()
        await until(lambda svc: svc.link.stats["reconnects"] >= 1 and any(
            t > marks["back"] for t, _ in peer.timed("VISION_POSITION_ESTIMATE")))(svc)
    try:
        cfg = make_cfg(peer, mavlink={"url": f"tcp:127.0.0.1:{peer.port}", "reconnect_min_s": 0.1})
        svc = run_service(cfg, StandIn(), during)
        assert svc.link.stats["reconnects"] >= 1
        late = peer.timed("VISION_POSITION_ESTIMATE")
        assert late and late[-1][0] > marks["back"]                # flowing again after it
    finally:
        peer.close()


def test_origin_resent_until_global_position_reported():
    peer = Peer(send_gpi=True)
    marks = {}

    async def during(svc):
        # wait (bounded) for at least 3 re-sends, so a slow start under load cannot fail it
        await until(lambda svc: n_msgs(peer, "SET_GPS_GLOBAL_ORIGIN") >= 3, settle=0.0)(svc)
        peer.gpi_lat = 473977420
        await until(lambda svc: svc.autopilot.origin_ok, settle=0.0)(svc)
        marks["n_ok"] = n_msgs(peer, "SET_GPS_GLOBAL_ORIGIN")
        await asyncio.sleep(1.2)                       # 4 resend intervals: none may come
    try:
        cfg = make_cfg(peer, mavlink={"origin": [47.397742, 8.545594, 488.0], "origin_interval_s": 0.3})
        svc = run_service(cfg, StandIn(), during, frames=None)
        o = peer.timed("SET_GPS_GLOBAL_ORIGIN")
        assert len(o) >= 3
        assert o[0][1].latitude == 473977420 and o[0][1].longitude == 85455940
        assert o[0][1].altitude == 488000 and o[0][1].target_system == 1
        assert svc.autopilot.origin_ok
        assert len(o) <= marks["n_ok"] + 1                   # stopped once lat != 0 (one in flight)
    finally:
        peer.close()


def test_camera_stall_and_wrong_size_are_reported_no_position_sent():
    from companion.service.frames import FrameSource

    class Scripted(FrameSource):
        kind = "scripted"

        def _run(self, stop):
            for i in range(200):
                if stop.is_set():
                    return
                t = time.monotonic()
                if i < 20:
                    img = np.zeros((48, 64), np.uint8)
                elif i < 40:
                    img = np.zeros((40, 64), np.uint8)   # wrong size
                else:
                    stop.wait(10)                        # camera stops
                    return
                self._emit(img, t, "local", t)
                stop.wait(1 / 30)
    peer = Peer()
    est = StandIn()
    try:
        cfg = make_cfg(peer, frames={"timeout_s": 0.5}, output={"statustext_interval_s": 0.0})
        src = Scripted("scripted", 64, 48)
        svc = run_service(cfg, est, until(lambda svc: src.stats["bad_size"] >= 20 and any(
            "camera stalled" in m.text for m in peer.msgs("STATUSTEXT"))), frames=src)
        assert src.stats["bad_size"] == 20
        assert all(shape == (48, 64) for *_, shape in est.calls)      # the VO never saw them
        texts = [m.text for m in peer.msgs("STATUSTEXT")]
        assert any("camera stalled" in t for t in texts)
        assert svc.link.stats["tx_msgs"] > 0 and peer.msgs("HEARTBEAT")  # still alive
        n_vpe = len(peer.msgs("VISION_POSITION_ESTIMATE"))
        assert n_vpe <= 20
    finally:
        peer.close()


def test_real_vo_end_to_end_positions_on_the_wire():
    """The real VO (companion.core.odometry.VisualOdometry) inside the service: frames of a textured
    plane passing below at 3 m/s north, 20 m up, level; the estimates on the wire follow. The
    keyframes made due are built by the service after each estimate went out, before the next
    frame (VisualOdometry.finish), never left for the next process()."""
    vo_mod = pytest.importorskip("companion.core.odometry")
    from companion.core.geometry import Camera
    from companion.core.odometry.synthetic import PlanarWorld, procedural_texture
    from companion.service.frames import FrameSource
    from companion.core.types import Attitude
    w, h, fps, v = 320, 240, 15.0, 3.0
    cam = Camera(w, h, 250.0, 250.0, (w - 1) / 2, (h - 1) / 2)
    world = PlanarWorld(procedural_texture(1024, seed=5), m_per_px=0.1)
    first = {}

    class Plane(FrameSource):
        kind = "plane"

        def _run(self, stop):
            i = 0
            while not stop.is_set() and i < 200:
                t = time.monotonic()
                first.setdefault("t", t)
                img = world.render(cam, (v * (t - first["t"]) - 15.0, 0.0, -20.0), Attitude(0, 0, 0.0))
                self._emit(img, t, "local", t)
                i += 1
                stop.wait(1 / fps)
    peer = Peer(attitude=lambda tb: (0.0, 0.0, 0.0))
    try:
        cfg = make_cfg(peer, camera={"width": w, "height": h, "fx": 250.0, "fy": 250.0,
                                     "cx": (w - 1) / 2, "cy": (h - 1) / 2})
        cfg = cfg.replace(odometry={"keyframe": {"policy": "fixed", "fixed_step": 4}})

        class VO(vo_mod.VisualOdometry):
            """Records whether a keyframe made due was built by the service after the estimate
            (finish) before the next frame came (process never finds one waiting)."""
            waiting = built = due = 0

            def process(self, *a):
                self.waiting += self.pending
                e = super().process(*a)
                self.due += bool(e.keyframe and e.status.has_position and self.pending)
                return e

            def finish(self):
                self.built += self.pending
                return super().finish()

        vo = VO(cfg)
        svc = run_service(cfg, vo, until(lambda svc: n_msgs(peer, "VISION_POSITION_ESTIMATE") >= 14),
                          frames=Plane("plane", w, h))
        assert vo.due >= 2 and vo.built >= vo.due - 1 and vo.waiting == 0, (vo.due, vo.built)
        assert len(svc.pipeline.keyframe_times) >= 1
        vpe = peer.msgs("VISION_POSITION_ESTIMATE")
        assert len(vpe) >= 10, svc.stats
        x0 = vpe[0].x
        for m in vpe[1:]:
            t_local = m.usec / 1e6 + peer.boot0
            truth = v * (t_local - first["t"])
            moved = m.x - x0 + v * (svc.clock.to_local(vpe[0].usec / 1e6) - first["t"])
            assert moved == pytest.approx(truth, abs=0.05 + 0.03 * truth)
            assert abs(m.y) < 0.2 and m.z == pytest.approx(-20.0, abs=0.3)
            assert 0 < m.covariance[0] < 25 and math.isfinite(m.covariance[6])
    finally:
        peer.close()


def test_slow_vo_does_not_stall_mavlink():
    """A VO that is stuck on a frame runs in the worker thread: heartbeats, TIMESYNC and our
    answers keep flowing meanwhile; frames in between are dropped (latest-frame policy), counted.
    (The VO blocks on an event rather than sleeping a fixed time, so this holds on a slow machine.)"""
    import threading
    release = threading.Event()
    held = {}

    class Stuck(StandIn):
        def process(self, frame, t, attitude, altitude):
            if attitude is not None and not release.is_set():
                held.setdefault("hb", None)
                release.wait(60.0)                 # stuck until the test has seen enough
            return super().process(frame, t, attitude, altitude)

    peer = Peer()

    async def during(svc):
        await until(lambda svc: svc.autopilot.target_found and "hb" in held)(svc)
        assert svc.autopilot.target_found and "hb" in held   # the VO is now stuck on a frame
        hb0, p0 = n_msgs(peer, "HEARTBEAT"), svc.stats["frames_processed"]
        for i in range(10):                                    # autopilot TIMESYNC requests
            peer.send(M.MAVLink_timesync_message(0, 1000 + i))
            await asyncio.sleep(0.05)
        await until(lambda svc: {1000 + i for i in range(10)} <= {
            m.ts1 for m in peer.msgs("TIMESYNC") if m.tc1 != 0}
            and n_msgs(peer, "HEARTBEAT") >= hb0 + 3 and svc.source.slot.dropped > 10, settle=0.0)(svc)
        held["processed"] = svc.stats["frames_processed"] - p0
        held["hb"] = n_msgs(peer, "HEARTBEAT") - hb0
        release.set()
        p1 = svc.stats["frames_processed"]
        await until(lambda svc: svc.stats["frames_processed"] >= p1 + 3)(svc)
    try:
        svc = run_service(make_cfg(peer, mavlink={"heartbeat_hz": 5.0}), Stuck(), during)
        release.set()
        answered = {m.ts1 for m in peer.msgs("TIMESYNC") if m.tc1 != 0}
        assert {1000 + i for i in range(10)} <= answered       # answered while the VO was stuck
        assert held["hb"] >= 3 and held["processed"] == 0     # heartbeats too, nothing processed
        assert svc.source.slot.dropped > 10                    # frames came and were replaced
        assert svc.stats["frames_processed"] >= 3 + held["processed"]   # goes on once released
    finally:
        release.set()
        peer.close()


def test_landed_hold_wiring_disarmed_then_flying():
    """The autopilot's HEARTBEAT says disarmed: the held pose (the origin, ATTITUDE's yaw) goes
    out with [output] landed_sigma_m; EXTENDED_SYS_STATE is asked for at 1 Hz; armed and in the
    air, the VO's estimates. (The rules themselves: tests/test_output.py.)"""
    peer = Peer(armed=False)

    def sigmas():
        return [m.covariance[0] for m in peer.msgs("VISION_POSITION_ESTIMATE")]

    async def during(svc):
        t_end = time.monotonic() + 10.0          # bounded: until the hold was seen
        while time.monotonic() < t_end and sum(c == pytest.approx(0.07 ** 2, rel=1e-5) for c in sigmas()) < 10:
            await asyncio.sleep(0.05)
        assert svc.autopilot.armed is False and svc.landed
        peer.armed = True
        peer.landed_state = M.MAV_LANDED_STATE_IN_AIR
        peer.send_heartbeat()
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and sum(c == pytest.approx(0.09, rel=1e-5) for c in sigmas()) < 10:
            await asyncio.sleep(0.05)
        assert svc.autopilot.armed is True and not svc.landed

    try:
        svc = run_service(make_cfg(peer, output={"landed_sigma_m": 0.07}), StandIn(), during)
        vpe = peer.msgs("VISION_POSITION_ESTIMATE")
        held = [m for m in vpe if m.covariance[0] == pytest.approx(0.07 ** 2, rel=1e-5)]
        vo = [m for m in vpe if m.covariance[0] == pytest.approx(0.09, rel=1e-5)]
        assert len(held) >= 10 and len(vo) >= 10 and len(held) + len(vo) == len(vpe)
        assert vpe.index(vo[0]) > vpe.index(held[-1])              # held first, then the VO's
        assert all(m.x == 0.0 and m.y == 0.0 and m.z == 0.0 for m in held)      # the origin
        assert all(m.yaw == pytest.approx(0.3, abs=1e-6) for m in held)         # ATTITUDE yaw
        assert svc.stats["vpe_landed"] == len(held)
        asked = [m for m in peer.msgs("COMMAND_LONG") if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL
                 and int(m.param1) == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
        assert asked and asked[0].param2 == pytest.approx(1e6)      # landed_state at 1 Hz
        usecs = [m.usec for m in vpe]
        assert usecs == sorted(usecs)
    finally:
        peer.close()


def test_extrapolated_fill_wiring():
    """[output] fill = 'extrapolate' with 10 fps frames: extrapolated estimates go out between the
    VO's, moving with its velocity (1 m/s north), never back in time. (The rule itself, rate
    kept and hold_s: tests/test_output.py.)"""
    peer = Peer()
    try:
        cfg = make_cfg(peer, output={"fill": "extrapolate", "hold_s": 0.3, "rate_hz": 30.0})
        svc = run_service(cfg, StandIn(), until(lambda svc: svc.stats["vpe_fill"] > 5
                                                and svc.stats["vpe_sent"] > 5),
                          frames="synthetic:64x48@10")
        vpe = peer.timed("VISION_POSITION_ESTIMATE")
        assert svc.stats["vpe_fill"] > 0 and svc.stats["vpe_sent"] > 0
        xs = [(m.usec / 1e6, m.x) for _, m in vpe]
        for (ta, xa), (tb, xb) in zip(xs, xs[1:]):
            assert tb >= ta
            if tb - ta > 0:
                assert (xb - xa) == pytest.approx(tb - ta, abs=2e-3)
    finally:
        peer.close()

def test_attitude_at_waits_briefly_for_a_sample_still_on_its_way():
    """A frame newer than the newest attitude sample (beyond the tolerance) waits up to
    [attitude] wait_s for it -- an ATTITUDE pushed 10 ms later is used -- and a frame older than
    the buffer, or a sample that never comes, fails as before (no wait for the old case)."""
    from companion.core.attitude import AttitudeBuffer, AttitudeUnavailable
    from companion.service.feeds import attitude_at

    async def main():
        loop = asyncio.get_running_loop()
        buf = AttitudeBuffer(tolerance_s=0.02)
        buf.push(1.0, 0.0, 0.0, 0.1)
        buf.push(1.02, 0.0, 0.0, 0.1)
        loop.call_later(0.01, buf.push, 1.10, 0.05, 0.0, 0.1)
        att = await attitude_at(buf, 1.09, wait_s=0.2)
        assert att.roll == pytest.approx(0.05 * 0.875, abs=1e-3)   # between the samples
        t0 = loop.time()
        with pytest.raises(AttitudeUnavailable):
            await attitude_at(buf, 2.0, wait_s=0.05)               # never comes: waited
        assert loop.time() - t0 >= 0.04
        t0 = loop.time()
        with pytest.raises(AttitudeUnavailable):
            await attitude_at(buf, 0.5, wait_s=10.0)               # older than the buffer
        assert loop.time() - t0 < 5.0                               # no wait (not the 10 s)

    asyncio.run(main())


def test_restart_resume_reads_the_last_record_sent_and_survives_null_fields():
    """Service._resume_from (a restart with a flight log): reset_counter one past the last one
    sent, the pose and the larger horizontal variance to continue from; a record whose
    position or variance the log wrote as null (NaN) is no pose -- and must not stop the
    start-up (max() of [None, None] raised TypeError)."""
    import types
    stub = types.SimpleNamespace(policy=types.SimpleNamespace(reset_offset=0), _event=lambda *a, **k: None)
    rec = dict(k="est", sent="vpe", reset=4, x=3.0, y=-2.0, var=[1.5, 2.5, 0.1], t=10.0,
               t_ap=1010.0, wall=1.0)
    Service._resume_from(stub, rec)
    assert stub.policy.reset_offset == 5
    assert stub._resume == dict(pos=(3.0, -2.0), var=2.5, t=10.0, t_ap=1010.0, wall=1.0)
    for bad in (dict(var=[None, None, None]), dict(x=None), dict(y=float("nan")), dict(var=None)):
        stub = types.SimpleNamespace(policy=types.SimpleNamespace(reset_offset=0), _event=lambda *a, **k: None)
        Service._resume_from(stub, {**rec, **bad})
        assert stub.policy.reset_offset == 5 and not hasattr(stub, "_resume"), bad
