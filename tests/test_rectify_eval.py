"""The paper's perspective-correction experiment at reduced length (sim/eval_rectify.py):
targets mean <= 0.2 px, max <= 1 px with exact attitude, by geometry and by image registration."""
import math

import pytest

from sim.eval_rectify import CASES, Swing, main, run_case

CASE = {c.name: c for c in CASES}


@pytest.fixture(scope="module")
def renderer():
    from sim.eval_rectify import make_renderer
    return make_renderer(0)[0]


@pytest.mark.parametrize("name", ["exact", "exact30", "lens30"])
def test_exact_attitude_meets_the_targets(name, renderer):
    r = run_case(CASE[name], frames=30, fps=30.0, register_every=10, renderer=renderer)
    assert r["grid_mean_px"] <= 0.2 and r["grid_max_px"] <= 1.0
    assert r["centre_frames"] == 3 and r["centre_failures"] == 0
    assert r["centre_mean_px"] <= 0.2 and r["centre_max_px"] <= 1.0


def test_paper_form_is_displaced(renderer):
    r = run_case(CASE["paper"], frames=30, fps=30.0, register_every=15, renderer=renderer)
    # the principal-point shift on top of the rotation: ~f sin(angle), tens of pixels
    assert r["grid_mean_px"] > 20.0
    assert r["centre_mean_px"] > 20.0


def test_attitude_timing_matters_and_the_buffer_fixes_it():
    off = run_case(CASE["offset10ms"], frames=60, fps=30.0, register_every=0, renderer=None)
    # 10 ms at up to the swing's peak rate (47 deg/s) -> up to ~0.47 deg (both axes combined more)
    peak = Swing().peak_rate_deg_s() * 0.010
    assert 0.5 * peak < off["att_err_max_deg"] < 1.6 * peak
    assert off["grid_mean_px"] > 1.0
    stream = run_case(CASE["stream50"], frames=60, fps=30.0, register_every=0, renderer=None)
    assert stream["grid_mean_px"] <= 0.2 and stream["grid_max_px"] <= 1.0
    noise = run_case(CASE["noise0.2"], frames=60, fps=30.0, register_every=0, renderer=None)
    # 0.2 deg on each axis is ~f * 0.0035 * sqrt(2) ~ 2.5 px at the image centre
    assert 0.5 < noise["grid_mean_px"] < 6.0


def test_command_line_geometry_only(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["--frames", "5", "--register-every", "0", "--cases", "exact,paper", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "exact" in text and "paper" in text
    import json
    doc = json.loads(out.read_text())
    assert [r["case"] for r in doc["results"]] == ["exact", "paper"]
    with pytest.raises(SystemExit):
        main(["--cases", "nonsense"])
    assert math.isfinite(doc["results"][0]["grid_mean_px"])
