"""Clock filter (pure): TIMESYNC round trips, arrival-time fallback, drift, reboots."""
import numpy as np
import pytest

from companion.service.timesync import ClockFilter, RebootDetector


def simulate(f, offset, n, rate_hz=4.0, skew=0.0, seed=0, t_start=1000.0):
    """Round trips with random, asymmetric queueing delays (exponential, up to tens of ms)."""
    rng = np.random.default_rng(seed)
    t = t_start
    for _ in range(n):
        out = 0.0002 + rng.exponential(0.004)
        back = 0.0002 + rng.exponential(0.004)
        remote_at = (t + out) - offset - skew * (t + out - t_start)
        f.add_timesync(t, remote_at, t + out + back)
        t += 1.0 / rate_hz
    return t


def test_offset_within_100us_despite_asymmetric_queueing():
    f = ClockFilter(window=64)
    simulate(f, offset=123.456789, n=64)
    assert f.source == "timesync"
    assert abs(f.offset() - 123.456789) < 1e-4
    # round trip of the mapping
    assert f.to_local(f.to_remote(2000.0)) == pytest.approx(2000.0, abs=1e-9)


def test_drift_is_followed():
    f = ClockFilter(window=64)
    off0, skew = 50.0, 80e-6           # autopilot crystal 80 ppm slow
    t_end = simulate(f, offset=off0, n=64, rate_hz=2.0, skew=skew)
    truth = off0 + skew * (t_end - 1000.0)
    assert abs(f.offset(t_end) - truth) < 2e-4
    assert abs(f.to_remote(t_end) - (t_end - truth)) < 2e-4


def test_slow_and_impossible_round_trips_are_rejected():
    f = ClockFilter(window=16, max_rtt_s=0.05)
    assert not f.add_timesync(10.0, 5.0, 10.2)      # 200 ms round trip
    assert not f.add_timesync(10.0, 5.0, 9.9)       # received before sent
    assert not f.add_timesync(10.0, float("nan"), 10.01)
    assert f.rejected == 3 and f.source is None
    with pytest.raises(LookupError):
        f.offset()


def test_arrival_fallback_is_the_lower_envelope():
    f = ClockFilter(window=64)
    rng = np.random.default_rng(1)
    for i in range(200):
        remote = i * 0.02
        f.add_arrival(remote, remote + 7.0 + 0.0005 + rng.exponential(0.003))
    assert f.source == "arrival"
    assert 7.0 < f.offset() < 7.0 + 0.0015
    # a TIMESYNC sample takes over
    f.add_timesync(100.0, 93.0 - 0.0001, 100.0002)
    assert f.source == "timesync" and abs(f.offset() - 7.0) < 3e-4


def test_reboot_detector():
    r = RebootDetector(back_s=1.0)
    assert not any(r.update(t) for t in (10.0, 10.5, 10.4, 11.0))   # small reorder tolerated
    assert r.update(0.2)
    assert not r.update(0.3) and r.reboots == 1
    f = ClockFilter()
    f.add_arrival(1.0, 2.0)
    f.reset()
    assert f.source is None


def test_timesync_in_another_clock_than_time_boot_ms_is_detected():
    f = ClockFilter(window=32)
    for i in range(20):                  # messages: time_boot_ms clock, offset 7 s, 1 ms latency
        f.add_arrival(i * 0.05, i * 0.05 + 7.001)
    simulate(f, offset=-1e6, n=10, t_start=0.0)  # TIMESYNC answers in another (larger) clock
    assert f.inconsistent and f.source == "arrival"
    assert abs(f.offset() - 7.001) < 1e-6
    g = ClockFilter(window=32)
    for i in range(20):
        g.add_arrival(1000 + i * 0.05 - 7.0, 1000 + i * 0.05 + 0.002)
    simulate(g, offset=7.0, n=10)
    assert not g.inconsistent and g.source == "timesync"
