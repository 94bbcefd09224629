"""Scripted flights: smooth multirotor routes and a writer of flight folders rendered over a terrain.

A route is flown by a "turtle" (hover, straight legs, turns, spirals, vertical climbs) or given
analytically (Lissajous manoeuvres, hover wobble); its position is then smoothed (Gaussian, so
position, velocity and acceleration are continuous) and the attitude follows from physics:

* a multirotor's thrust is along body -Z, so body -Z points along the specific force
  ``f = a - g`` (NED, g = (0, 0, 9.81) m/s^2): it banks into turns and pitches to accelerate;
* yaw follows the path (the turtle's heading) or what the route prescribes.

Everything is computed on a dense 400 Hz grid and sampled (linear interpolation) at frame,
telemetry and ground-truth times. Deterministic from the seed: the seed moves the start over the
terrain, turns the route, and drives a small smooth turbulence.

:func:`generate_flight` renders each frame with :class:`sim.render.Renderer` and writes a flight
folder (docs/flight-format.md) with telemetry as the ``preset`` says:

* ``hard``: attitude at 50 Hz, 10 ms late (the value stamped t is the attitude of t - 10 ms) with
  0.25 deg 1-sigma noise per axis; rangefinder at 20 Hz with 3 cm + 0.5 % 1-sigma noise and
  occasional glitches (one sample far off); JPEG frames; the renderer's hard options (relief,
  blur, exposure, vignetting, noise).
* ``clean``: exact attitude and altitude at 50 Hz, PNG frames, the renderer's clean options.

Uses only companion's public API (companion.core.geometry, companion.io.flight, companion.core.types).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from companion.io.flight import FlightWriter, check_flight_target, quat_xyzw_from_euler
from companion.core.geometry import Camera, wrap_pi

__all__ = ["ROUTES", "Trajectory", "make_trajectory", "dense_trajectory", "generate_flight",
           "default_camera", "G"]

G = 9.80665           # m/s^2
DENSE_HZ = 400.0      # internal grid rate


# --------------------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """Sampled vehicle motion. t (N,) s; position, velocity, acceleration (N, 3) NED m, m/s, m/s^2;
    attitude (N, 3) roll, pitch, yaw rad (MAVLink Z-Y-X; yaw unwrapped, continuous); rates (N, 3)
    body angular rates p, q, r rad/s. ``route`` names the route."""
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    attitude: np.ndarray
    rates: np.ndarray
    route: str = ""

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.position, axis=0), axis=1).sum())

    def sample(self, times) -> "Trajectory":
        """Linear interpolation at ``times`` (s; clipped to the span)."""
        ts = np.clip(np.asarray(times, float).reshape(-1), self.t[0], self.t[-1])

        def lerp(a):
            return np.stack([np.interp(ts, self.t, a[:, k]) for k in range(a.shape[1])], axis=1)
        return Trajectory(ts, lerp(self.position), lerp(self.velocity), lerp(self.acceleration),
                          lerp(self.attitude), lerp(self.rates), self.route)

    def truncate(self, duration: float) -> "Trajectory":
        keep = self.t <= self.t[0] + duration + 1e-9
        return Trajectory(self.t[keep], self.position[keep], self.velocity[keep],
                          self.acceleration[keep], self.attitude[keep], self.rates[keep], self.route)


# --------------------------------------------------------------------------------------------
# Route building blocks
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RouteSpec:
    name: str
    description: str
    build: Callable[[np.random.Generator, float], tuple[np.ndarray, np.ndarray, np.ndarray]]
    # build(rng, scale) -> (t (N,), position (N, 3) NED, yaw (N,)) on the dense grid, before
    # smoothing; scale multiplies the manoeuvre amplitude (see max_tilt_deg)
    smooth_s: float = 0.5          # Gaussian sigma of the position/yaw smoothing
    turbulence_m: float = 0.15     # RMS of the smooth random horizontal disturbance
    image_format: str = "jpg"      # hard preset: JPEG frames
    lighting: bool = False         # ask the renderer for lighting changes (see generate_flight)
    max_tilt_deg: float | None = None  # scale the manoeuvre so max |roll|, |pitch| is this
    # where the seed's start offset is moved over the procedural terrain: "any" (as drawn),
    # "textured" (short routes: a hover over a pond would only test blank frames) or "lowtex"
    placement: str = "textured"


def _turtle(segments, start_xy, start_alt, heading, accel=1.5):
    """Integrate turtle segments on the dense grid. Returns (t, position NED (N, 3), yaw (N,)).

    segments: ("hover", s) | ("climb", dz_m, s) | ("straight", length_m, speed) |
              ("turn", angle_deg (+ = right/clockwise seen from above), radius_m, speed) |
              ("spiral", turns (+ = right), radius_m, climb_m, speed)
    Speed moves toward each segment's speed with ``accel`` m/s^2 (smoothed later)."""
    dt = 1.0 / DENSE_HZ
    x, y = float(start_xy[0]), float(start_xy[1])
    z = -float(start_alt)
    psi = float(heading)
    v = 0.0
    T, P, Y = [], [], []
    t = 0.0

    def emit():
        T.append(t)
        P.append((x, y, z))
        Y.append(psi)

    emit()
    for si, seg in enumerate(segments):
        kind = seg[0]
        nxt = segments[si + 1][0] if si + 1 < len(segments) else "hover"
        stop_at_end = nxt in ("hover", "climb")    # brake to arrive at rest
        if kind == "hover":
            # brake to a stop first (the hover time counts from standstill)
            n = int(round(seg[1] * DENSE_HZ)) + int(math.ceil(v / accel * DENSE_HZ))
            for _ in range(n):
                v = max(0.0, v - accel * dt)
                x += v * math.cos(psi) * dt
                y += v * math.sin(psi) * dt
                t += dt
                emit()
        elif kind == "climb":
            dz, secs = float(seg[1]), float(seg[2])
            n = int(round(secs * DENSE_HZ))
            z0 = z
            for i in range(1, n + 1):
                v = max(0.0, v - accel * dt)
                x += v * math.cos(psi) * dt
                y += v * math.sin(psi) * dt
                s = i / n
                z = z0 - dz * (s * s * (3 - 2 * s))    # smoothstep in altitude
                t += dt
                emit()
        elif kind in ("straight", "turn", "spiral"):
            if kind == "straight":
                length, speed = float(seg[1]), float(seg[2])
                rate, climb = 0.0, 0.0
            elif kind == "turn":
                ang, radius, speed = math.radians(seg[1]), float(seg[2]), float(seg[3])
                length = abs(ang) * radius
                rate, climb = math.copysign(1.0 / radius, ang), 0.0
            else:
                turns, radius, dz, speed = float(seg[1]), float(seg[2]), float(seg[3]), float(seg[4])
                length = abs(turns) * 2 * math.pi * radius
                rate, climb = math.copysign(1.0 / radius, turns), dz / length
            s = 0.0
            while s < length:
                target = speed
                if stop_at_end:
                    target = min(speed, math.sqrt(2 * accel * max(length - s, 0.0)))
                v = min(target, v + accel * dt) if v < target else max(target, v - accel * dt)
                ds = max(v, 0.2) * dt
                s += ds
                psi += rate * ds
                x += ds * math.cos(psi)
                y += ds * math.sin(psi)
                z -= climb * ds
                t += dt
                emit()
        else:
            raise ValueError(f"unknown turtle segment {seg!r}")
    return np.asarray(T), np.asarray(P), np.asarray(Y)


def _grid(duration):
    n = int(round(duration * DENSE_HZ)) + 1
    return np.arange(n) / DENSE_HZ


def _start(rng, spread=150.0):
    return rng.uniform(-spread, spread, 2), rng.uniform(-math.pi, math.pi)


def _square(rng, scale=1.0):
    xy, hdg = _start(rng)
    R = 10.0
    segs = [("hover", 3.0)]
    for _ in range(4):
        segs += [("straight", 60.0 - 2 * R, 5.0), ("turn", 90.0, R, 5.0)]
    segs += [("hover", 3.0)]
    return _turtle(segs, xy, 40.0, hdg)


def _fig5(rng, scale=1.0):
    # Paper Fig. 5-like urban route: straight legs along "streets", turns, a spiral climb
    # 15 -> 60 m AGL, legs at 60 m; about 1.6 km.
    xy, hdg = _start(rng)
    segs = [("hover", 3.0),
            ("straight", 280.0, 8.0), ("turn", 90.0, 25.0, 8.0),
            ("straight", 180.0, 8.0), ("turn", -90.0, 25.0, 8.0),
            ("straight", 100.0, 8.0), ("turn", -90.0, 25.0, 6.0),
            ("spiral", -3.0, 30.0, 45.0, 6.0),
            ("straight", 220.0, 8.0), ("turn", 120.0, 25.0, 8.0),
            ("straight", 160.0, 8.0), ("hover", 3.0)]
    return _turtle(segs, xy, 15.0, hdg)


