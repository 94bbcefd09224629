"""MAVLink fuzz: datagrams a broken radio, a wrong peer or a hostile one could put on the link.

Every kind is built from real pymavlink frames (MAVLink 2 and 1) and then broken in one way.
``packets(rng, n, attitude)`` -> n datagrams, the kinds in turn. Pure (given the rng).
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v10 import ardupilotmega as M1
from pymavlink.dialects.v20 import ardupilotmega as M2

__all__ = ["KINDS", "packets"]

KINDS = ("random", "truncated", "bad_crc", "bad_length", "mavlink1", "wrong_key", "other_sysid",
         "other_sysid_garbage", "flood")


class _Enc:
    def __init__(self):
        self.v2 = M2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.v1 = M1.MAVLink(None, srcSystem=1, srcComponent=1)
        self.signed = M2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.signed.signing.secret_key = bytes(range(32))      # not the link's key (it has none)
        self.signed.signing.sign_outgoing = True
        self.signed.signing.link_id = 1
        self.signed.signing.timestamp = 1
        self.other = M2.MAVLink(None, srcSystem=7, srcComponent=1)


_ENC = None


def _enc() -> _Enc:
    global _ENC
    if _ENC is None:
        _ENC = _Enc()
    return _ENC


def _pack(mav, msg) -> bytes:
    b = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return b


def _valid(rng, mav, boot_ms: int, att):
    """A valid-looking message: ATTITUDE, DISTANCE_SENSOR, HEARTBEAT, TIMESYNC or a command."""
    k = int(rng.integers(5))
    r, p, y = att
    if k == 0:
        return _pack(mav, (M2 if mav is not _enc().v1 else M1).MAVLink_attitude_message(
            boot_ms, r, p, y, 0, 0, 0))
    mod = M1 if mav is _enc().v1 else M2
    if k == 1:
        return _pack(mav, mod.MAVLink_distance_sensor_message(boot_ms, 20, 4000, 2500, 0, 0, 25, 0))
    if k == 2:
        return _pack(mav, mod.MAVLink_heartbeat_message(2, 3, 128, 4, 4, 3))
    if k == 3:
        return _pack(mav, mod.MAVLink_timesync_message(int(rng.integers(1, 2 ** 40)), 0))
    return _pack(mav, mod.MAVLink_command_long_message(255, 0, 511, 0, 30, 1e6, 0, 0, 0, 0, 0))


def packets(rng, n: int, boot_ms: int, attitude=(0.0, 0.0, 0.0), k0: int = 0) -> list[bytes]:
    """``n`` datagrams, kinds in turn starting at ``k0``: random bytes; a valid frame cut short;
    one byte of the payload or CRC flipped; the length byte changed; MAVLink 1 frames (valid:
    the service must take them or drop them, never choke); signed with a key the link does not
    have; valid messages from another system id (system 7: an ATTITUDE 30 deg off, a rangefinder
    reading 3x, a HEARTBEAT of another autopilot: all to be ignored); the same from system 7
    with NaN and absurd values; a flood of valid, correct messages (``attitude``) from the real
    autopilot (the rate ten times and more)."""
    e = _enc()
    out = []
    for i in range(n):
        kind = KINDS[(k0 + i) % len(KINDS)]
        if kind == "random":
            out.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        elif kind == "truncated":
            b = _valid(rng, e.v2, boot_ms, attitude)
            out.append(b[:int(rng.integers(1, len(b)))])
        elif kind == "bad_crc":
            b = bytearray(_valid(rng, e.v2, boot_ms, attitude))
            j = int(rng.integers(10, len(b)))
            b[j] ^= 1 + int(rng.integers(255))
            out.append(bytes(b))
        elif kind == "bad_length":
            b = bytearray(_valid(rng, e.v2, boot_ms, attitude))
            b[1] = (b[1] + int(rng.integers(1, 255))) & 0xFF
            out.append(bytes(b))
        elif kind == "mavlink1":
            out.append(_valid(rng, e.v1, boot_ms, attitude))
        elif kind == "wrong_key":
            e.signed.signing.timestamp += 1
            out.append(_valid(rng, e.signed, boot_ms, attitude))
        elif kind == "other_sysid":
            r, p, y = attitude
            c = int(rng.integers(3))
            if c == 0:
                out.append(_pack(e.other, M2.MAVLink_attitude_message(boot_ms, r + 0.5, p - 0.5, y + 1, 0, 0, 0)))
            elif c == 1:
                out.append(_pack(e.other, M2.MAVLink_distance_sensor_message(boot_ms, 20, 4000, 7500, 0, 0, 25, 0)))
            else:
                out.append(_pack(e.other, M2.MAVLink_heartbeat_message(2, 12, 128, 0, 4, 3)))
        elif kind == "other_sysid_garbage":
            nan = math.nan
            c = int(rng.integers(2))
            if c == 0:
                out.append(_pack(e.other, M2.MAVLink_attitude_message(
                    int(rng.integers(0, 2 ** 32)), nan, 1e30, -nan, nan, 0, 0)))
            else:
                out.append(_pack(e.other, M2.MAVLink_distance_sensor_message(
                    int(rng.integers(0, 2 ** 32)), 0, 0, 65535, 0, 0, 25, 0)))
        else:       # flood: correct, valid messages of the real autopilot
            r, p, y = attitude
            out.append(_pack(e.v2, M2.MAVLink_attitude_message(boot_ms, r, p, y, 0, 0, 0)))
    return out
