"""Small shared value types of the pure core (no I/O, no clocks)."""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Attitude", "Status", "Estimate", "as_attitude"]


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude in the MAVLink ATTITUDE convention: body FRD relative to local NED,
    intrinsic Z-Y-X (yaw, then pitch, then roll), radians."""
    roll: float
    pitch: float
    yaw: float


def as_attitude(a) -> Attitude | None:
    """``a`` (an Attitude, anything with roll/pitch/yaw, or a (roll, pitch, yaw) sequence, rad)
    as an Attitude; None when it is None, malformed or not finite."""
    if a is None:
        return None
    try:
        if hasattr(a, "roll"):
            r, p, y = a.roll, a.pitch, a.yaw
        else:
            r, p, y = (float(v) for v in a)
        r, p, y = float(r), float(p), float(y)
    except Exception:
        return None
    if not all(math.isfinite(v) for v in (r, p, y)):
        return None
    return Attitude(r, p, y)


class Status(enum.Enum):
    """What the odometry could make of a frame. Anything but OK/KEYFRAME/INIT means no position."""
    INIT = "init"                    # first keyframe taken; position is the origin (or last good)
    OK = "ok"                        # tracked against the current keyframe
    LOST = "lost"                    # too few inliers / no consistent motion
    BLANK = "blank"                  # empty, uniform or textureless frame
    BAD_FRAME = "bad_frame"          # wrong size, wrong dtype, NaN pixels
    NO_ATTITUDE = "no_attitude"      # attitude missing or NaN
    BAD_ALTITUDE = "bad_altitude"    # altitude <= 0, NaN or implausible
    BAD_TIME = "bad_time"            # timestamp not after the previous one
    FROZEN = "frozen"                # the same image again while time goes on (a stuck camera)

    @property
    def has_position(self) -> bool:
        return self in (Status.INIT, Status.OK)


@dataclass
class Estimate:
    """One frame's result of :meth:`companion.core.odometry.VisualOdometry.process`.

    position: (3,) NED metres relative to the start (z = -altitude above the start ground level
    is filled from the altitude source). yaw: rad. covariance: (21,) upper triangle of the 6x6
    pose covariance (x, y, z, roll, pitch, yaw) in MAVLink's row-major order, m^2 / rad^2;
    NaN where unknown. timings: stage -> milliseconds.
    """
    t: float
    position: np.ndarray
    yaw: float
    covariance: np.ndarray
    status: Status
    keyframe: bool = False
    features: int = 0
    threshold: float = float("nan")
    inliers: int = 0
    inlier_ratio: float = 0.0
    residual_px: float = float("nan")
    reset_counter: int = 0
    velocity: np.ndarray | None = None
    message: str = ""
    timings: dict = field(default_factory=dict)
    # horizontal position variance per axis (m^2) split by source, summing to covariance[0]
    # (VisualOdometry; empty from other estimators): "hold" (added while the pose was held below
    # min_altitude_m, once tracking resumed: an unknown constant shift of the VO frame; "held"
    # while the pose is being held: the vehicle may move meanwhile), "chain" (accumulated along the
    # keyframe chain, without the hold), "rel" (fit + yaw + height step within the keyframe),
    # "tilt" (altitude x attitude sigma). Lets the service send a local covariance
    # ([output] vision_covariance) while ``covariance`` stays the absolute one.
    variance_parts: dict = field(default_factory=dict)
