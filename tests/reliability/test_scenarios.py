"""Issue 13, the cases that are not a fault window: power cut, soak, Zenoh peers, overload, bad
files -- all against the real ``companion run`` process (companion.tools.faults.scenarios, the
same code as ``companion bench faults``, bounded). Asserted: behaviour (counts, order, what the
log holds, exit codes); the overload's latency is measured by the bench, not asserted here."""
import types

import pytest

from companion.tools.faults import scenarios

ARGS = types.SimpleNamespace(soak_seconds=30.0, overload_seconds=10.0)


@pytest.mark.timeout(1800)
def test_power_cut_log_readable_replay_accepts_it_restart_rejoins_with_a_bumped_reset(tmp_path):
    r = scenarios.powercut(str(tmp_path), quick=True, args=ARGS)
    assert r["est_records"] > 0
    # fsync'ed at least every [log] fsync_s (1 s): at most about that much is lost
    assert r["log_lag_s"] <= 1.5, r
    assert r["replay_exit"] == 0, r
    assert r["rejoined"] and r["reset_bumped"], r
    assert r["wrong_before"] == 0 and r["wrong_after"] == 0, r
    assert r["estimates_after"] > 0


@pytest.mark.timeout(1800)
def test_soak_bounded_memory_flat_no_fd_or_thread_growth_log_complete(tmp_path):
    r = scenarios.soak(str(tmp_path), quick=True, args=ARGS)
    assert r["exit_code"] == 0
    assert r["wrong"] == 0 and r["in_time_order"]
    assert r["log_complete"], r
    assert r["rss_growth_mb"] <= 10.0, r
    assert r["fds_end"] <= r["fds_start"] + 2 and r["threads_end"] <= r["threads_start"] + 2, r


@pytest.mark.timeout(1800)
def test_slow_and_churning_dashboards_neither_block_nor_leak(tmp_path):
    r = scenarios.zenoh(str(tmp_path), quick=True, args=ARGS)
    assert not r["crashed"]
    assert r["unanswered"] == 0, r               # the service never blocked on a subscriber
    assert r["wrong"] == 0
    assert r["slow_samples"] > 0 and r["churn_sessions"] >= 3
    assert r["fds_end"] <= r["fds_start"] + 4, r


@pytest.mark.timeout(1800)
def test_overload_60fps_with_a_cpu_hog_stays_in_order_and_right(tmp_path):
    r = scenarios.overload(str(tmp_path), quick=True, args=ARGS)
    assert not r["crashed"]
    assert r["in_time_order"]
    assert r["wrong"] == 0
    assert r["estimates"] > 0
    # every frame is either processed or counted as dropped (the scenario waits for the last
    # frame's answer; the margin is for frames the rig counted but the bus never delivered)
    assert r["processed"] + (r["dropped_by_service"] or 0) >= r["frames_published"] - 5, r


@pytest.mark.timeout(1800)
def test_every_bad_config_flight_folder_and_tlog_gives_one_clear_line(tmp_path):
    r = scenarios.badfiles(str(tmp_path), quick=True, args=ARGS)
    assert r["failures"] == [], r["failures"]
    assert r["cases"] >= 25
