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
