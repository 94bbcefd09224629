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
    "wrap_pi",
    "Camera",
    "distort_normalized",
    "undistort_normalized",
    "distort_pixels",
    "undistort_pixels",
    "virtual_camera",
    "rotation_virtual_camera",
    "rectifying_homography",
    "paper_homography",
    "apply_homography",
    "nadir_pixels_to_ned",
    "ned_to_nadir_pixels",
    "RectifiedFrame",
    "Rectifier",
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


def wrap_pi(a):
    """Angle(s) in radians wrapped to [-pi, pi) (a float or an array)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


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


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist, iterations: int = 20,
                         tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`distort_normalized` by Gauss-Newton with the analytic Jacobian.

    Converges to ~1e-12 (normalized units) for the moderate lenses seen on small UAVs
    (|k1| < ~0.5 over the image); points that do not converge are returned as NaN rather than
    as a wrong value.
    """
    xd = np.asarray(xd, float)
    yd = np.asarray(yd, float)
    k1, k2, p1, p2, k3 = dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)          # d radial / d r2
        fx_ = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        a = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
        c = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * c
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (d * fx_ - b * fy_) / det
            dy = (-c * fx_ + a * fy_) / det
        x = x - dx
        y = y - dy
        if np.all(np.abs(dx) < tol) and np.all(np.abs(dy) < tol):
            break
    xr, yr = distort_normalized(x, y, dist)
    bad = ~((np.abs(xr - xd) < 1e-9) & (np.abs(yr - yd) < 1e-9))
    x = np.where(bad, np.nan, x)
    y = np.where(bad, np.nan, y)
    return x, y


def undistort_pixels(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Raw (distorted) pixels (N, 2) -> undistorted pixels (N, 2) of the same K. NaN where the
    lens model cannot be inverted (far outside the calibrated field)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not camera.distorted:
        return uv.copy()
    x = (uv[:, 0] - camera.cx) / camera.fx
    y = (uv[:, 1] - camera.cy) / camera.fy
    x, y = undistort_normalized(x, y, camera.dist)
    return np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=1)


def distort_pixels(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Undistorted pixels (N, 2) -> raw (distorted) pixels (N, 2) of the same K."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not camera.distorted:
        return uv.copy()
    x = (uv[:, 0] - camera.cx) / camera.fx
    y = (uv[:, 1] - camera.cy) / camera.fy
    x, y = distort_normalized(x, y, camera.dist)
    return np.stack([camera.fx * x + camera.cx, camera.fy * y + camera.cy], axis=1)


# --------------------------------------------------------------------------------------------
# Virtual nadir camera and the rectifying homography
# --------------------------------------------------------------------------------------------

def virtual_camera(camera: Camera, scale: float = 1.0, size: tuple[int, int] | None = None) -> Camera:
    """The virtual nadir camera the rectified images are drawn with.

    No distortion, default mount, focal lengths ``camera.fx * scale``, ``camera.fy * scale``,
    principal point at the canvas centre ((W-1)/2, (H-1)/2). ``size`` = (W, H) of the canvas
    (default: the real camera's). ``scale < 1`` keeps more of a tilted view on the canvas.
    """
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"virtual_camera: scale = {scale!r} must be a finite number > 0")
    w, h = (camera.width, camera.height) if size is None else (int(size[0]), int(size[1]))
    return Camera(w, h, camera.fx * scale, camera.fy * scale, (w - 1) / 2.0, (h - 1) / 2.0)


def _angle(name: str, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {v!r} is not a number (radians expected)") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} = {v} rad is not finite; the attitude is missing or invalid -- "
                         f"skip the frame or wait for a valid ATTITUDE")
    return v


def _check_virtual(virtual: Camera) -> None:
    if not isinstance(virtual, Camera):
        raise ValueError(f"virtual must be a companion.core.geometry.Camera, got {type(virtual).__name__}")
    if virtual.distorted:
        raise ValueError(f"virtual camera has distortion {virtual.dist}; a virtual nadir camera is an "
                         f"ideal pinhole: use geometry.virtual_camera(...)")
    if any(m != 0.0 for m in virtual.mount):
        raise ValueError(f"virtual camera has mount {virtual.mount}; the virtual nadir camera uses the "
                         f"default mount (0, 0, 0): use geometry.virtual_camera(...)")


def rotation_virtual_camera(camera: Camera, roll: float, pitch: float,
                            yaw: float | None = None) -> np.ndarray:
    """R_vc (3, 3): real camera frame -> virtual nadir camera frame (same optical centre).

    ``R_vc = R_nv^T @ R_nb(roll, pitch, yaw) @ R_bc``; with ``yaw=None`` the virtual camera keeps
    the vehicle's heading (``R_nv = Rz(yaw) @ R_bc_default``, yaw cancels), with a yaw it is
    north-up (``R_nv = R_bc_default``).
    """
    roll = _angle("roll", roll)
    pitch = _angle("pitch", pitch)
    y = 0.0 if yaw is None else _angle("yaw", yaw)
    return R_BC_DEFAULT.T @ rotation_ned_body(roll, pitch, y) @ camera.R_bc


def paper_homography(camera: Camera, roll: float, pitch: float, yaw: float | None = None,
                     virtual: Camera | None = None, principal_shift: bool = True) -> np.ndarray:
    """The paper's eqs. 3-5, as written: ``H = K_v @ R.T @ inv(K_r)``.

    * ``K_v``: focal lengths of ``virtual``, principal point (W/2, H/2) of the virtual canvas.
    * ``K_r``: focal lengths of ``camera``, principal point (δx, δy) with
      ``δx = w/2 - fx sin α``, ``δy = h/2 - fy sin β`` (α = roll, β = pitch).
    * ``R = R_α @ R_β``: the tilt of a nadir-mounted camera written in camera axes,
      ``R_α = rot_y(α)`` (roll turns about body x = camera -y), ``R_β = rot_x(-β)`` (pitch turns
      about body y = camera +x). For the default mount ``R.T`` equals the exact ``R_vc``.
    * yaw (optional): the same north-up de-rotation about the optical axis as the exact method.

    Approximate by design, kept to compare with the exact form (docs/geometry.md): the principal
    point shift moves the input by ~f·sin(angle) on top of the rotation, which already accounts
    for the tilt, so the result is displaced by ~f·sin(angle) (~130 px at 15 deg, f = 500 px);
    the principal point is taken as (w/2, h/2) instead of the calibrated (cx, cy) (>= half a
    pixel off), and mount offsets are ignored. ``principal_shift=False`` drops the δ terms
    (diagnostic: isolates the error of the shift).
    """
    roll = _angle("roll", roll)
    pitch = _angle("pitch", pitch)
    virtual = camera if virtual is None else virtual
    w, h = camera.width, camera.height
    if principal_shift:
        dx = w / 2.0 - camera.fx * math.sin(roll)
        dy = h / 2.0 - camera.fy * math.sin(pitch)
    else:
        dx, dy = w / 2.0, h / 2.0
    K_r = np.array([[camera.fx, 0.0, dx], [0.0, camera.fy, dy], [0.0, 0.0, 1.0]])
    K_v = np.array([[virtual.fx, 0.0, virtual.width / 2.0],
                    [0.0, virtual.fy, virtual.height / 2.0], [0.0, 0.0, 1.0]])
    R = rot_y(roll) @ rot_x(-pitch)
    Rt = R.T
    if yaw is not None:
        Rt = R_BC_DEFAULT.T @ rot_z(_angle("yaw", yaw)) @ R_BC_DEFAULT @ Rt
    H = K_v @ Rt @ np.linalg.inv(K_r)
    return H / abs(H[2, 2]) if abs(H[2, 2]) > 1e-12 else H


