"""Camera and attitude geometry (pure: no I/O).

Frames and conventions (used everywhere in companion and sim):

* **NED** local world frame: x north, y east, z down, metres. The ground (without relief) is z = 0;
  a vehicle 40 m above it has z = -40.
* **Body FRD**: x forward (nose), y right, z down.
* **Attitude** (MAVLink ATTITUDE): roll, pitch, yaw in radians, intrinsic Z-Y-X;
  ``R_nb = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` maps body vectors to NED: ``v_ned = R_nb @ v_body``.
* **Camera** (OpenCV): x right in the image, y down in the image, z along the optical axis.
  Pixel centres are at integer coordinates; ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
* **Default mount** (nadir, image top toward the nose): optical axis = body +Z, image x = body +Y,
  image y = body -X, i.e. ``R_bc_default = [[0,-1,0],[1,0,0],[0,0,1]]`` (columns: camera axes in
  body). A mount offset (roll, pitch, yaw in degrees) is a rotation applied in the body frame on top
  of the default: ``R_bc = Rzyx(offset) @ R_bc_default`` -- a mount pitch of +10 deg points the camera
  the way a vehicle pitched up by 10 deg would.
* **Virtual nadir camera** at the same optical centre: ``R_nv = Rz(yaw) @ R_bc_default`` (image top
  toward the vehicle's heading), or ``R_nv = R_bc_default`` when de-rotated to north-up.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "R_BC_DEFAULT",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_ned_body",
    "euler_from_rotation",
    "Camera",
]

R_BC_DEFAULT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_ned_body(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_nb (3, 3): body FRD -> NED for a MAVLink Z-Y-X attitude in radians."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians of a body->NED rotation, inverse of rotation_ned_body."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"Camera: {name} = {v} is not a finite number")
    return v


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion and a mount rotation in the body frame.

    width, height: px. fx, fy, cx, cy: px. dist: (k1, k2, p1, p2, k3), OpenCV's model.
    mount: (roll, pitch, yaw) in degrees, the camera's rotation relative to the default nadir mount,
    applied in the body frame (see module docstring); (0, 0, 0) = nadir, image top toward the nose.
    """
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    mount: tuple = (0.0, 0.0, 0.0)
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"Camera: {name} = {v!r} must be a positive whole number of pixels")
        for name in ("fx", "fy"):
            if not _finite(name, getattr(self, name)) > 0:
                raise ValueError(f"Camera: {name} = {getattr(self, name)!r} must be > 0 (focal length in px)")
        _finite("cx", self.cx)
        _finite("cy", self.cy)
        dist = tuple(float(d) for d in self.dist)
        if len(dist) != 5:
            raise ValueError(f"Camera: dist must have 5 coefficients (k1, k2, p1, p2, k3), got {len(dist)}")
        for i, d in enumerate(dist):
            _finite(f"dist[{i}]", d)
        mount = tuple(float(m) for m in self.mount)
        if len(mount) != 3:
            raise ValueError(f"Camera: mount must be (roll, pitch, yaw) in degrees, got {self.mount!r}")
        for i, m in enumerate(mount):
            _finite(f"mount[{i}]", m)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "mount", mount)

    @classmethod
    def from_config(cls, cfg) -> "Camera":
        """From a :class:`companion.config.CameraConfig`."""
        return cls(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy, tuple(cfg.dist), tuple(cfg.mount))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) as OpenCV wants it."""
        return (self.width, self.height)

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.dist)

    @property
    def R_bc(self) -> np.ndarray:
        """(3, 3) camera -> body rotation (columns: camera axes in body FRD)."""
        r, p, y = (math.radians(a) for a in self.mount)
        return rotation_ned_body(r, p, y) @ R_BC_DEFAULT

    def R_nc(self, roll: float, pitch: float, yaw: float) -> np.ndarray:
        """(3, 3) camera -> NED rotation for a vehicle attitude (radians)."""
        return rotation_ned_body(roll, pitch, yaw) @ self.R_bc

    def project(self, points_ned: np.ndarray, position_ned: np.ndarray, roll: float, pitch: float,
                yaw: float, distort: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) NED seen from a camera at ``position_ned`` (3,).

        Returns (uv (N, 2) pixels, depth (N,) metres along the optical axis; <= 0 = behind).
        ``distort`` applies the lens distortion (pixels of the raw image).
        """
        P = np.asarray(points_ned, float).reshape(-1, 3)
        pc = (P - np.asarray(position_ned, float).reshape(1, 3)) @ self.R_nc(roll, pitch, yaw)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = pc[:, 0] / z
            y = pc[:, 1] / z
        if distort and self.distorted:
            x, y = distort_normalized(x, y, self.dist)
        uv = np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)
        return uv, z


def distort_normalized(x: np.ndarray, y: np.ndarray, dist) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's radial-tangential model on normalized coordinates (arrays of equal shape)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd
