"""The clock mapping (issue 16 point 1, issue 13's TIMESYNC with ArduPilot): the filter alone on
simulated round trips, then the service against a real pymavlink peer on 127.0.0.1 whose clock
runs at another rate or answers TIMESYNC the way ArduPilot does. Every assertion is about the
mapping error (against the peer's own clock) and the state the service reports; none is about
how fast the machine is."""
from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from companion.service.timesync import (ClockFilter, mapping_variance, tc1_backdate_s,
                                        tc1_reading, timesync_wire_s)
from tests.test_service import T0, StandIn, make_cfg, run_service
from tests.test_service_peer import M, Peer


def feed(f, *, rate=1.0, off0=50.0, n=64, hz=4.0, backdate=0.0, early_p=0.0, arrivals=True,
         t0=1000.0, seed=0, step_at=None, step_s=0.0):
    """Round trips with exponential queueing on both legs and, if ``arrivals``, ATTITUDE-like
    messages at ~50 Hz (truncated to ms). The remote clock: (t - t0) * rate + (t0 - off0)
    (+ step_s from round trip ``step_at`` on). ArduPilot-like ``backdate``: tc1 that much early,
    and with probability ``early_p`` more (bytes queued behind the request). Returns
    (end time, truth(t_local) -> true offset)."""
    rng = np.random.default_rng(seed)
    t, ta = t0, t0
    jump = [0.0]

    def remote(tl):
        return (tl - t0) * rate + (t0 - off0) + jump[0]
    for i in range(n):
        if step_at is not None and i == step_at:
            jump[0] = step_s
        out, back = 0.0002 + rng.exponential(0.002), 0.0002 + rng.exponential(0.002)
        tc1 = remote(t + out) - backdate
        if rng.random() < early_p:
            tc1 -= rng.integers(1, 5) * 0.0026      # 1-4 VPE-sized messages behind it at 57600
        f.add_timesync(t, tc1, t + out + back)
        while arrivals and ta < t + 1.0 / hz:
            f.add_arrival(math.floor(remote(ta) * 1000) / 1000, ta + 0.0003 + rng.exponential(0.001))
            ta += 0.02 + rng.uniform(0, 0.001)
        t += 1.0 / hz
    return t, (lambda tl: tl - remote(tl))


@pytest.mark.parametrize("rate", [1.0, 0.992, 0.99, 1.008])
def test_rate_is_estimated_and_mapping_is_within_its_uncertainty(rate):
    for arrivals in (True, False):
        f = ClockFilter(window=64)
        t, truth = feed(f, rate=rate, arrivals=arrivals)
        st = f.state()
        assert st.source == "timesync" and st.fit == "ok", st
        assert st.rate == pytest.approx(rate, abs=2e-5)
        for dt in (0.0, 0.25, -2.0):                     # at, after and before the newest sample
            err = abs(f.offset(t + dt) - truth(t + dt))
            assert err < 3e-4 and err <= f.uncertainty(t + dt), (dt, err, f.uncertainty(t + dt))
        # round trip of the mapping with a rate
        assert f.to_local(f.to_remote(t)) == pytest.approx(t, abs=1e-9)


def test_old_200ppm_model_would_fail_at_a_simulator_rate():
    """What issue 16 saw: at 0.8 % a +-200 ppm filter is tens of ms off; this one is not."""
    f = ClockFilter(window=64, max_skew=200e-6)
    t, truth = feed(f, rate=0.992, arrivals=False)
    assert f.state().fit != "ok"                          # said, not hidden
    g = ClockFilter(window=64)
    t, truth = feed(g, rate=0.992, arrivals=False)
    assert abs(g.offset(t) - truth(t)) < 3e-4


def test_rate_beyond_the_bound_is_reported_and_uncertain():
    f = ClockFilter(window=64, max_skew=0.02)
    t, truth = feed(f, rate=1.05)
    st = f.state()
    assert st.fit in ("rate", "misfit")
    assert f.uncertainty(t) > 0.01 and "rate" in st.reason or "off any clock line" in st.reason


def test_clock_step_drops_the_older_samples_and_recovers():
    f = ClockFilter(window=64)
    t, truth = feed(f, rate=0.995, n=64, step_at=40, step_s=0.05, arrivals=False)
    st = f.state()
    assert st.fit == "ok" and st.dropped >= 40 and st.samples <= 24   # only after the step
    err = abs(f.offset(t) - truth(t))
    assert err < 1e-3 and err <= f.uncertainty(t)
    assert st.rate == pytest.approx(0.995, abs=3e-4)