def rectifying_homography(camera: Camera, roll: float, pitch: float, yaw: float | None = None,
                          virtual: Camera | None = None, method: str = "exact") -> np.ndarray:
    """(3, 3) homography: pixels of the real *undistorted* image -> pixels of the virtual nadir
    camera at the same optical centre.

    roll, pitch, yaw: vehicle attitude, radians, MAVLink ZYX. ``yaw=None``: the virtual camera
    keeps the vehicle's heading (image top toward the nose; only roll and pitch are removed).
    ``yaw`` given: de-rotated to north-up (image top toward north).
    virtual: the virtual camera (see :func:`virtual_camera`); None = ``camera``'s own intrinsics.
    method: ``"exact"`` -- ``H = K_v @ R_vc @ inv(K)`` with ``R_vc`` from
    :func:`rotation_virtual_camera` (mount included); ``"paper"`` -- :func:`paper_homography`.
    Scaled so that ``|H[2, 2]| = 1`` when possible, keeping the sign that gives rays in front of
    both cameras a positive third coordinate (``apply_homography`` returns NaN for the others;
    ``H[2, 2] < 0`` happens when the real image's pixel (0, 0) looks above the horizon, i.e. at
    very large tilts).
    """
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a companion.core.geometry.Camera, got {type(camera).__name__}")
    if virtual is None:
        virtual = camera
        K_v = camera.K
    else:
        _check_virtual(virtual)
        K_v = virtual.K
    if method == "paper":
        return paper_homography(camera, roll, pitch, yaw, virtual)
    if method != "exact":
        raise ValueError(f"method = {method!r} is not known; use 'exact' or 'paper'")
    H = K_v @ rotation_virtual_camera(camera, roll, pitch, yaw) @ np.linalg.inv(camera.K)
    if abs(H[2, 2]) > 1e-12:
        H = H / abs(H[2, 2])
    return H


def apply_homography(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Map pixels (N, 2) through a homography; points sent to infinity or behind come out NaN."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    p = uv @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[:, :2] / p[:, 2:3]
    out[~(p[:, 2] > 1e-12)] = np.nan
    return out


# --------------------------------------------------------------------------------------------
# Ground <-> nadir pixel helpers (for the VO on rectified images)
# --------------------------------------------------------------------------------------------

def nadir_pixels_to_ned(virtual: Camera, uv: np.ndarray, altitude: float, yaw: float) -> np.ndarray:
    """Pixels (N, 2) of a virtual nadir image -> (N, 2) ground offsets (north, east) in metres of
    the ground point from the point straight below the camera.

    altitude: height of the optical centre above the (flat) ground, m, > 0. yaw: the heading the
    virtual image was made with, rad (the vehicle yaw for heading-up images, 0 for north-up).
    Image top points along ``yaw``, image right 90 deg clockwise of it (seen from above).

    Example: virtual 640x480, f = 500, principal point (319.5, 239.5), altitude 10 m:
    pixel (319.5, 189.5) (50 px above the centre) -> (+1.0, 0.0) with yaw = 0 (1 m north),
    -> (0.0, +1.0) with yaw = +pi/2 (heading east: 1 m east); pixel (369.5, 239.5)
    (50 px right) -> (0.0, +1.0) with yaw = 0 (1 m east).
    """
    _check_virtual(virtual)
    altitude = float(altitude)
    if not (math.isfinite(altitude) and altitude > 0):
        raise ValueError(f"altitude = {altitude!r} m must be a finite number > 0")
    yaw = _angle("yaw", yaw)
    uv = np.asarray(uv, float).reshape(-1, 2)
    x = (uv[:, 0] - virtual.cx) / virtual.fx
    y = (uv[:, 1] - virtual.cy) / virtual.fy
    fwd, right = -y * altitude, x * altitude
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * fwd - s * right, s * fwd + c * right], axis=1)


def ned_to_nadir_pixels(virtual: Camera, ne: np.ndarray, altitude: float, yaw: float) -> np.ndarray:
    """Inverse of :func:`nadir_pixels_to_ned`: (N, 2) ground offsets (north, east) in metres from
    the point below the camera -> (N, 2) pixels of the virtual nadir image."""
    _check_virtual(virtual)
    altitude = float(altitude)
    if not (math.isfinite(altitude) and altitude > 0):
        raise ValueError(f"altitude = {altitude!r} m must be a finite number > 0")
    yaw = _angle("yaw", yaw)
    ne = np.asarray(ne, float).reshape(-1, 2)
    c, s = math.cos(yaw), math.sin(yaw)
    fwd = c * ne[:, 0] + s * ne[:, 1]
    right = -s * ne[:, 0] + c * ne[:, 1]
    return np.stack([virtual.fx * right / altitude + virtual.cx,
                     virtual.fy * (-fwd) / altitude + virtual.cy], axis=1)