def _lissajous(rng, alt, ax, wx, ay, wy, drift, duration, yaw_amp):
    xy, hdg = _start(rng)
    t = _grid(duration)
    ph = rng.uniform(0, 2 * math.pi, 3)
    # ramp the manoeuvre in and out over 8 s (after/before 2 s of hover)
    ramp = np.clip(np.minimum(t - 2.0, duration - 2.0 - t) / 8.0, 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)
    u = ramp * (ax * np.sin(wx * t + ph[0]) - ax * np.sin(ph[0]))
    w = ramp * (ay * np.sin(wy * t + ph[1]) - ay * np.sin(ph[1]))
    fwd = np.cumsum(drift * ramp) / DENSE_HZ
    c, s = math.cos(hdg), math.sin(hdg)
    x = xy[0] + c * (u + fwd) - s * w
    y = xy[1] + s * (u + fwd) + c * w
    z = -(alt + 1.0 * ramp * np.sin(0.2 * t + ph[2]))
    yaw = hdg + yaw_amp * ramp * np.sin(0.15 * t)
    return t, np.stack([x, y, z], axis=1), yaw


def _fig3(rng, scale=1.0):
    # Paper Fig. 3-like: 15 m AGL, pitch and roll up to 14.5 deg (within +-15).
    return _lissajous(rng, 15.0, 8.5 * scale, 0.5, 12.0 * scale, 0.4, 2.0, 60.0, 0.5)


def _tilt30(rng, scale=1.0):
    # Aggressive: pitch and roll up to 29 deg (within +-30), 30 m AGL.
    return _lissajous(rng, 30.0, 20.0 * scale, 0.5, 28.0 * scale, 0.4, 3.0, 60.0, 0.6)


def _hover(rng, scale=1.0):
    # 60 s hover at 20 -> 30 m (slow smooth 10 m climb) with +-5 deg attitude wobble: the wobble
    # is what a multirotor does holding position, small horizontal accelerations (g tan 5 deg =
    # 0.86 m/s^2 at most), plus a +-3 deg yaw wobble.
    xy, hdg = _start(rng)
    duration = 60.0
    t = _grid(duration)
    freqs = np.array([0.31, 0.53, 0.87])            # Hz
    acc = scale * np.array([0.38, 0.28, 0.18])      # m/s^2 per component
    pos = np.zeros((len(t), 2))
    for k in range(2):
        ph = rng.uniform(0, 2 * math.pi, 3)
        for f, a, p in zip(freqs, acc, ph):
            w = 2 * math.pi * f * (1.0 + 0.05 * k)
            pos[:, k] += a / w ** 2 * (np.sin(w * t + p) - np.sin(p))
    s = np.clip((t - 10.0) / 40.0, 0.0, 1.0)
    z = -(20.0 + 10.0 * s * s * (3 - 2 * s))
    yaw = hdg + math.radians(3.0) * np.sin(2 * math.pi * 0.13 * t + rng.uniform(0, 6.28))
    return t, np.stack([xy[0] + pos[:, 0], xy[1] + pos[:, 1], z], axis=1), yaw


def _lowtex(rng, scale=1.0):
    # Straight legs long enough to cross the terrain's low-texture patches (fields, water),
    # 25 m AGL; see sim.terrain for where they are.
    xy, hdg = _start(rng)
    segs = [("hover", 3.0), ("straight", 400.0, 8.0), ("turn", 180.0, 20.0, 6.0),
            ("straight", 400.0, 8.0), ("hover", 3.0)]
    return _turtle(segs, xy, 25.0, hdg)


def _lighting(rng, scale=1.0):
    # A rectangle at 30 m flown while the light changes (cloud shadows, exposure steps):
    # generate_flight asks the renderer for it.
    xy, hdg = _start(rng)
    segs = [("hover", 3.0)]
    for L in (150.0, 80.0, 150.0, 80.0):
        segs += [("straight", L, 6.0), ("turn", 90.0, 10.0, 6.0)]
    segs += [("hover", 3.0)]
    return _turtle(segs, xy, 30.0, hdg)


