"""companion.service.warmup: the kernels' warm-up runs the real VO far enough to track frames."""
import subprocess
import sys

from companion.config import Config
from companion.service.warmup import warm_up


def test_warm_up_tracks_synthetic_frames_with_each_tracker():
    res = warm_up(Config(), trackers=("klt", "surf"))
    assert set(res) == {"surf-kernels", "klt", "surf"}
    assert res["surf-kernels"]["tracked"] > 0                    # every SURF path ran
    assert all(res[k]["tracked"] >= 5 for k in ("klt", "surf")), res  # 8 frames: 1 keyframe + tracked


def test_warmup_cli_exit_status_and_config_errors(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "companion.service.warmup"], capture_output=True, text=True,
                        timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "frames tracked" in ok.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[odometry]\ntracker = 'nope'\n")
    r = subprocess.run([sys.executable, "-m", "companion.service.warmup", "--config", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "tracker" in r.stderr


def test_warm_up_loads_only_the_surf_kernels_the_tracker_runs():
    """The default VO (KLT on adaptive-SURF keyframe points) detects without orientation or
    descriptors: its warm-up must not load those kernels (numba keeps each loaded kernel's code
    in the service's memory), and a tracker that describes warms them. In fresh interpreters, so
    what the session's own warm-up loaded does not count."""
    probe = ("import sys\n"
             "from companion.config import Config\n"
             "from companion.service.warmup import warm_up\n"
             "res = warm_up(Config(), trackers=tuple(sys.argv[1].split(',')))\n"
             "from companion.core.surf._kernels import descriptor_levels, orientation\n"
             "print(res['surf-kernels']['tracked'] > 0, len(descriptor_levels.describe_levels.overloads),"
             " len(orientation.orientation.overloads))\n")
    out = {}
    for trackers in ("klt", "surf"):
        r = subprocess.run([sys.executable, "-c", probe, trackers], capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr
        out[trackers] = r.stdout.split()
    assert out["klt"] == ["True", "0", "0"], out                  # detection only
    assert out["surf"][0] == "True" and int(out["surf"][1]) > 0 and int(out["surf"][2]) > 0, out


def test_surf_use_follows_the_config():
    from dataclasses import replace

    from companion.service.warmup import surf_use
    od = Config().odometry
    assert surf_use(od, "klt") == "detect" and surf_use(od, "surf") == "describe"
    assert surf_use(replace(od, klt=replace(od.klt, points="shi-tomasi")), "klt") is None
    assert surf_use(replace(od, detector="orb"), "surf") is None


def test_warm_up_calls_after_kernels_once_the_surf_kernels_are_loaded():
    """The service drops LLVM's pages there (companion.service.memory): called once, between the
    SURF kernels and the trackers' frames, and the VO still tracks after it."""
    calls = []
    res = warm_up(Config(), after_kernels=lambda: calls.append("called"))
    assert calls == ["called"]
    assert res["surf-kernels"]["tracked"] > 0 and all(v["tracked"] > 0 for v in res.values())
