"""Input checks of one frame for the odometry: each bad input gets a status that says what and a
message that says what to do. Pure."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.types import Attitude, Status, as_attitude

__all__ = ["FrameInput", "Rejected", "check_input"]


@dataclass
class FrameInput:
    frame: np.ndarray           # (H, W) uint8 grey, the camera's size
    t: float                    # s, after the previous frame's
    att: Attitude               # finite
    altitude: float             # m above the ground, finite, > 0


@dataclass
class Rejected:
    t: float
    status: Status
    message: str


def _grey(frame, width: int, height: int):
    if frame is None:
        return None, "no frame"
    if not isinstance(frame, np.ndarray):
        return None, f"frame is a {type(frame).__name__}, want a numpy (H, W) uint8 array"
    if frame.ndim == 3 and frame.shape[2] in (3, 4) and frame.dtype == np.uint8:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if frame.ndim != 2:
        return None, f"frame has shape {frame.shape}, want (H, W) grey"
    if frame.dtype != np.uint8:
        return None, f"frame dtype is {frame.dtype}, want uint8"
    h, w = frame.shape
    if (w, h) != (width, height):
        return None, (f"frame is {w}x{h}, the camera is {width}x{height}; "
                      "fix [camera] width/height or the frame source")
    return frame, ""


def check_input(frame, t, attitude, altitude, width: int, height: int, blank_std: float,
                prev_t: float | None) -> FrameInput | Rejected:
    """Timestamp not finite or not after ``prev_t`` -> BAD_TIME; not a uint8 (H, W) of the camera
    size (colour is converted) -> BAD_FRAME; attitude None/NaN -> NO_ATTITUDE; altitude NaN or
    <= 0 -> BAD_ALTITUDE; grey std of a 1/8 subsample below ``blank_std`` -> BLANK."""
    try:
        t = float(t)
    except Exception:
        return Rejected(float("nan"), Status.BAD_TIME, f"timestamp {t!r} is not a number")
    if not math.isfinite(t):
        return Rejected(t, Status.BAD_TIME, f"timestamp {t} is not finite")
    if prev_t is not None and t <= prev_t:
        return Rejected(t, Status.BAD_TIME, f"timestamp {t:.6f} s is not after the previous "
                        f"frame's {prev_t:.6f} s; frame ignored")
    frame, why = _grey(frame, width, height)
    if frame is None:
        return Rejected(t, Status.BAD_FRAME, why)
    att = as_attitude(attitude)
    if att is None:
        return Rejected(t, Status.NO_ATTITUDE, f"attitude {attitude!r} missing or not finite")
    try:
        altitude = float(altitude)
    except Exception:
        altitude = float("nan")
    if not math.isfinite(altitude) or altitude <= 0.0:
        return Rejected(t, Status.BAD_ALTITUDE, f"altitude {altitude} m must be a finite "
                        "number > 0 (above ground)")
    sd = float(cv2.meanStdDev(frame[::8, ::8])[1][0, 0])
    if sd < blank_std:
        return Rejected(t, Status.BLANK, f"frame is uniform (grey std {sd:.2f} < "
                        f"blank_std {blank_std})")
    return FrameInput(frame, t, att, altitude)