def _long(rng, scale=1.0):
    # Map-aided fixes (issue 14): 6 shrinking laps of a 330 x 230 m rectangle (legs 20 m shorter
    # each lap) at 100 m AGL, 12 m/s on the legs and 8 m/s in the 30 m turns, about 5.3 km; fixed
    # heading (north first; the laps share the start corner) so it fits a 467 x 361 m orthophoto (NAIP as 0.5 m/px).
    segs = [("hover", 3.0)]
    for k in range(6):
        a, b = 230.0 - 20.0 * k, 330.0 - 20.0 * k
        for L in (a, b, a, b):
            segs += [("straight", L - 60.0, 12.0), ("turn", 90.0, 30.0, 8.0)]
    segs += [("hover", 3.0)]
    return _turtle(segs, (0.0, 0.0), 100.0, 0.0)


ROUTES: dict[str, RouteSpec] = {
    "square": RouteSpec("square", "60 m square at 40 m AGL, 5 m/s, rounded corners", _square),
    "fig5": RouteSpec("fig5", "paper Fig. 5-like urban route: legs, turns, spiral climb 15 -> 60 m, "
                      "about 1.7 km", _fig5, placement="any"),
    "fig3": RouteSpec("fig3", "paper Fig. 3-like: 15 m AGL, pitch/roll within +-15 deg, 60 s", _fig3,
                       max_tilt_deg=14.5),
    "tilt30": RouteSpec("tilt30", "pitch/roll within +-30 deg at 30 m AGL, 60 s", _tilt30,
                         max_tilt_deg=29.0),
    "hover": RouteSpec("hover", "60 s hover at 20 -> 30 m (slow 10 m climb), +-5 deg wobble", _hover,
                       turbulence_m=0.0, max_tilt_deg=5.0),
    "lowtex": RouteSpec("lowtex", "2 x 400 m legs at 25 m crossing low-texture areas", _lowtex,
                        placement="lowtex"),
    "lighting": RouteSpec("lighting", "150 x 80 m rectangle at 30 m under changing light", _lighting,
                          lighting=True),
    "long": RouteSpec("long", "6 shrinking laps of a 330 x 230 m rectangle at 100 m AGL, 12 m/s, "
                      "about 5.3 km (map-aided fixes)", _long, placement="any"),
}