# --------------------------------------------------------------------------------------------
# Rectifier: one warp per frame, undistortion folded in, maps cached per attitude
# --------------------------------------------------------------------------------------------

try:  # numba is a core dependency; the pure-numpy fallback only keeps imports working without it
    from numba import njit as _njit
except ImportError:  # pragma: no cover
    _njit = None


def _build_map_py(Hinv, fx, fy, cx, cy, k1, k2, p1, p2, k3, r2max, step, offset, out):
    """out (ny, nx, 2) float32: raw-image pixel (x, y) sampled for virtual pixel
    (i*step + offset, j*step + offset); -1e6 where the ray points away from the camera or beyond
    the lens model's valid radius."""
    ny, nx = out.shape[0], out.shape[1]
    for j in range(ny):
        v = j * step + offset
        for i in range(nx):
            u = i * step + offset
            X = Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]
            Y = Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]
            W = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
            px = -1.0e6
            py = -1.0e6
            if W > 1e-12:
                x = (X / W - cx) / fx
                y = (Y / W - cy) / fy
                r2 = x * x + y * y
                if r2 <= r2max:
                    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                    px = fx * xd + cx
                    py = fy * yd + cy
            out[j, i, 0] = px
            out[j, i, 1] = py


if _njit is not None:
    _build_map = _njit(cache=True, nogil=True)(_build_map_py)
else:  # pragma: no cover
    _build_map = _build_map_py


def _mask_from_map(m: np.ndarray, w: int, h: int) -> np.ndarray:
    """uint8 mask: 255 where the (Hv, Wv, 2) map samples inside the raw image [0, w-1] x [0, h-1]."""
    import cv2
    return cv2.inRange(m, (0.0, 0.0), (w - 1.0, h - 1.0))


def _same_post(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.array_equal(a, b))


class RectifiedFrame:
    """A frame drawn with the virtual nadir camera.

    image: uint8 (Hv, Wv). mask: uint8 (Hv, Wv), 255 = pixel interpolated entirely from the real
    image (eroded by ``mask_erode_px`` so border blends are excluded), 0 = outside (image is 0
    there); made on first access (the VO needs it on keyframes only) and then cached with the
    warp for the same attitude. H: (3, 3) real-undistorted -> virtual pixels. virtual: the
    virtual camera. cache_hit: the warp maps were reused from the previous attitude.
    """
    __slots__ = ("image", "_mask", "H", "virtual", "cache_hit")

    def __init__(self, image: np.ndarray, mask, H: np.ndarray, virtual: Camera, cache_hit: bool = False):
        self.image, self._mask, self.H, self.virtual, self.cache_hit = image, mask, H, virtual, cache_hit

    @property
    def mask(self) -> np.ndarray:
        """uint8 (Hv, Wv) validity mask (computed on first access when given as a callable)."""
        if callable(self._mask):
            self._mask = self._mask()
        return self._mask


