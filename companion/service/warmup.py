"""Compile (or load from the numba cache) the VO's kernels before the first real frame.

The numba kernels (``cache=True``) compile on their first call after an install or upgrade:
~10 s for the default VO on an idle x86 core, a minute or more on a loaded machine or a Pi. Done
lazily, that happens at the first tracked frame — in flight, just after take-off. So the
service warms up at start (:func:`warm_up` on its own config, before it reports READY), the Pi
installer runs ``python -m companion.service.warmup --all`` as the service user, and the test suite warms
up once per session (tests/conftest.py). With a warm cache a warm-up takes ~0.3–1 s.

The frames are a short synthetic straight line over the procedural texture
(:mod:`companion.core.odometry.synthetic`): enough for a keyframe, tracked frames, the robust fit,
the homography and its decomposition. Their results are thrown away.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

__all__ = ["warm_up", "surf_use", "main"]


def warm_up(config=None, n_frames: int = 8, trackers: tuple[str, ...] | None = None,
            after_kernels=None) -> dict:
    """Run ``n_frames`` synthetic frames through a throw-away ``VisualOdometry`` per tracker.

    config: a :class:`companion.config.Config` (None = defaults); its camera size and odometry
    settings are used. trackers: ``[odometry] tracker`` values to warm (None = the configured
    one). Returns {tracker: {"s": seconds, "tracked": frames tracked against a keyframe (the
    kernels that matter ran only if > 0)}}, and under "surf-kernels" (when a tracker uses SURF:
    :func:`surf_use`) the SURF kernels exercised for the configured [surf]/[adaptive] options
    (:func:`companion.core.surf.warm.warm_kernels`; "tracked" = keypoints found; orientation and
    descriptors only when a tracker describes). The baseline estimator (``output.estimator = baseline``)
    needs no warm-up (OpenCV only). Never raises for a bad frame (the VO does not); a broken
    install raises what the import raises. after_kernels: called (no argument) once the SURF
    kernels are loaded, before the trackers' frames (the service passes
    :func:`companion.service.memory.drop_library_pages`: LLVM's pages touched by the kernel
    loading leave before the VO's buffers arrive, which lowers the start-up peak)."""
    from companion.config import Config
    from companion.core.geometry import Camera
    from companion.core.odometry import VisualOdometry
    from companion.core.odometry.synthetic import PlanarWorld, make_flight, procedural_texture

    cfg = config if config is not None else Config()
    cam = Camera.from_config(cfg.camera)
    world = PlanarWorld(procedural_texture(1024, seed=1), m_per_px=0.05)
    flight = make_flight("line", int(n_frames), cam, world, fps=10.0, altitude=20.0, speed=4.0)
    from companion.core.surf.warm import warm_kernels
    out = {}
    trackers = tuple(trackers or (cfg.odometry.tracker,))
    uses = {surf_use(cfg.odometry, tr) for tr in trackers}
    if uses - {None}:
        t0 = time.perf_counter()
        # SURF's kernels for the configured options, including paths a short flight may not
        # reach (the in-frame loop lowering the threshold, the lazy layers' fallback, the mask
        # tests); orientation and descriptors only where a tracker describes
        described = warm_kernels(cfg.surf, cfg.adaptive, (cam.height, cam.width),
                                 describe="describe" in uses)
        out["surf-kernels"] = {"s": round(time.perf_counter() - t0, 3), "tracked": described}
    if after_kernels is not None:
        after_kernels()
    for tr in trackers:
        c = dataclasses.replace(cfg, odometry=dataclasses.replace(cfg.odometry, tracker=tr))
        vo = VisualOdometry(c, clock=None)
        t0 = time.perf_counter()
        tracked = 0
        for s in flight:
            e = vo.process(s.frame, s.t, s.attitude, s.altitude)
            tracked += int(e.status.has_position and not e.keyframe)
        out[tr] = {"s": round(time.perf_counter() - t0, 3), "tracked": tracked}
    return out


def surf_use(odometry, tracker: str) -> str | None:
    """What of SURF the VO runs with ``odometry`` (an OdometryConfig) and ``tracker``:
    "describe" (oriented keypoints and descriptors: SURF matching on every frame), "detect"
    (keyframe keypoints without orientation: KLT on SURF points) or None (ORB keypoints, or
    KLT on Shi-Tomasi corners)."""
    if odometry.detector != "surf":
        return None
    if tracker == "surf":
        return "describe"
    return "detect" if odometry.klt.points == "surf" else None


def tracker_choices() -> tuple[str, ...]:
    """Every ``[odometry] tracker`` the config accepts (what ``--all`` warms)."""
    from dataclasses import fields

    from companion.config import OdometryConfig
    return tuple(next(f for f in fields(OdometryConfig) if f.name == "tracker").metadata["choices"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.service.warmup", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the defaults)")
    p.add_argument("--all", action="store_true", help="warm every tracker mode the config "
                   "accepts, not only the configured one")
    a = p.parse_args(argv)
    from companion.config import Config, ConfigError, load_config
    try:
        cfg = load_config(a.config) if a.config else Config()
    except (ConfigError, OSError) as e:
        print(f"warmup: {e}", file=sys.stderr)
        return 2
    trackers = tracker_choices() if a.all else None
    print(f"warmup: compiling / loading the VO kernels ({', '.join(trackers or (cfg.odometry.tracker,))}) ...",
          file=sys.stderr)
    res = warm_up(cfg, trackers=trackers)
    print("warmup: " + ", ".join(f"{k} {v['s']:.1f} s ({v['tracked']} "
                                 f"{'keypoints' if k == 'surf-kernels' else 'frames tracked'})"
                                 for k, v in res.items()), file=sys.stderr)
    if not all(v["tracked"] for v in res.values()):
        print("warmup: the VO tracked no synthetic frame: the kernels may not all be compiled",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
