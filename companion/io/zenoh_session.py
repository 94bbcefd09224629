"""Open a Zenoh session that stays on the endpoints it is given.

Multicast and gossip scouting are off, and both ``listen`` and ``connect`` are explicit: an
empty ``listen`` would make Zenoh listen on every interface, so it is refused here.
"""
from __future__ import annotations

import json
from typing import Sequence


def zenoh_config(listen: Sequence[str], connect: Sequence[str] = (), mode: str = "peer"):
    """A zenoh.Config with scouting off and exactly these endpoints (e.g. 'tcp/127.0.0.1:7447')."""
    import zenoh
    listen = list(listen)
    if not listen:
        raise ValueError("zenoh: give at least one listen endpoint such as 'tcp/127.0.0.1:0'; "
                         "an empty list would listen on every interface")
    for ep in listen + list(connect):
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"zenoh: endpoint {ep!r} is not of the form 'tcp/HOST:PORT'")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # shared memory stays on (zenoh 1.x's default): 640x480 frames from a publisher on this host
    # go through it instead of TCP fragments, which a busy receiver can make a DROP publisher
    # lose (issue 13: with it off, a lockstep fault flight lost a frame). Its known cost
    # (eclipse-zenoh/zenoh#2787, #1700): a receiver keeps each sender session's pool mapped
    # after that sender is gone -- 16 MiB and one fd per reconnect of the frame publisher
    # (docs/reliability.md).
    return conf


def open_session(listen: Sequence[str], connect: Sequence[str] = (), mode: str = "peer"):
    """zenoh.open() on :func:`zenoh_config`."""
    import zenoh
    return zenoh.open(zenoh_config(listen, connect, mode))