class Rectifier:
    """Perspective correction of each frame to a virtual nadir camera, in one warp.

    camera: the real camera; virtual: the virtual camera (default ``virtual_camera(camera)``);
    method: "exact" or "paper" (see :func:`rectifying_homography`); derotate_yaw: north-up
    output (else heading-up); cache_tol_deg: the maps of the last attitude are reused while
    roll, pitch (and yaw when de-rotating) each differ by less than this; mask_erode_px:
    erosion of the validity mask, px; map_step: with distortion, the remap is evaluated exactly
    every ``map_step`` px and bilinearly interpolated in between (1 = every pixel; 4 keeps the
    map within ~0.01 px of the exact one for ordinary lenses, see docs/geometry.md).

    With distortion, undistortion is folded into the one ``cv2.remap``: for every virtual pixel
    q the map holds ``distort(H^-1 · q)`` in raw-image pixels (closed form, no iteration). Without
    distortion, ``cv2.warpPerspective`` with H does the same job faster. Pure: no clocks, no I/O.
    """

    def __init__(self, camera: Camera, virtual: Camera | None = None, method: str = "exact",
                 derotate_yaw: bool = False, cache_tol_deg: float = 0.01, mask_erode_px: int = 1,
                 map_step: int = 4):
        if not isinstance(camera, Camera):
            raise ValueError(f"camera must be a companion.core.geometry.Camera, got {type(camera).__name__}")
        if method not in ("exact", "paper"):
            raise ValueError(f"method = {method!r} is not known; use 'exact' or 'paper'")
        tol = float(cache_tol_deg)
        if not (math.isfinite(tol) and tol >= 0):
            raise ValueError(f"cache_tol_deg = {cache_tol_deg!r} must be a finite number >= 0")
        if int(mask_erode_px) != mask_erode_px or mask_erode_px < 0:
            raise ValueError(f"mask_erode_px = {mask_erode_px!r} must be a whole number >= 0")
        if map_step not in (1, 2, 4, 8, 16):
            raise ValueError(f"map_step = {map_step!r} must be 1, 2, 4, 8 or 16 px (a power of two keeps "
                             f"OpenCV's 1/32 px interpolation grid exact)")
        self.map_step = int(map_step)
        self.camera = camera
        self.virtual = virtual_camera(camera) if virtual is None else virtual
        _check_virtual(self.virtual)
        self.method = method
        self.derotate_yaw = bool(derotate_yaw)
        self.cache_tol = math.radians(tol)
        self.mask_erode_px = int(mask_erode_px)
        self._key: tuple | None = None
        self._entry: dict | None = None
        self._border_und = self._border()
        self._r2max = self._radius2_limit() if camera.distorted else float("inf")
        self._kernel = np.ones((3, 3), np.uint8)
        self._bufs: dict = {}
        # the exact homography's constant factors, made once (rectifying_homography rebuilds
        # them on every call: ~0.1 ms a frame of Python)
        self._Kv = self.virtual.K
        self._K_inv = np.linalg.inv(camera.K)
        self._R_bc = camera.R_bc

    @classmethod
    def from_config(cls, cfg) -> "Rectifier":
        """From a :class:`companion.config.Config` ([camera] and [rectify] sections)."""
        cam = Camera.from_config(cfg.camera)
        r = cfg.rectify
        return cls(cam, virtual_camera(cam, r.canvas_scale), method=r.method,
                   derotate_yaw=r.derotate_yaw, cache_tol_deg=r.cache_tol_deg,
                   mask_erode_px=getattr(r, "mask_erode_px", 1), map_step=getattr(r, "map_step", 4))

    # ----------------------------------------------------------------------------------------
    def _border(self) -> np.ndarray:
        """(N, 2) the raw image's border [0, w-1] x [0, h-1], undistorted, in order around it (a
        polygon; 64 samples per side when distorted, the 4 corners otherwise)."""
        c = self.camera
        W, H = c.width - 1.0, c.height - 1.0
        if not c.distorted:
            return np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]])
        t = np.linspace(0.0, 1.0, 64, endpoint=False)
        raw = np.concatenate([np.stack([t * W, np.zeros_like(t)], 1), np.stack([np.full_like(t, W), t * H], 1),
                              np.stack([(1 - t) * W, np.full_like(t, H)], 1),
                              np.stack([np.zeros_like(t), (1 - t) * H], 1)])
        und = undistort_pixels(c, raw)
        if not np.all(np.isfinite(und)):
            raise ValueError(f"Camera dist = {c.dist}: the lens model cannot be inverted at the image "
                             f"border; check the calibration")
        return und

    def _radius2_limit(self) -> float:
        """Largest undistorted normalized r^2 of the real image border (+10 % radius): beyond it the
        polynomial lens model folds back and must not be evaluated."""
        c = self.camera
        und = self._border()
        x = (und[:, 0] - c.cx) / c.fx
        y = (und[:, 1] - c.cy) / c.fy
        return float(np.max(x * x + y * y)) * 1.21

    def _polygon(self, H: np.ndarray) -> np.ndarray | None:
        """The real image's border under H ((N, 2) virtual px; its filled image is the validity
        mask), or None when it does not map to a bounded polygon on/near the canvas (horizon in
        view)."""
        v = self.virtual
        b = self._border_und
        # apply_homography(H, b) without its NaN handling (not needed once all w > 1e-9)
        p = b @ H[:, :2].T + H[:, 2]
        if not p[:, 2].min() > 1e-9:
            return None
        q = p[:, :2] / p[:, 2:3]
        lim = 8.0 * max(v.width, v.height)
        if not np.abs(q).max() < lim:
            return None
        return q

    def _fill(self, q: np.ndarray) -> np.ndarray:
        import cv2
        v = self.virtual
        mask = np.zeros((v.height, v.width), np.uint8)
        cv2.fillPoly(mask, [np.round(q * 16).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=4)
        return mask

    def homography(self, attitude) -> np.ndarray:
        """(3, 3) real-undistorted -> virtual pixels for an Attitude (radians)."""
        yaw = attitude.yaw if self.derotate_yaw else None
        return rectifying_homography(self.camera, attitude.roll, attitude.pitch, yaw,
                                     self.virtual, self.method)

    def _key_of(self, attitude) -> tuple:
        r = _angle("attitude.roll", attitude.roll)
        p = _angle("attitude.pitch", attitude.pitch)
        y = _angle("attitude.yaw", attitude.yaw) if self.derotate_yaw else 0.0
        return (r, p, y)

    def _hit(self, key: tuple) -> bool:
        if self._key is None:
            return False
        dy = wrap_pi(key[2] - self._key[2])
        return (abs(key[0] - self._key[0]) <= self.cache_tol and abs(key[1] - self._key[1]) <= self.cache_tol
                and abs(dy) <= self.cache_tol)

    def _build(self, key: tuple, post: np.ndarray | None = None) -> dict:
        c, v = self.camera, self.virtual
        if self.method == "exact":
            # rectifying_homography(c, roll, pitch, yaw, v, "exact"), the same products in the
            # same order with its constant factors made once (key: checked finite angles)
            Rvc = R_BC_DEFAULT.T @ rotation_ned_body(key[0], key[1],
                                                     key[2] if self.derotate_yaw else 0.0) @ self._R_bc
            H = self._Kv @ Rvc @ self._K_inv
            if abs(H[2, 2]) > 1e-12:
                H = H / abs(H[2, 2])
        else:
            H = rectifying_homography(c, key[0], key[1], key[2] if self.derotate_yaw else None, v,
                                      self.method)
        if post is not None:
            H = post @ H
        entry: dict = {"H": H, "post": post, "mask": None}
        q = self._polygon(H)
        entry["polygon"] = q
        if not c.distorted and q is not None:
            entry["mode"] = "warp"
        else:
            entry.update(mode="remap", map=self._map(H, self.map_step))
        return entry

    def _mask_of(self, entry: dict) -> np.ndarray:
        """The entry's validity mask, made once (lazily: most frames never ask for it)."""
        if entry["mask"] is None:
            c = self.camera
            q = entry["polygon"]
            mask = self._fill(q) if q is not None else _mask_from_map(entry["map"], c.width, c.height)
            if self.mask_erode_px:
                import cv2
                mask = cv2.erode(mask, self._kernel, iterations=self.mask_erode_px,
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0)
            entry["mask"] = mask
        return entry["mask"]

    def _map(self, H: np.ndarray, step: int) -> np.ndarray:
        """(Hv, Wv, 2) float32 remap of the virtual canvas for homography H (see map_step)."""
        import cv2
        c, v = self.camera, self.virtual
        k1, k2, p1, p2, k3 = c.dist
        Hinv = np.linalg.inv(H)
        if step == 1:
            m = np.empty((v.height, v.width, 2), np.float32)
            _build_map(Hinv, c.fx, c.fy, c.cx, c.cy, k1, k2, p1, p2, k3, self._r2max, 1.0, 0.0, m)
            return m
        # Coarse samples at u_i = step*(i-1) + (step-1)/2: cv2.resize(INTER_LINEAR, x step) maps
        # output pixel x to coarse index (x + 0.5)/step - 0.5, i.e. virtual u = x - step, so the
        # crop [step:, step:] is aligned exactly (power-of-two steps: exact weights).
        off = (step - 1) / 2.0 - step
        nx = int(math.ceil((v.width - 1 - off) / step)) + 1
        ny = int(math.ceil((v.height - 1 - off) / step)) + 1
        # buffers reused from miss to miss (only the cache entry refers to the map)
        bufs = self._bufs.get(step)
        if bufs is None:
            bufs = self._bufs[step] = (np.empty((ny, nx, 2), np.float32),
                                       np.empty((ny * step, nx * step, 2), np.float32))
        coarse, fine = bufs
        _build_map(Hinv, c.fx, c.fy, c.cx, c.cy, k1, k2, p1, p2, k3, self._r2max, float(step), off, coarse)
        cv2.resize(coarse, (nx * step, ny * step), dst=fine, interpolation=cv2.INTER_LINEAR)
        return fine[step:step + v.height, step:step + v.width]   # row-strided view; cv2 accepts it

    def maps(self, attitude, step: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(map_x, map_y, mask) float32/uint8 (Hv, Wv): the raw-image pixel sampled for each virtual
        pixel and its validity (before erosion), as the remap path builds them (also for cameras
        without distortion, which the rectifier warps with warpPerspective). ``step`` defaults to
        ``map_step``; 1 = exact at every pixel. For tests and tools."""
        c, v = self.camera, self.virtual
        key = self._key_of(attitude)
        H = rectifying_homography(c, key[0], key[1], key[2] if self.derotate_yaw else None, v, self.method)
        m = self._map(H, self.map_step if step is None else int(step))
        mask = _mask_from_map(m, c.width, c.height)
        out = m[..., 0].copy(), m[..., 1].copy(), mask
        self._key = None                     # the shared map buffer was overwritten: drop the cache
        return out

    def rectify(self, image: np.ndarray, attitude, post: np.ndarray | None = None) -> RectifiedFrame:
        """Draw ``image`` (uint8 (h, w), the raw frame of ``camera``) with the virtual nadir camera,
        for the vehicle ``attitude`` (:class:`companion.core.types.Attitude`, radians) at capture time.

        post: optional (3, 3) homography applied after the rectification in the same single warp
        (virtual pixels -> output pixels of the same canvas), e.g. a predicted keyframe view;
        ``H`` of the result then includes it. The cache is reused only for an identical ``post``.
        """
        import cv2
        c = self.camera
        if not isinstance(image, np.ndarray):
            raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise ValueError(f"image dtype = {image.dtype}; expected uint8 (8-bit gray)")
        if image.shape != (c.height, c.width):
            raise ValueError(f"image shape = {image.shape}; expected ({c.height}, {c.width}) "
                             f"(8-bit gray, the camera's {c.width}x{c.height}); convert colour frames "
                             f"to gray and check [camera] width/height")
        key = self._key_of(attitude)
        if post is not None:
            post = np.asarray(post, float)
            if post.shape != (3, 3) or not np.all(np.isfinite(post)):
                raise ValueError(f"post must be a finite (3, 3) homography, got shape {post.shape}")
        hit = self._hit(key) and _same_post(self._entry["post"], post)
        if not hit:
            self._entry = self._build(key, post)
            self._key = key
        e = self._entry
        v = self.virtual
        if e["mode"] == "warp":
            out = cv2.warpPerspective(image, e["H"], (v.width, v.height), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        else:
            out = cv2.remap(image, e["map"], None, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return RectifiedFrame(out, (lambda e=e: self._mask_of(e)), e["H"], v, hit)
