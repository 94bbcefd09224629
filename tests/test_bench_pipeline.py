"""`companion bench pipeline` runs end to end and interleaves its modes as asked (frame by frame,
in turns of N frames, or one after the other). Behaviour only: no speed is asserted."""
import json
import subprocess
import sys

from companion.tools.bench import pipeline


def test_modes_take_turns_of_block_frames(monkeypatch):
    calls = []

    class VO:
        def __init__(self, mode):
            self.mode = mode

        def process(self, frame, t, att, alt):
            from companion.core.types import Estimate, Status
            import numpy as np
            calls.append((self.mode, t))
            return Estimate(t, np.zeros(3), 0.0, np.zeros(21), Status.OK)

    monkeypatch.setattr(pipeline, "_make", lambda m, cfg, cam: VO(m))
    frames = [(None, float(i), None, 20.0) for i in range(7)]
    calls.clear()
    pipeline._run_modes(["a", "b"], None, None, frames, block=3)
    run = calls[2 * 3:]                  # after the warm-up: 3 frames per mode
    assert run == ([("a", t) for t in (0, 1, 2)] + [("b", t) for t in (0, 1, 2)]
                   + [("b", t) for t in (3, 4, 5)] + [("a", t) for t in (3, 4, 5)]
                   + [("a", 6.0), ("b", 6.0)])
    calls.clear()
    pipeline._run_modes(["a", "b"], None, None, frames[:2])           # frame by frame, rotating
    assert calls[2 * 2:] == [("a", 0.0), ("b", 0.0), ("b", 1.0), ("a", 1.0)]


def test_bench_pipeline_cli_reports_its_order(tmp_path):
    out = tmp_path / "p.json"
    cli = "import sys; from companion.cli import main; sys.exit(main())"
    r = subprocess.run([sys.executable, "-c", cli, "bench", "--json", str(out), "pipeline",
                        "--frames", "8", "--modes", "default,baseline", "--block", "4",
                        "--estimator-trials", "1"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "interleaved in turns of 4 frames" in r.stdout
    res = json.loads(out.read_text())
    res = res.get("pipeline", res)
    assert res["block"] == 4 and [m["mode"] for m in res["modes"]] == ["default", "baseline"]
    assert all(m["tracked_pct"] > 0 for m in res["modes"])
