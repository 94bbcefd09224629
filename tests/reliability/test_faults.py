"""Issue 13: fault cases against the REAL service process (``companion run --lockstep`` as a
subprocess, frames over real Zenoh, a pymavlink autopilot peer on a real UDP socket), each group
one flight with its faults in turn (companion.tools.faults; the bench is ``companion bench
faults``, which runs the same code, longer). Asserted: behaviour only -- how many estimates were
wrong (off the truth by more than 3 sigma of the covariance they were sent with), recovery
within the promised *simulated* time, the service alive, estimates in time order. Nothing here
depends on how fast the machine is: the flights are lockstep, and every wait is for a
condition with a generous bound."""
import pytest

from companion.tools.faults import run_group

GAP = 4.0          # clean flight between two faults (s of simulated time): bounded for CI


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    cache = {}

    def get(name, **kw):
        if name not in cache:
            cache[name] = run_group(name, str(tmp_path_factory.mktemp(name)), gap=GAP, **kw)
        return cache[name]
    return get


def _check(r):
    s = r["summary"]
    assert not s["crashed"], r["run"].stderr_tail
    assert s["exit_code_after_sigterm"] == 0, r["run"].stderr_tail
    assert s["in_time_order"]
    assert s["unmatched"] == 0
    assert s["estimates"] > 0
    bad = [(row["case"], row["wrong_fault"], row["wrong_after"], row["recovery_s"])
           for row in r["rows"] if row["wrong_fault"] or row["wrong_after"] or not row["recovered"]]
    assert not bad, bad
    assert s["wrong"] == 0


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("group", ["frames", "attitude", "altitude", "texture"])
def test_fault_group_sends_nothing_wrong_and_recovers(flights, group):
    r = flights(group)
    _check(r)
    rows = {row["case"]: row for row in r["rows"]}
    if group == "frames":
        # the frozen camera (issue 13: 31 estimates up to 19 m off): nothing while frozen, a
        # reset after it
        fz = rows["frame: frozen"]
        assert fz["sent_fault"] <= 1 and "frozen" in fz["status"]
        assert "->" in fz["reset"] and fz["reset"].split("->")[0] != fz["reset"].split("->")[1]
        # STATUSTEXTs go out at most one per interval of wall time, which the lockstep flight
        # outruns: said at some point after the stall began
        stall = next(f for f in r["run"].faults if f.name == "frame: stall 2 s")
        assert any("camera stalled" in txt for ts, txt in r["run"].statustext if ts >= stall.t0)
    if group == "attitude":
        for case in ("attitude: NaN", "attitude: dropout"):
            assert "no_attitude" in rows[case]["status"]
    if group == "texture":
        w = rows["texture: water"]
        assert "blank" in w["status"] or "lost" in w["status"]


@pytest.mark.timeout(1800)
def test_mavlink_fuzz_no_crash_no_leak_estimates_keep_flowing(flights):
    r = flights("fuzz", per_frame=50, seconds=10.0)
    _check(r)
    run = r["run"]
    assert run.packets_injected >= 5000
    row = r["rows"][0]
    assert row["sent_fault"] > 0.8 * 10.0 * run.fps    # estimates kept flowing during the fuzz
    rss = [p[1] for p in run.proc]
    assert rss and max(rss[len(rss) // 4:]) - min(rss[len(rss) // 4:]) < 64.0   # MiB: no leak
