"""What a new user meets on the command line (issue 11): help that helps, errors that name the
flag to use."""
import argparse

import pytest


def test_bench_all_help_prints_help_and_runs_nothing(monkeypatch, capsys):
    """Issue 11.4: `companion bench all --help` ran every benchmark."""
    from companion.commands import bench
    ran = []
    monkeypatch.setattr(bench.importlib, "import_module", lambda name: ran.append(name))
    p = argparse.ArgumentParser(prog="companion bench")
    bench.add_arguments(p)
    assert bench.run(p.parse_args(["all", "--help"])) == 0
    out = capsys.readouterr().out
    assert all(f"companion bench {k}" in out for k in bench.BENCHES) and not ran
    assert bench.run(p.parse_args(["all", "--seconds", "3"])) == 2       # options of one bench
    assert "takes no options" in capsys.readouterr().err and not ran


def test_companion_help_is_written_for_users(capsys):
    """Issue 11.10: the description speaks to users and is not cut mid-sentence."""
    from companion.cli import main
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "companion/commands" not in out and "subcommand" not in out.lower()
    assert "companion demo" in out and "companion render" in out and "companion replay" in out


def test_render_into_an_existing_flight_names_the_flag(tmp_path, capsys, monkeypatch):
    """Issue 11.9: the message said "pass overwrite=True"; the flag is --overwrite. Refused
    before any costly work (the route's placement search made ~70 terrain tiles first)."""
    pytest.importorskip("sim.cmd_render")
    import sim.flights
    from companion.cli import main
    args = ["render", "--route", "hover", "--seconds", "0.3", "--fps", "5", "--width", "64",
            "--height", "48", "--out", str(tmp_path / "f"), "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    with monkeypatch.context() as mp:
        mp.setattr(sim.flights, "place_over_low_texture", lambda *a, **k: pytest.fail("placed first"))
        assert main(args) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "overwrite=True" not in err
    assert main(args + ["--overwrite"]) == 0