# --------------------------------------------------------------------------------------------
def _gauss_smooth(a: np.ndarray, sigma_s: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 on the dense grid, edges padded with the end values."""
    if sigma_s <= 0:
        return a.copy()
    sig = sigma_s * DENSE_HZ
    half = int(4 * sig)
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sig) ** 2)
    k /= k.sum()
    a2 = a.reshape(len(a), -1)
    out = np.empty_like(a2, dtype=float)
    for j in range(a2.shape[1]):
        padded = np.concatenate([np.full(half, a2[0, j]), a2[:, j], np.full(half, a2[-1, j])])
        out[:, j] = np.convolve(padded, k, mode="valid")
    return out.reshape(a.shape)


def attitude_from_acceleration(acc: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw such that body -Z is along the specific force a - g (NED).

    acc (N, 3) m/s^2 NED, yaw (N,) rad. With R = Rz(yaw) Ry(pitch) Rx(roll), the body z axis in
    NED is R e3; in the yaw-rotated frame it is (cos r sin p, -sin r, cos r cos p)."""
    f = acc - np.array([0.0, 0.0, G])
    zb = -f / np.linalg.norm(f, axis=1, keepdims=True)
    c, s = np.cos(yaw), np.sin(yaw)
    zx = c * zb[:, 0] + s * zb[:, 1]
    zy = -s * zb[:, 0] + c * zb[:, 1]
    zz = zb[:, 2]
    roll = -np.arcsin(np.clip(zy, -1, 1))
    pitch = np.arctan2(zx, zz)
    return np.stack([roll, pitch, yaw], axis=1)


def _rotations(att: np.ndarray) -> np.ndarray:
    r, p, y = att[:, 0], att[:, 1], att[:, 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((len(att), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def body_rates(att: np.ndarray, dt: float) -> np.ndarray:
    """(N, 3) body angular rates p, q, r (rad/s) from attitudes sampled every dt seconds."""
    R = _rotations(att)
    dR = np.gradient(R, dt, axis=0)
    W = np.einsum("nji,njk->nik", R, dR)            # R^T dR/dt = [w]x
    return np.stack([(W[:, 2, 1] - W[:, 1, 2]) / 2, (W[:, 0, 2] - W[:, 2, 0]) / 2,
                     (W[:, 1, 0] - W[:, 0, 1]) / 2], axis=1)


def dense_trajectory(route: str, seed: int = 0) -> Trajectory:
    """The route on the dense 400 Hz grid (see module docstring).

    Routes with a tilt target (fig3, tilt30, hover) scale their manoeuvre so that the largest
    |roll| or |pitch| is that target (bisection on the amplitude; turbulence included)."""
    if route not in ROUTES:
        raise ValueError(f"unknown route {route!r}; choose one of: {', '.join(ROUTES)}")
    spec = ROUTES[route]
    if spec.max_tilt_deg is None:
        return _compute(spec, seed, 1.0)
    lo, hi = 0.0, 3.0
    best = None
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        tr = _compute(spec, seed, mid)
        tilt = float(np.degrees(np.abs(tr.attitude[:, :2]).max()))
        if tilt > spec.max_tilt_deg:
            hi = mid
        else:
            lo, best = mid, tr
        if best is not None and spec.max_tilt_deg - tilt < 0.05 and tilt <= spec.max_tilt_deg:
            break
    return best if best is not None else _compute(spec, seed, lo)


def _compute(spec: RouteSpec, seed: int, scale: float) -> Trajectory:
    rng = np.random.default_rng([seed, sum(map(ord, spec.name))])
    t, pos, yaw = spec.build(rng, scale)
    if spec.turbulence_m > 0:
        noise = _gauss_smooth(rng.standard_normal((len(t), 2)), 1.0)
        noise *= spec.turbulence_m / max(noise.std(), 1e-9)
        pos = pos.copy()
        pos[:, :2] += noise - noise[0]
    pos = _gauss_smooth(pos, spec.smooth_s)
    yaw = _gauss_smooth(np.unwrap(yaw), spec.smooth_s)
    dt = 1.0 / DENSE_HZ
    vel = np.gradient(pos, dt, axis=0, edge_order=2)
    acc = np.gradient(vel, dt, axis=0, edge_order=2)
    acc[:3] = acc[3]            # one-sided differences at the ends: hold the first interior value
    acc[-3:] = acc[-4]
    att = attitude_from_acceleration(acc, yaw)
    rates = body_rates(att, dt)
    rates[:3] = rates[3]
    rates[-3:] = rates[-4]
    return Trajectory(t, pos, vel, acc, att, rates, spec.name)


def make_trajectory(route: str, seed: int = 0, fps: float = 30.0) -> Trajectory:
    """The route sampled at ``fps`` (frame times t = i / fps), see :class:`Trajectory`."""
    if not fps > 0:
        raise ValueError(f"fps = {fps!r} must be > 0")
    d = dense_trajectory(route, seed)
    n = int(math.floor(d.duration * fps)) + 1
    return d.sample(np.arange(n) / fps)


def default_camera() -> Camera:
    """640x480, fx = fy = 500 px, nadir mount (the issue's figures use this)."""
    return Camera(640, 480, 500.0, 500.0, 319.5, 239.5)


# --------------------------------------------------------------------------------------------
# Placement over the terrain
# --------------------------------------------------------------------------------------------
def _shift(tr: Trajectory, d_ne) -> Trajectory:
    P = tr.position.copy()
    P[:, 0] += d_ne[0]
    P[:, 1] += d_ne[1]
    return Trajectory(tr.t, P, tr.velocity, tr.acceleration, tr.attitude, tr.rates, tr.route)


def fit_to_map(tr: Trajectory, terrain) -> Trajectory:
    """Move the route so its bounding box is centred on a finite map (OrthoTerrain); raise
    ValueError naming the sizes if the route does not fit on it."""
    shape = getattr(terrain, "shape", None)
    if shape is None:
        return tr
    H, W = shape
    n0, e0, mpp = terrain.n0, terrain.e0, terrain.mpp
    lo, hi = tr.position[:, :2].min(axis=0), tr.position[:, :2].max(axis=0)
    centre_map = np.array([n0 + H * mpp / 2, e0 + W * mpp / 2])
    tr = _shift(tr, centre_map - (lo + hi) / 2)
    alt = float(-tr.position[:, 2].min())
    need = hi - lo + alt                          # about half a footprint on each side
    have = np.array([H * mpp, W * mpp])
    if np.any(need > have):
        raise ValueError(f"route {tr.route!r} needs about {need[0]:.0f} x {need[1]:.0f} m (north x east, "
                         f"with the camera footprint) but the map covers {have[0]:.0f} x {have[1]:.0f} m; "
                         "use a bigger map, a shorter --seconds or another route")
    return tr


def place_over_low_texture(tr: Trajectory, terrain, seed: int, target: float = 0.35,
                           spread_m: float = 600.0) -> Trajectory:
    """Shift the route (a grid of candidate offsets) so that about ``target`` of its path lies
    over low-texture ground (parks, ponds, plain roofs and asphalt): texture = intensity
    standard deviation of a 12 x 12 m patch sampled at 1 m under each path point (every 10 m
    of path, at least 12 points); "low" = below the 15th percentile of all candidates' patches.
    ``target = 0`` places the route over textured ground."""
    rng = np.random.default_rng([seed, 99])
    L = tr.path_length()
    n_pts = max(12, int(L / 10.0))
    idx = np.unique(np.linspace(0, len(tr) - 1, n_pts).astype(int))
    pts = tr.position[idx, :2]
    gx, gy = np.meshgrid(np.linspace(-6, 6, 9), np.linspace(-6, 6, 9))
    base = rng.uniform(-spread_m, spread_m, 2)
    offs = [base + np.array([a, b]) for a in np.linspace(-spread_m, spread_m, 7)
            for b in np.linspace(-spread_m, spread_m, 7)]
    stds = []
    for o in offs:
        n = (pts[:, 0:1] + o[0] + gx.ravel()[None]).ravel()
        e = (pts[:, 1:2] + o[1] + gy.ravel()[None]).ravel()
        v = np.asarray(terrain.sample(n, e, np.full(n.shape, 1.0)), float).reshape(len(pts), -1)
        stds.append(v.std(axis=1))
    thr = np.percentile(np.concatenate(stds), 15)
    frac = np.array([(s < thr).mean() for s in stds])
    if target <= 0:   # textured: fewest low-texture points, then the most texture overall
        score = frac - 1e-3 * np.array([np.median(s) for s in stds]) / max(float(thr), 1e-9)
    else:
        score = np.abs(frac - target)
    return _shift(tr, offs[int(np.argmin(score))])


# --------------------------------------------------------------------------------------------
# Flight folder generation
# --------------------------------------------------------------------------------------------
PRESETS = ("hard", "clean")


def _telemetry_rows(tr_dense: Trajectory, duration: float, preset: str, seed: int, terrain,
                    relief: bool = True):
    """Sorted telemetry rows (t, roll, pitch, yaw, altitude) with None for missing cells, and a
    description. See the module docstring for the presets."""
    rng = np.random.default_rng([seed, 4242])
    t_lo, t_hi = -0.2, duration + 0.2
    rows = []

    def agl(s: Trajectory) -> np.ndarray:
        if not (relief and getattr(terrain, "has_relief", False)):
            return -s.position[:, 2]                  # the renderer's ground is the plane z = 0
        return -s.position[:, 2] - np.asarray(terrain.height(s.position[:, 0], s.position[:, 1]), float)

    if preset == "clean":
        ta = np.arange(t_lo, t_hi, 1 / 50.0)
        s = tr_dense.sample(ta)
        h = agl(s)
        for k in range(len(ta)):
            rows.append((ta[k], s.attitude[k, 0], s.attitude[k, 1], wrap_pi(s.attitude[k, 2]), h[k]))
        info = {"attitude": "50 Hz, exact", "altitude": "50 Hz, exact height above the ground"}
        return rows, info
    lat, sig_att = 0.010, math.radians(0.25)
    ta = np.arange(t_lo, t_hi, 1 / 50.0) + rng.uniform(0, 0.02)
    s = tr_dense.sample(ta - lat)                     # stamped t, measured at t - 10 ms
    att = s.attitude + rng.normal(0, sig_att, s.attitude.shape)
    for k in range(len(ta)):
        rows.append((ta[k], att[k, 0], att[k, 1], wrap_pi(att[k, 2]), None))
    th = np.arange(t_lo, t_hi, 1 / 20.0) + rng.uniform(0, 0.05)
    h = agl(tr_dense.sample(th))
    meas = h + rng.normal(0, 1, len(h)) * (0.03 + 0.005 * h)
    glitch = rng.random(len(h)) < 1 / 150.0           # about one every 7.5 s
    glitch[:10] = False                               # not during initialisation
    factor = np.where(rng.random(len(h)) < 0.5, rng.uniform(0.25, 0.6, len(h)), rng.uniform(1.6, 3.0, len(h)))
    meas = np.where(glitch, h * factor, meas)
    for k in range(len(th)):
        rows.append((th[k], None, None, None, max(float(meas[k]), 0.05)))
    rows.sort(key=lambda r: r[0])
    info = {"attitude": "50 Hz, stamped 10 ms late, 0.25 deg 1-sigma noise per axis",
            "altitude": "rangefinder 20 Hz, AGL (vertical), 1-sigma 3 cm + 0.5 %, "
                        f"{int(glitch.sum())} one-sample glitches (x0.25-0.6 or x1.6-3)",
            "glitch_times": [round(float(x), 3) for x in th[glitch]]}
    return rows, info


def generate_flight(route: str, out_dir, seed: int = 0, preset: str = "hard", fps: float = 30.0,
                    duration: float | None = None, camera: Camera | None = None, terrain=None,
                    progress: bool = True, overwrite: bool = False,
                    frame_range: tuple[int, int] | None = None,
                    origin_latlon: tuple[float, float] | None = None) -> Path:
    """Render a scripted flight into a flight folder; returns its path.

    route: a key of ROUTES. seed: everything random (placement, turbulence, telemetry noise,
    renderer noise and exposure) follows from it. preset: "hard" or "clean" (module docstring).
    fps: frame rate. duration: only the first ``duration`` seconds (None = whole route).
    camera: default :func:`default_camera` (640x480, f = 500 px). terrain: a sim.terrain terrain
    (default ProceduralTerrain(seed)). progress: tqdm bar on stderr. frame_range: (start, stop)
    renders only those frames (telemetry and ground truth are complete): render a long flight
    in parts in parallel and join them with :func:`merge_flight_parts` (every frame is a pure
    function of the seed and its index, so the result is the same as one pass).
    origin_latlon: (lat, lon) deg of the terrain's NED (0, 0) (the world is the tangent plane
    there); given, the folder gets a georef.yaml with the lat/lon of the first frame's ground
    point (docs/flight-format.md).
    """
    from sim.render import Renderer, RenderOptions
    from sim.terrain import ProceduralTerrain
    from companion.core.types import Attitude

    if preset not in PRESETS:
        raise ValueError(f"preset = {preset!r}; choose one of: {', '.join(PRESETS)}")
    if not fps > 0:
        raise ValueError(f"fps = {fps!r} must be > 0")
    if duration is not None and not duration > 0:
        raise ValueError(f"duration = {duration!r} s must be > 0")
    check_flight_target(out_dir, overwrite)       # before the placement search and the telemetry
    camera = camera or default_camera()
    terrain = terrain if terrain is not None else ProceduralTerrain(seed=seed)
    dense = dense_trajectory(route, seed)
    if getattr(terrain, "shape", None) is None and ROUTES[route].placement != "any":
        # an unbounded terrain: move the route to ground that suits it (see RouteSpec.placement)
        target = 0.35 if ROUTES[route].placement == "lowtex" else 0.0
        moved = place_over_low_texture(dense if duration is None else dense.truncate(duration),
                                       terrain, seed, target=target)
        dense = _shift(dense, moved.position[0, :2] - dense.position[0, :2])
    full = dense                                   # telemetry runs a little past the last frame
    if duration is not None:
        dense = dense.truncate(duration)
    shifted = fit_to_map(dense, terrain)
    if shifted is not dense:
        full = _shift(full, shifted.position[0, :2] - dense.position[0, :2])
        dense = shifted
    n_frames = int(math.floor(dense.duration * fps + 1e-9)) + 1
    frames = dense.sample(np.arange(n_frames) / fps)

    if preset == "hard":
        opts = RenderOptions.hard(seed)
        if ROUTES[route].lighting:
            # lighting changes: larger and more frequent exposure steps and drift (a global
            # brightness change per frame: cloud shadows moving across the view are not modelled)
            opts = opts.replace(ae_step=0.45, ae_step_period_s=2.5, ae_drift=0.25, ae_drift_period_s=15.0)
        image_format, quality = "jpg", int(opts.jpeg_quality or 85)
        opts = opts.replace(jpeg_quality=None, fps=float(fps))   # the writer does the (one) JPEG
    else:
        opts = RenderOptions.clean().replace(fps=float(fps))
        if ROUTES[route].lighting:
            opts = opts.replace(auto_exposure=True, ae_step=0.45, ae_step_period_s=2.5, ae_drift=0.25,
                                ae_drift_period_s=15.0)
        image_format, quality = "png", 95
    renderer = Renderer(terrain, opts)
    rows, tel_info = _telemetry_rows(full, dense.duration, preset, seed, terrain, relief=opts.relief)
    meta = {
        "generator": "sim.flights.generate_flight",
        "route": route, "description": ROUTES[route].description, "seed": int(seed),
        "preset": preset, "fps": float(fps), "frames": int(n_frames),
        "duration_s": round(float(dense.duration), 3),
        "path_length_m": round(float(frames.path_length()), 2),
        "terrain": type(terrain).__name__ + (f"(seed={seed})" if hasattr(terrain, "seed") else
                                             f"({getattr(terrain, 'source', '')})"),
        "mpp": float(terrain.mpp),
        "telemetry": tel_info,
        "render": {k: v for k, v in opts.__dict__.items()},
        "image_format": image_format, "jpeg_quality": quality if image_format == "jpg" else None,
        "groundtruth": "frame times, true optical-centre position (NED) and body attitude",
    }
    out = Path(out_dir)
    georef = None
    if origin_latlon is not None:
        from companion.core.map.georef import ne_to_latlon
        from companion.io.flight import Georef
        lat, lon = ne_to_latlon(frames.position[0, :2], float(origin_latlon[0]), float(origin_latlon[1]))
        georef = Georef(round(float(lat), 9), round(float(lon), 9), 0.0)
        meta["origin_latlon"] = [float(origin_latlon[0]), float(origin_latlon[1])]
    bar = None
    if progress:
        from tqdm import tqdm
        i0, i1 = frame_range if frame_range is not None else (0, n_frames)
        bar = tqdm(total=max(0, min(i1, n_frames) - i0), unit="frame", desc=f"render {route}",
                   dynamic_ncols=True)
    try:
        with FlightWriter(out, camera, image_format=image_format, jpeg_quality=quality, meta=meta,
                          overwrite=overwrite, georef=georef) as w:
            for row in rows:
                r, p, y, h = row[1:]
                w.add_telemetry(row[0], r, p, y, h)
            q = quat_xyzw_from_euler(frames.attitude[:, 0], frames.attitude[:, 1], frames.attitude[:, 2])
            for i in range(n_frames):
                w.add_groundtruth(frames.t[i], frames.position[i], q[i])
            i0, i1 = frame_range if frame_range is not None else (0, n_frames)
            for i in range(max(0, i0), min(i1, n_frames)):
                att = Attitude(*(float(a) for a in frames.attitude[i]))
                img = renderer.render(camera, frames.position[i], att, velocity_ned=frames.velocity[i],
                                      rates=frames.rates[i], frame_index=i)
                w.add_frame(frames.t[i], img, index=i)
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out


def merge_flight_parts(main_dir, part_dir) -> int:
    """Append the frames of ``part_dir`` (rendered with ``frame_range=(start, ...)``) to the flight
    in ``main_dir``, which must hold exactly frames 0 .. start-1 of the same route, seed and
    preset. Moves the image files; returns the number of frames in the merged flight."""
    import shutil
    main, part = Path(main_dir), Path(part_dir)
    rows_main = (main / "frames.csv").read_text().splitlines()
    rows_part = (part / "frames.csv").read_text().splitlines()[1:]
    if not rows_part:
        return len(rows_main) - 1
    first = rows_part[0].split(",")[1]
    start = int(Path(first).stem.split("_")[1])
    if len(rows_main) - 1 != start:
        raise ValueError(f"{main} has {len(rows_main) - 1} frames but {part} starts at frame {start}")
    if (main / "telemetry.csv").read_bytes() != (part / "telemetry.csv").read_bytes():
        raise ValueError(f"{main} and {part} are not parts of the same flight (telemetry differs)")
    for r in rows_part:
        f = r.split(",")[1]
        shutil.move(str(part / f), str(main / f))
    with open(main / "frames.csv", "a") as fh:
        fh.write("\n".join(rows_part) + "\n")
    return len(rows_main) - 1 + len(rows_part)
