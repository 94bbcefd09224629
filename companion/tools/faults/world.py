"""The fault rig's world: a known truth, and the frames a downward camera sees of it.

companion's own synthetic ground (companion.core.odometry.synthetic.PlanarWorld: a procedural
texture on a flat plane, one homography warp per frame), not the SITL's renderer: companion never
imports sim, and a fault suite wants a truth that is exact (no physics, no controller) and
frames that are cheap (a 640x480 warp is a few ms). The vehicle flies a circle at ``speed`` m/s
and ``height`` m with a slow attitude wobble; optional climbs (for the altitude faults) and a
uniform "water" patch on its path (texture loss). Pure: no I/O, no clocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.geometry import Camera, wrap_pi
from companion.core.odometry.synthetic import PlanarWorld, procedural_texture
from companion.core.types import Attitude

__all__ = ["Flight", "FaultWorld", "Truth"]


@dataclass(frozen=True)
class Truth:
    t: float
    pos: np.ndarray          # (3,) NED of the camera, m (ground at z = 0)
    att: Attitude            # true attitude, rad
    height: float            # m above the ground


@dataclass(frozen=True)
class Flight:
    """The path: a circle of ``radius`` m around (0, 0), started at its south point heading
    east, at ``speed`` m/s and ``height`` m; ``climbs``: (t0, t1, dh) segments where the height
    changes linearly by dh m; ``tilt_deg``: the wobble's amplitude."""
    speed: float = 5.0
    height: float = 25.0
    radius: float = 60.0
    tilt_deg: float = 4.0
    climbs: tuple = ()

    def height_at(self, t: float) -> float:
        h = self.height
        for t0, t1, dh in self.climbs:
            if t >= t1:
                h += dh
            elif t > t0:
                h += dh * (t - t0) / (t1 - t0)
        return h

    def truth(self, t: float) -> Truth:
        a = self.speed * t / self.radius
        n = -self.radius * math.cos(a)
        e = self.radius * math.sin(a)
        tilt = math.radians(self.tilt_deg)
        roll = tilt * math.sin(2 * math.pi * 0.37 * t + 0.3)
        pitch = tilt * math.sin(2 * math.pi * 0.23 * t + 1.1)
        yaw = wrap_pi(math.radians(20.0) + 0.3 * math.sin(2 * math.pi * t / 40.0))
        h = self.height_at(t)
        return Truth(t, np.array([n, e, -h]), Attitude(roll, pitch, yaw), h)


class FaultWorld:
    """Frames of the flight: ``render(truth)`` -> (H, W) uint8. ``water``: (north, east, radius)
    discs of uniform ground (a textureless patch: water, fresh snow, uniform grass)."""

    def __init__(self, camera: Camera, texture_px: int = 4096, m_per_px: float = 0.05,
                 seed: int = 0, water: tuple = ()):
        tex = procedural_texture(texture_px, seed)
        self.water = tuple(water)
        if water:
            rng = np.random.default_rng(seed + 1)
            flat = np.clip(118 + cv2.GaussianBlur(rng.normal(0, 0.6, tex.shape).astype(np.float32),
                                                  (0, 0), 6.0), 0, 255).astype(np.uint8)
            yy, xx = np.mgrid[0:texture_px, 0:texture_px]
            for n, e, r in water:
                col, row = e / m_per_px + texture_px / 2, texture_px / 2 - n / m_per_px
                disc = (xx - col) ** 2 + (yy - row) ** 2 <= (r / m_per_px) ** 2
                tex[disc] = flat[disc]
        self.ground = PlanarWorld(tex, m_per_px)
        self.camera = camera

    def render(self, truth: Truth) -> np.ndarray:
        return self.ground.render(self.camera, truth.pos, truth.att)

    def over_water(self, truth: Truth, margin: float = 0.0) -> bool:
        """The camera's nadir point is within a water disc (+ ``margin`` m)."""
        n, e = truth.pos[0], truth.pos[1]
        return any((n - wn) ** 2 + (e - we) ** 2 <= (r + margin) ** 2 for wn, we, r in self.water)
