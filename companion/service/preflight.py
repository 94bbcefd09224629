"""Checks of a configuration against the machine (files, devices, directories), beyond what
the typed config can check by itself. Used by ``companion check-config``; ``companion run``
performs the same checks when it opens things, and fails with the same messages."""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["preflight"]


def preflight(cfg) -> list[tuple[str, str]]:
    """[(level, message)] with level 'error' (the service would not start) or 'warning'."""
    out: list[tuple[str, str]] = []
    from .link import LinkError, load_signing_key, parse_url
    try:
        u = parse_url(cfg.mavlink.url)
        if u.scheme == "serial":
            if not os.path.exists(u.device):
                out.append(("warning", f"[mavlink] url: serial device {u.device} does not exist now "
                                       f"(the service keeps retrying until it appears)"))
            try:
                import serial  # noqa: F401
            except ImportError:
                out.append(("error", "[mavlink] url: serial links need pyserial (pip install pyserial)"))
        if u.scheme in ("udpin", "udpout", "tcp") and u.host not in ("127.0.0.1", "localhost", "::1"):
            if u.host in ("0.0.0.0", "::"):
                out.append(("warning", f"[mavlink] url {cfg.mavlink.url}: listens on every interface"))
    except LinkError as e:
        out.append(("error", f"[mavlink] {e}"))
    if cfg.mavlink.signing_key:
        try:
            load_signing_key(cfg.mavlink.signing_key)
        except LinkError as e:
            out.append(("error", f"[mavlink] {e}"))
    if cfg.frames.source:
        from .frames import FrameSourceError, open_source
        try:
            open_source(cfg.frames.source, cfg)
        except FrameSourceError as e:
            out.append(("error", f"[frames] {e}"))
    if cfg.log.dir:
        p = Path(cfg.log.dir)
        q = p
        while not q.exists() and q != q.parent:
            q = q.parent
        if not os.access(q, os.W_OK):
            out.append(("error", f"[log] dir {p}: {q} is not writable by this user"))
    if cfg.telemetry.enabled and not cfg.telemetry.connect and \
            all(ep.endswith(":0") for ep in cfg.telemetry.listen):
        out.append(("warning", "[telemetry] listens on a random port and connects nowhere: a "
                               "dashboard cannot find it; set [telemetry] listen to a fixed port "
                               "or connect to the dashboard's endpoint"))
    if cfg.output.time_base == "autopilot" and cfg.mavlink.autopilot == "px4":
        out.append(("warning", "[output] time_base = 'autopilot' with PX4: PX4 adds its TIMESYNC "
                               "offset to usec, so it expects the companion's clock ('auto')"))
    return out
