"""The fault cases of issue 13, as flights of the rig (companion.tools.faults.rig).

Each *group* is one flight of one service process with its faults in turn, ``gap`` s of clean
flight between them (the service recovers there and the judge sees whether it did). A case says
what it injects, what the service promises (docs/reliability.md) and within how much simulated
time it promises to be tracking again. ``GROUPS[name](gap)`` -> (Flight, faults, rig options).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from companion.io import framewire

from . import fuzz
from .rig import Fault
from .world import Flight

__all__ = ["GROUPS", "frame_faults", "attitude_faults", "altitude_faults", "texture_faults",
           "fuzz_faults"]

T0 = 8.0          # the first fault starts here (s of simulated flight): the VO is tracking by then


def _seq(cases, gap: float, t0: float = T0):
    """Lay (duration, make(t0, t1) -> Fault) pairs out one after the other, ``gap`` s apart."""
    out, t = [], t0
    for dur, make in cases:
        out.append(make(t, t + dur))
        t += dur + gap
    return out, t


# ------------------------------------------------------------------------------ frames
def _frozen():
    held = {}

    def f(img, truth, k):
        if "img" not in held:
            held["img"] = img
        return held["img"]
    return f


def _resized(img, truth, k):
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2))
    return small


def _broken_message(img, truth, k):
    msg = framewire.encode(img, 0, k, framewire.CLOCK_AUTOPILOT)
    return msg[: len(msg) // 3]           # header says more payload than there is


def _zenoh_away(rig):
    rig.close_zenoh()


def _zenoh_back(rig):
    import time
    rig.open_zenoh()
    t_end = time.monotonic() + 120.0      # the service's session reconnects (bounded wait)
    while time.monotonic() < t_end and not rig._matched():
        time.sleep(0.05)


def frame_faults(gap: float):
    rng = np.random.default_rng(5)
    F = Fault
    cases = [
        (1.0, lambda a, b: F("frame: black", a, b, "1 s of black frames",
                             frame=lambda i, tr, k: np.zeros_like(i),
                             promise="status blank, nothing sent; VO regained")),
        (1.0, lambda a, b: F("frame: white", a, b, "1 s of white (saturated) frames",
                             frame=lambda i, tr, k: np.full_like(i, 255),
                             promise="status blank, nothing sent; VO regained")),
        (1.0, lambda a, b: F("frame: noise", a, b, "1 s of uniform random noise frames",
                             frame=lambda i, tr, k: rng.integers(0, 256, i.shape, dtype=np.uint8),
                             promise="lost (nothing consistent to track), nothing confident")),
        (1.0, lambda a, b: F("frame: blur", a, b, "1 s of heavy blur (Gaussian sigma 12 px)",
                             frame=lambda i, tr, k: cv2.GaussianBlur(i, (0, 0), 12.0),
                             promise="tracks or says lost; nothing outside its covariance")),
        (3.0, lambda a, b: F("frame: frozen", a, b, "the same frame repeated for 3 s at 5 m/s",
                             frame=_frozen(),
                             promise="status frozen from the first repeat, nothing sent; "
                                     "re-initialised with reset_counter + 1 and a covariance "
                                     "grown by the time without images")),
        (1.0, lambda a, b: F("frame: wrong size", a, b, "1 s of 320x240 frames (camera 640x480)",
                             frame=_resized, answered=False,
                             promise="dropped on arrival (bad_size, warned), nothing sent")),
        (1.0, lambda a, b: F("frame: broken message", a, b, "1 s of truncated frame messages",
                             frame=_broken_message, answered=False,
                             promise="dropped on arrival (wire_errors), nothing sent")),
        (2.0, lambda a, b: F("frame: stall 2 s", a, b, "no frame for 2 s (wall time)",
                             frame=lambda i, tr, k: None, wall=True,
                             promise="'camera stalled' STATUSTEXT; tracking resumes or "
                                     "re-initialises (reset_counter + 1), honest covariance")),
        (2.0, lambda a, b: F("frame: publisher gone", a, b,
                             "the Zenoh frame publisher's session closed for 2 s, then back",
                             frame=lambda i, tr, k: None, wall=True, begin=_zenoh_away,
                             end=_zenoh_back,
                             promise="the service's session reconnects; frames flow again",
                             recover_within_s=8.0)),
    ]
    faults, t_end = _seq(cases, gap)
    return Flight(), faults, dict(seconds=t_end + 2.0)


# ------------------------------------------------------------------------------ attitude
def _five_hz(t, att):
    return att if abs(t * 5 - round(t * 5)) < 1e-6 else None


def _step_back(rig):
    rig.peer.boot_offset -= 3.0


def _reboot_down(rig):
    rig.peer.silent = True


def _reboot_up(rig):
    rig.peer.boot_offset = 5.0 - rig.t_sim      # time_boot_ms restarts at 5 s
    rig.peer.silent = False


def attitude_faults(gap: float):
    F = Fault
    nan = float("nan")
    cases = [
        (1.0, lambda a, b: F("attitude: NaN", a, b, "1 s of ATTITUDE with NaN angles",
                             attitude=lambda t, att: (nan, nan, nan),
                             promise="NaN samples dropped; no_attitude once the last good one is "
                                     "older than [attitude] tolerance_s; nothing sent")),
        (1.0, lambda a, b: F("attitude: dropout", a, b, "no ATTITUDE for 1 s",
                             attitude=lambda t, att: None,
                             promise="no_attitude, nothing sent: no rectification with an "
                                     "attitude older than the tolerance")),
        (1.0, lambda a, b: F("attitude: +20 deg", a, b, "roll reported 20 deg off for 1 s",
                             attitude=lambda t, att: (att[0] + math.radians(20), att[1], att[2]),
                             promise="nothing outside its covariance (the image tilt check or "
                                     "lost)")),
        (3.0, lambda a, b: F("attitude: time back 3 s", a, b,
                             "the autopilot's time_boot_ms steps back 3 s (all its messages)",
                             begin=_step_back,
                             promise="treated as a reboot: reset_counter + 1, tracking again")),
        (5.0, lambda a, b: F("attitude: 5 Hz", a, b, "ATTITUDE at 5 Hz instead of 50 for 5 s",
                             attitude=_five_hz,
                             promise="frames between samples use the slerped attitude within "
                                     "the tolerance; nothing outside its covariance")),
        (1.5, lambda a, b: F("attitude: reboot", a, b,
                             "autopilot silent 1.5 s, back with time_boot_ms restarted at 5 s",
                             frame=lambda i, tr, k: None, wall=True, begin=_reboot_down,
                             end=_reboot_up,
                             promise="'autopilot rebooted': reset_counter + 1, clock re-synced, "
                                     "tracking again", recover_within_s=8.0)),
    ]
    faults, t_end = _seq(cases, gap)
    return Flight(), faults, dict(seconds=t_end + 2.0)


# ------------------------------------------------------------------------------ altitude
def _stuck():
    held = {}

    def f(t, h):
        held.setdefault("h", h)
        return held["h"]
    return f


def _spikes(t, h):
    return h * 2.5 if int(round(t * 20)) % 7 == 0 else h


def altitude_faults(gap: float):
    F = Fault
    t_climb = T0 + 1.5 + gap            # the stuck case's window, inside a climb
    cases = [
        (1.5, lambda a, b: F("altitude: out of range", a, b,
                             "rangefinder beyond its max (45 m, sensor 0.2-40 m) for 1.5 s",
                             altitude=lambda t, h: 45.0,
                             promise="bad_altitude once the last reading is older than "
                                     "altitude_timeout_s; nothing sent")),
        (3.0, lambda a, b: F("altitude: stuck climbing", a, b,
                             "rangefinder stuck for 3 s while climbing at 1 m/s",
                             altitude=_stuck(),
                             promise="nothing outside its covariance (the image scale "
                                     "disagrees with a stuck range)")),
        (3.0, lambda a, b: F("altitude: spikes x2.5", a, b,
                             "every 7th reading x2.5 for 3 s", altitude=_spikes,
                             promise="single glitches rejected; nothing outside its covariance")),
        (12.0, lambda a, b: F("altitude: slow bias", a, b,
                              "rangefinder + 0.15 m/s for 12 s (+1.8 m, 7 %)",
                              altitude=lambda t, h, a=a: h + 0.15 * (t - a),
                              promise="nothing outside its covariance")),
    ]
    faults, t_end = _seq(cases, gap)
    flight = Flight(climbs=((t_climb - 1.0, t_climb + 7.0, 8.0),))
    return flight, faults, dict(seconds=t_end + 2.0)


# ------------------------------------------------------------------------------ texture
def texture_faults(gap: float):
    """A disc of uniform ground across the circle: crossed from t_in to t_out."""
    flight = Flight()
    t_mid = T0 + 4.0
    a = flight.speed * t_mid / flight.radius
    n, e = -flight.radius * math.cos(a), flight.radius * math.sin(a)
    r = 30.0                                    # 60 m of water: the 32 x 24 m view all water for ~5 s
    water = ((n, e, r),)
    t_in, t_out = t_mid - r / flight.speed, t_mid + r / flight.speed
    f = Fault("texture: water", t_in, t_out, f"{2 * r:.0f} m of uniform ground (water) across the path",
              promise="blank/lost over it, nothing confident; re-initialised after it with an "
                      "honest covariance", recover_within_s=6.0)
    return flight, [f], dict(seconds=t_out + gap + 2.0, water=water)


# ------------------------------------------------------------------------------ fuzz
def fuzz_faults(gap: float, per_frame: int = 100, seconds: float = 20.0):
    state = {"k": 0}

    def pk(rig, k):
        att = rig.flight.truth(rig.t_sim).att
        out = fuzz.packets(rig.rng, per_frame, int(rig.peer.boot_time() * 1000),
                           (att.roll, att.pitch, att.yaw), k0=state["k"])
        state["k"] += per_frame
        return out
    f = Fault("mavlink: fuzz", T0, T0 + seconds,
              f"{per_frame} bad/foreign datagrams per frame ({', '.join(fuzz.KINDS)})",
              packets=pk, promise="no crash, no memory growth, estimates keep flowing, "
                                  "nothing outside its covariance")
    return Flight(), [f], dict(seconds=T0 + seconds + gap + 2.0)


GROUPS = {"frames": frame_faults, "attitude": attitude_faults, "altitude": altitude_faults,
          "texture": texture_faults, "fuzz": fuzz_faults}
