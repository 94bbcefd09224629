"""companion.service.memory (issue 17's RSS target): after the warm-up the service trims the C heap
and unmaps numba's LLVM code pages. Behaviour only (no RSS figure is asserted beyond "the LLVM
pages left the process", which is what the call is for): the process keeps working after it,
also when LLVM runs again (a new kernel compiled: the pages fault back in), and exits cleanly
(dropping a written mapping would crash at exit)."""
import os
import subprocess
import sys

from companion.service import memory

PROBE = r"""
import sys, json
from companion.service.warmup import warm_up
from companion.service.memory import release_after_warmup, rss_mb
def llvm_mb():
    from companion.service.memory import _clean_readonly_mappings
    tot, cur = 0, False
    for line in open('/proc/self/smaps'):
        p = line.split()
        if p and '-' in p[0] and not p[0].endswith(':'):
            cur = len(p) > 5 and p[5].endswith('libllvmlite.so')
        elif cur and p and p[0] == 'Rss:':
            tot += int(p[1])
    return tot / 1024
res = warm_up()
before = llvm_mb()
out = release_after_warmup()
after = llvm_mb()
again = warm_up()                               # the VO runs on after it
import numba
@numba.njit
def f(x):                                       # a new kernel: LLVM runs again
    return x * 2 + 1
print(json.dumps({"before": before, "after": after, "release": out, "f": f(20),
                  "tracked": again["klt"]["tracked"]}))
"""


def _run(env=None):
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300,
                       env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stderr[-3000:]           # no crash, also at exit
    import json
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_release_after_warmup_unmaps_llvm_and_the_service_keeps_working():
    res = _run()
    assert res["f"] == 41 and res["tracked"] > 0
    assert res["release"], "release_after_warmup did nothing on Linux/glibc"
    b, a = res["release"]["before"], res["release"]["after"]
    assert a["file_mb"] < b["file_mb"] and res["after"] < res["before"], res


def test_release_can_be_switched_off_for_measuring():
    res = _run({"COMPANION_TRIM": "0"})
    assert res["release"] == {} and res["f"] == 41


def test_only_clean_readonly_mappings_are_dropped(tmp_path):
    """A mapping with private (copy-on-write) pages -- relocated data, RELRO -- or a writable one
    is never a candidate; other libraries are not either."""
    smaps = tmp_path / "smaps"
    smaps.write_text(
        "7f0000000000-7f0000001000 r--p 00000000 08:01 1 /x/libllvmlite.so\n"
        "Rss:                   4 kB\nAnonymous:             0 kB\nPrivate_Dirty:         0 kB\n"
        "7f0000001000-7f0000003000 r-xp 00001000 08:01 1 /x/libllvmlite.so\n"
        "Rss:                   8 kB\nAnonymous:             0 kB\nPrivate_Dirty:         0 kB\n"
        "7f0000003000-7f0000004000 r--p 00003000 08:01 1 /x/libllvmlite.so\n"
        "Rss:                   4 kB\nAnonymous:             4 kB\nPrivate_Dirty:         4 kB\n"
        "7f0000004000-7f0000005000 rw-p 00004000 08:01 1 /x/libllvmlite.so\n"
        "Rss:                   4 kB\nAnonymous:             0 kB\nPrivate_Dirty:         0 kB\n"
        "7f0000005000-7f0000006000 r-xp 00000000 08:01 2 /x/cv2.abi3.so\n"
        "Rss:                   4 kB\nAnonymous:             0 kB\nPrivate_Dirty:         0 kB\n"
        "7f0000006000-7f0000007000 rw-p 00000000 00:00 0 \n"
        "Rss:                   4 kB\nAnonymous:             4 kB\n")
    got = memory._clean_readonly_mappings(("libllvmlite.so",), str(smaps))
    assert got == [(0x7f0000000000, 0x7f0000001000, "/x/libllvmlite.so"),
                   (0x7f0000001000, 0x7f0000003000, "/x/libllvmlite.so")]


def test_rss_mb_of_this_process():
    m = memory.rss_mb()
    assert m["rss_mb"] > 0 and abs(m["anon_mb"] + m["file_mb"] + m["shmem_mb"] - m["rss_mb"]) < 1.0


FREEZE_PROBE = r"""
import gc, json, weakref
from companion.service.memory import freeze_heap
class Node: pass
def cycle():
    a, b = Node(), Node()
    a.b, b.a = b, a
    return weakref.ref(a)
before = cycle()                 # garbage before the freeze: collected by it, not frozen
n = freeze_heap()
after = cycle()                  # garbage made after: the collector still frees it
gc.collect()
print(json.dumps({"n": n, "count": gc.get_freeze_count(), "before_freed": before() is None,
                  "after_freed": after() is None}))
"""


def _freeze(env):
    r = subprocess.run([sys.executable, "-c", FREEZE_PROBE], capture_output=True, text=True,
                       timeout=120, env={**os.environ, **env})
    assert r.returncode == 0, r.stderr[-3000:]
    import json
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_freeze_heap_freezes_the_live_objects_and_garbage_is_still_collected():
    res = _freeze({"COMPANION_GC_FREEZE": "1"})
    assert res["n"] > 1000 and res["count"] == res["n"], res      # the interpreter's own objects
    assert res["before_freed"] and res["after_freed"], res


def test_freeze_heap_can_be_switched_off_for_measuring():
    res = _freeze({"COMPANION_GC_FREEZE": "0"})
    assert res["n"] == 0 and res["count"] == 0 and res["after_freed"], res
