"""Give back the memory the VO's warm-up needed and the flight does not (issue 17: RSS <= 250 MB).

Two things, once, after the warm-up (:meth:`companion.service.pipeline.FramePipeline.warm_up`;
the LLVM pages also once in its middle, when the SURF kernels are loaded, for a lower start-up
peak):

* **The C heap's free pages** (``malloc_trim(0)``, glibc): loading the numba kernels from the
  cache and the warm-up's throw-away VOs leave ~15 MB of freed blocks inside the heap, which
  glibc keeps resident; trimming returns their pages to the kernel (anonymous RSS).
* **numba's LLVM code pages** (``libllvmlite.so``, 180 MB on disk): importing numba and loading
  the cached kernels runs LLVM's initialisers, which touches 40-70 MB of its code and read-only
  data; with every kernel compiled or loaded, the flight never runs LLVM again (a kernel called
  with new argument types would: then the pages it needs fault back in from the page cache).
  ``madvise(MADV_DONTNEED)`` on the library's read-only mappings that hold no private
  (copy-on-write) page unmaps those pages from this process: its file-backed RSS drops by that
  much. The pages stay in the page cache (reclaimable, shared), like any library page the kernel
  reclaims on its own under pressure. Mappings with a private page (relocated data: RELRO, .data)
  are never touched (dropping them would lose the relocations).

Linux + glibc only; elsewhere (or ``COMPANION_TRIM=0`` in the environment, to measure without
it) nothing is done. Never raises.

And one thing for the latency, not the memory (:func:`freeze_heap`): **the Python objects alive
after the warm-up are moved out of the cyclic garbage collector's view** (``gc.freeze()``). The
interpreter holds ~136 000 of them by then (numba, LLVM bindings, OpenCV, Zenoh, the config); a
full (generation-2) collection walks them all: 30-150 ms here, in whichever thread happens to
allocate when the thresholds trip -- often the VO's, in the middle of a frame, whose estimate then
goes out that much later (seen in ``companion bench service``: a 127 ms pass in the VO's thread
inside the measured window). Frozen, they are never walked again (they are the
program, not garbage: a cycle among them would have been freed by the collection just before);
what the flight allocates is collected as before. ``COMPANION_GC_FREEZE=0`` leaves the collector
as Python sets it (to measure without it).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import sys

log = logging.getLogger(__name__)

__all__ = ["release_after_warmup", "rss_mb", "drop_library_pages", "trim_enabled", "freeze_heap"]

MADV_DONTNEED = 4
#: :func:`freeze_heap` in this process (tests/conftest.py clears it: the test runner runs many
#: services in one process, and freezing its objects would keep later tests' cycles alive)
FREEZE = True
#: shared libraries whose code the flight does not run once the kernels are loaded
IDLE_LIBRARIES = ("libllvmlite.so",)


def rss_mb(pid: int | str = "self", peak: bool = False) -> dict:
    """VmRSS and its parts (RssAnon, RssFile, RssShmem) of a process, MiB (NaN if unreadable);
    ``peak``: also its peak VmHWM as ``peak_rss_mb``."""
    keys = {"VmRSS": "rss_mb", "RssAnon": "anon_mb", "RssFile": "file_mb", "RssShmem": "shmem_mb"}
    if peak:
        keys["VmHWM"] = "peak_rss_mb"
    out = dict.fromkeys(keys.values(), float("nan"))
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                k = line.split(":", 1)[0]
                if k in keys:
                    out[keys[k]] = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return out


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        libc.madvise.restype = ctypes.c_int
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        libc.malloc_trim.restype = ctypes.c_int
        return libc
    except (OSError, AttributeError):      # not glibc (musl has no malloc_trim)
        return None


def _clean_readonly_mappings(names: tuple[str, ...], smaps_path: str = "/proc/self/smaps"):
    """(start, end, path) of the read-only mappings of files whose name ends with one of
    ``names`` that hold no private (copy-on-write or anonymous) page."""
    out = []
    cur = None
    with open(smaps_path) as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if "-" in parts[0] and not parts[0].endswith(":"):
                cur = None
                if len(parts) > 5 and parts[5].endswith(names) and "w" not in parts[1]:
                    a, b = (int(x, 16) for x in parts[0].split("-"))
                    cur = [a, b, parts[5], 0]
                    out.append(cur)
            elif cur is not None and parts[0] in ("Anonymous:", "Private_Dirty:", "Swap:"):
                cur[3] += int(parts[1])
    return [(a, b, p) for a, b, p, private in out if private == 0]


def drop_library_pages(names: tuple[str, ...] = IDLE_LIBRARIES) -> float:
    """Unmap the resident pages of these libraries' clean read-only mappings from this process
    (they fault back in from the page cache if used). Returns the MiB of file-backed RSS freed."""
    libc = _libc()
    if libc is None:
        return 0.0
    before = rss_mb()["file_mb"]
    try:
        maps = _clean_readonly_mappings(names)
    except OSError:
        return 0.0
    for a, b, path in maps:
        if libc.madvise(a, b - a, MADV_DONTNEED) != 0:
            log.debug("madvise(%s): errno %d", path, ctypes.get_errno())
    return max(0.0, before - rss_mb()["file_mb"])


def trim_enabled() -> bool:
    """False when ``COMPANION_TRIM=0`` is in the environment (to measure without it)."""
    return os.environ.get("COMPANION_TRIM", "1") != "0"


def release_after_warmup() -> dict:
    """gc, ``malloc_trim(0)`` and :func:`drop_library_pages`; returns the RSS before and after
    ({"before": rss_mb(), "after": rss_mb()}) or {} when disabled or not possible."""
    if not trim_enabled():
        return {}
    libc = _libc()
    if libc is None:
        return {}
    try:
        before = rss_mb()
        gc.collect()
        libc.malloc_trim(0)
        drop_library_pages()
        return {"before": before, "after": rss_mb()}
    except Exception as e:  # noqa: BLE001 - an optimisation; never fatal
        log.debug("release_after_warmup: %r", e)
        return {}


def freeze_heap() -> int:
    """``gc.collect()``, then ``gc.freeze()`` (see the module docstring): the objects alive now
    are never walked by the cyclic collector again. Returns how many were frozen (0 when
    ``COMPANION_GC_FREEZE=0`` is in the environment). Never raises."""
    if not FREEZE or os.environ.get("COMPANION_GC_FREEZE", "1") == "0":
        return 0
    try:
        gc.collect()
        gc.freeze()
        return gc.get_freeze_count()
    except Exception as e:  # noqa: BLE001 - an optimisation; never fatal
        log.debug("freeze_heap: %r", e)
        return 0


def steps() -> list[tuple[str, dict]]:
    """Where the service's RSS goes, step by step in this (fresh) interpreter: after each import
    the service does, the warm-up, :func:`release_after_warmup`'s two parts, and a VO over 30
    synthetic frames. [(step, rss_mb())]."""
    import importlib
    out = [("python", rss_mb())]
    for mod in ("numpy", "cv2", "pymavlink.dialects.v20.common", "pymavlink.dialects.v20.ardupilotmega",
                "zenoh", "companion.service.service", "numba", "companion.core.odometry"):
        importlib.import_module(mod)
        out.append((f"import {mod}", rss_mb()))
    from companion.config import Config
    from companion.service.warmup import warm_up
    cfg = Config()
    warm_up(cfg)
    out.append(("warm_up(Config())", rss_mb()))
    gc.collect()
    out.append(("gc.collect()", rss_mb()))
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
        out.append(("malloc_trim(0)", rss_mb()))
        drop_library_pages()
        out.append(("drop_library_pages()", rss_mb()))
    from companion.core.geometry import Camera
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.synthetic import PlanarWorld, make_flight, procedural_texture
    cam = Camera.from_config(cfg.camera)
    world = PlanarWorld(procedural_texture(1024, seed=2), m_per_px=0.05)
    flight = make_flight("line", 30, cam, world, fps=10.0, altitude=20.0, speed=4.0)
    out.append(("+ 30 synthetic frames held", rss_mb()))
    vo = VisualOdometry(cfg)
    for s in flight:
        vo.process(s.frame, s.t, s.attitude, s.altitude)
    out.append(("a VO over the 30 frames", rss_mb()))
    return out


if __name__ == "__main__":  # pragma: no cover - `python -m companion.service.memory`
    for name, m in steps():
        print(f"{name:45s} rss {m['rss_mb']:6.1f}  anon {m['anon_mb']:6.1f}  file {m['file_mb']:6.1f}")
