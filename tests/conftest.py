"""Session set-up shared by every test module.

The numba kernels of the VO compile on their first call after an install (cache=True, next to
the sources): 40 s on an idle 2-core machine, 7 min and more on a busy one. The subprocess tests
(the service CLI, the SITL) should find them compiled, so the session compiles (or loads) them
once, first, in-process, into the same on-disk cache (companion.service.warmup; ~1 s when already
cached). It runs at session start, outside any test: the per-test timeout (pyproject.toml) is a
hang guard for one test and must not count a cold compile on a busy machine (issue 11: a fixture
doing this timed out after 600 s and errored every test).

The on-disk cache of procedural terrain tiles (sim/tile_store.py) is pointed at a fresh folder of
the session's own (inherited by the SITL and render subprocesses): the session starts cold, so no
test depends on a warm cache or on what another run left there, the generator runs for every
tile the session needs, and the session's processes share what it made (each SITL process made
~35 tiles, each `companion render` ~70 for its placement search, the same ones again).
"""
import os
import shutil
import sys
import tempfile
import time

import pytest

_TILE_ENV = "COMPANION_SIM_TILE_CACHE"        # sim.tile_store.ENV (sim is optional here)
_tiles = {}


def pytest_configure(config):
    _tiles["before"] = os.environ.get(_TILE_ENV)
    _tiles["dir"] = tempfile.mkdtemp(prefix="companion-test-tiles-")
    os.environ[_TILE_ENV] = _tiles["dir"]


def pytest_unconfigure(config):
    if "dir" not in _tiles:
        return
    shutil.rmtree(_tiles.pop("dir"), ignore_errors=True)
    before = _tiles.pop("before")
    if before is None:
        os.environ.pop(_TILE_ENV, None)
    else:
        os.environ[_TILE_ENV] = before


def pytest_sessionstart(session):
    if session.config.option.collectonly:
        return
    from companion.service import memory
    from companion.service.warmup import warm_up
    # the services the tests run in this process leave the garbage collector as it is
    # (companion.service.memory.freeze_heap): freezing the test runner's objects would keep
    # later tests' cycles alive; the `companion run` subprocesses freeze as on a vehicle
    memory.FREEZE = False
    t0 = time.monotonic()
    print("conftest: compiling / loading the VO kernels (minutes on the first run after an "
          "install) ...", file=sys.stderr, flush=True)
    warm_up(trackers=("klt", "surf"))
    print(f"conftest: VO kernels ready in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)


# ---- --cpu-durations=N: CPU time per test, comparable on a loaded machine (issue 11) ----------
# --durations reports wall time, which grows with the machine's load (5-10x at load 20 on 2
# cores); CPU time (user + sys of the test process and of the child processes the test waited
# for: the SITL, `companion run`, mavsdk_server) changes much less, so runs at different loads
# can be compared test by test.
_cpu_times = {}


def pytest_addoption(parser):
    parser.addoption("--cpu-durations", type=int, default=None, metavar="N",
                     help="list the N tests that used the most CPU time (this process + the child "
                          "processes they waited for), and the session's total")


def _cpu_s() -> float:
    import resource
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if item.config.getoption("cpu_durations") is None:
        yield
        return
    t0 = _cpu_s()
    yield
    _cpu_times[item.nodeid] = _cpu_s() - t0


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    n = config.getoption("cpu_durations")
    if n is None:
        return
    tr = terminalreporter
    tr.write_sep("=", f"most CPU time {n} (user + sys, incl. waited-for child processes)")
    for nodeid, s in sorted(_cpu_times.items(), key=lambda kv: -kv[1])[:n]:
        tr.write_line(f"{s:8.2f}s cpu  {nodeid}")
    tr.write_line(f"{sum(_cpu_times.values()):8.2f}s cpu  all {len(_cpu_times)} tests (setup + call + "
                  f"teardown); session {_cpu_s():.2f}s cpu with collection and the kernel warm-up")
