"""`companion bench service` runs end to end and reports its memory split (issue 17: RSS, and of it
the private and the file-backed pages). Behaviour only: no figure is asserted (speed and memory are
what the bench measures, not what a test may assert)."""
import json
import math
import subprocess
import sys


def test_bench_service_reports_rows_and_memory_parts(tmp_path):
    out = tmp_path / "s.json"
    cli = "import sys; from companion.cli import main; sys.exit(main())"
    r = subprocess.run([sys.executable, "-c", cli, "bench", "--json", str(out), "service",
                        "--seconds", "1", "--no-vo"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "anon_mb" in r.stdout and "pre-rendered frames" in r.stdout
    res = json.loads(out.read_text())
    res = res.get("service", res)
    rows = {row["path"]: row for row in res["rows"]}
    assert set(rows) == {"raw pymavlink encode+send", "service, no VO"}, list(rows)
    for row in rows.values():
        assert row["sent"] > 0
        parts = row["anon_mb"] + row["file_mb"] + row["shmem_mb"]
        assert not math.isnan(parts) and abs(parts - row["rss_mb"]) < 1.0, row   # the parts add up
    assert res["frames_mb"] > 0
    # the garbage collector's passes in the service row's window are reported
    svc = rows["service, no VO"]
    assert svc["gc_full"] >= 0 and svc["gc_max_ms"] >= 0.0 and "gc_max_ms" in r.stdout


def test_bench_service_own_process_row_is_the_child_service(tmp_path):
    """The row with the real service as its own process (`companion run` fed over Zenoh): the
    child's own memory (not this process's), estimates on the wire, a clean exit."""
    out = tmp_path / "s.json"
    cli = "import sys; from companion.cli import main; sys.exit(main())"
    r = subprocess.run([sys.executable, "-c", cli, "bench", "--json", str(out), "service",
                        "--seconds", "2", "--trackers", "default"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "own process" in r.stdout and "RSS of the `companion run` child itself" in r.stdout
    res = json.loads(out.read_text())
    res = res.get("service", res)
    child = [row for row in res["rows"] if row.get("process") == "child"]
    assert len(child) == 1, [row["path"] for row in res["rows"]]
    row = child[0]
    assert row["exit_code"] == 0 and row["sent"] > 0 and row["frames"] > 0
    parts = row["anon_mb"] + row["file_mb"] + row["shmem_mb"]
    assert not math.isnan(parts) and abs(parts - row["rss_mb"]) < 1.0, row
    assert row["peak_rss_mb"] >= row["rss_mb"] - 1.0
    assert row["smaps_top"] and row["vo_p50_ms"] > 0


def test_the_bench_child_gets_the_systemd_units_environment():
    """SERVICE_ENV (what the own-process row gives `companion run`) is what deploy/companion.service
    sets, so the bench measures the service as installed."""
    from pathlib import Path

    from companion.tools.bench.service import SERVICE_ENV
    unit = (Path(__file__).parent.parent / "deploy" / "companion.service").read_text()
    env = dict(line.split("=", 1)[1].split("=", 1) for line in unit.splitlines()
               if line.startswith("Environment="))
    for k, v in SERVICE_ENV.items():
        assert env.get(k) == v, (k, env)