def test_ardupilot_backdated_tc1_known_baud():
    """tc1 back-dated by the request's transfer time (57600 baud: 5.19 ms) and, for 30 % of the
    requests, by messages queued behind it: with the baud known the mapping is within 0.3 ms."""
    shift = tc1_backdate_s(57600)
    assert shift == pytest.approx(173e-6 * 30)
    f = ClockFilter(window=64)
    f.set_tc1(shift, 0.0, early=True)
    t, truth = feed(f, backdate=shift, early_p=0.3, rate=0.999)
    st = f.state()
    assert st.source == "timesync" and st.fit == "ok" and not f.inconsistent
    assert f.lo_dropped > 5 and st.tc1_bias_s < 5e-4
    assert abs(f.offset(t) - truth(t)) < 3e-4


def test_ardupilot_backdated_tc1_unknown_baud_is_lowered_to_the_arrival_envelope():
    f = ClockFilter(window=64)
    f.set_tc1(0.0, 0.0, early=True)
    t, truth = feed(f, backdate=tc1_backdate_s(57600), early_p=0.3)
    st = f.state()
    assert st.source == "timesync" and st.fit == "ok"
    assert 3e-3 < st.tc1_bias_s < 5.2e-3                 # 5.19 ms less the envelope's latency
    assert abs(f.offset(t) - truth(t)) < 1.5e-3 <= f.uncertainty(t) + 1e-3
    # without the envelope it cannot be seen, and the map is off by the back-dating
    g = ClockFilter(window=64)
    t, truth = feed(g, backdate=tc1_backdate_s(57600), arrivals=False)
    assert abs(g.offset(t) - truth(t)) > 4e-3


def test_timesync_in_another_clock_falls_back_to_arrivals_with_a_rate():
    f = ClockFilter(window=64)
    rng = np.random.default_rng(3)
    for i in range(600):                      # 12 s of messages at 50 Hz, clock at 0.99
        tl = 100.0 + i * 0.02
        f.add_arrival((tl - 100.0) * 0.99 + 5.0, tl + 0.0005 + rng.exponential(0.002))
    for i in range(40):                       # TIMESYNC answered in an unrelated clock
        f.add_timesync(100 + i * 0.3, 1e6 + i * 0.3, 100 + i * 0.3 + 0.001)
    st = f.state()
    assert f.inconsistent and st.source == "arrival" and "not used" in st.reason
    assert st.rate == pytest.approx(0.99, abs=3e-4)
    tl = 100.0 + 599 * 0.02
    assert abs(f.to_remote(tl) - ((tl - 100.0) * 0.99 + 5.0)) < 1.5e-3


def test_tc1_reading_and_mapping_variance():
    assert tc1_reading("auto", "px4", "udpin:127.0.0.1:14550") [:3] == (0.0, 0.0, False)
    shift, leg, early, how = tc1_reading("auto", "ardupilot", "serial:/dev/serial0:57600")
    assert shift == pytest.approx(tc1_backdate_s(57600)) and early and "57600" in how
    assert leg == pytest.approx(timesync_wire_s(57600)) == pytest.approx(300 / 57600)
    shift, leg, early, how = tc1_reading("auto", "ardupilot", "tcp:127.0.0.1:5760", link_baud=115200)
    assert shift == pytest.approx(86e-6 * 30) and leg == 0.0
    assert tc1_reading("auto", "ardupilot", "tcp:127.0.0.1:5760")[0] == 0.0
    assert tc1_reading("handled", "ardupilot", "tcp:127.0.0.1:5760")[2] is False
    assert tc1_backdate_s(57600, signing=True) == pytest.approx(173e-6 * 43)
    # 30 m, 60 deg/s roll, 48 ms off (issue 16): 1.5 m; 5 m/s x 48 ms: 0.24 m
    assert math.sqrt(mapping_variance(0.048, 30.0, math.radians(60))) == pytest.approx(1.508, abs=1e-3)
    assert math.sqrt(mapping_variance(0.048, 30.0, 0.0, 5.0)) == pytest.approx(0.24)
    assert mapping_variance(math.inf, 30.0, 1.0) == 0.0 and mapping_variance(0.01, math.nan, 1.0) == 0.0


# --------------------------------------------------------------------- the service, real sockets
def _usec_errors(peer, skip_s=1.5):
    """|usec sent - the peer's boot time at the capture| for estimates sent after ``skip_s``."""
    vpe = peer.timed("VISION_POSITION_ESTIMATE")
    t_first = vpe[0][0] if vpe else 0.0
    return np.array([abs(m.usec / 1e6 - peer.tb(T0 + m.x)) for t, m in vpe if t - t_first > skip_s])


def _sleep_until(pred, timeout):
    async def during(svc):
        loop = asyncio.get_running_loop()
        t_end = loop.time() + timeout
        while loop.time() < t_end and not pred(svc):
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)            # a little more traffic after the condition
    return during


@pytest.mark.parametrize("mode,tc1,rate,link_baud", [
    ("udpin", "handled", 0.992, 0),              # PX4 SIH's slow clock
    ("tcp", "first-byte", 1.0, 57600),           # ArduPilot SITL's TCP serial port, baud known
    ("tcp", "first-byte", 0.999, 0),             # ... baud unknown: bias from the arrivals
])
def test_service_maps_a_drifting_or_backdated_autopilot_clock(mode, tc1, rate, link_baud, caplog):
    caplog.set_level("INFO", logger="companion")
    peer = Peer(mode=mode, tc1=tc1, rate=rate, baud=57600, boot_age=77.0,
                autopilot=M.MAV_AUTOPILOT_PX4 if tc1 == "handled" else M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    url = f"{'udpout' if mode == 'udpin' else 'tcp'}:127.0.0.1:{peer.port}"
    cfg = make_cfg(peer, mavlink={"url": url, "link_baud": link_baud})
    try:
        def settled(svc):
            st = svc.clock.state()
            return st.source == "timesync" and st.samples >= 40 and len(peer.msgs("VISION_POSITION_ESTIMATE")) > 60
        svc = run_service(cfg, StandIn(), _sleep_until(settled, 30.0))
        st = svc.clock.state()
        assert st.source == "timesync" and st.fit == "ok" and not svc.clock.inconsistent, st
        assert st.rate == pytest.approx(rate, abs=5e-4), st
        err = _usec_errors(peer)
        assert len(err) > 20
        bound = 1.5e-3 if (tc1 == "first-byte" and not link_baud) else 1e-3
        assert float(np.median(err)) < bound and float(np.percentile(err, 95)) < 2 * bound, \
            (np.median(err), err.max(), st)
        if tc1 == "first-byte" and not link_baud:
            assert st.tc1_bias_s > 1e-3                     # estimated and said
        said = [r.getMessage() for r in caplog.records if "TIMESYNC: tc1" in r.getMessage()]
        assert said and ("first byte" in said[0]) == (tc1 == "first-byte"), said
    finally:
        peer.close()


def test_service_says_when_the_clock_does_not_fit_and_refuses_mapped_attitude():
    """An autopilot clock 5 % fast (beyond the 2 % believed): the clock state is not ok, a
    STATUSTEXT says so, and frames on our clock are not de-tilted with attitude looked up through
    a map that uncertain (no estimate), instead of being sent confidently."""
    peer = Peer(rate=1.05, boot_age=10.0)
    cfg = make_cfg(peer, mavlink={"clock_max_error_ms": 5.0})
    try:
        def said(svc):
            return any(m.text.startswith(("companion: clock rate", "companion: clock misfit"))
                       for m in peer.msgs("STATUSTEXT"))
        # waits for the count too (a busy machine processes fewer frames a second)
        svc = run_service(cfg, StandIn(), _sleep_until(
            lambda s: said(s) and s.stats["vpe_declined"] > 50, 60.0))
        st = svc.clock.state()
        assert st.fit in ("rate", "misfit"), st
        texts = [m.text for m in peer.msgs("STATUSTEXT")]
        assert any(t.startswith("companion: clock rate") or t.startswith("companion: clock misfit")
                   for t in texts), texts
        t_said = min(t for t, m in peer.timed("STATUSTEXT") if m.text.startswith(
            ("companion: clock rate", "companion: clock misfit")))
        late = [m for t, m in peer.timed("VISION_POSITION_ESTIMATE") if t > t_said + 0.5]
        assert late == [] and svc.stats["vpe_declined"] > 50
        # before the misfit shows (the first second, a window too short to tell 5 % from 2 %)
        # the few estimates sent were mapped within a few ms, not by the 50 ms/s of the drift
        early = [abs(m.usec / 1e6 - peer.tb(T0 + m.x)) for t, m in peer.timed("VISION_POSITION_ESTIMATE")]
        assert max(early, default=0.0) < 0.02
    finally:
        peer.close()
