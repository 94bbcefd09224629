"""Ground models for the planar world renderer: a procedural urban scene and user orthophotos.

Both terrains share one protocol (what :class:`sim.render.Renderer` and the tests use):

* ``mpp`` -- metres per pixel of pyramid level 0; level ``L`` has ``mpp * 2**L``.
* ``sample(north, east, footprint_m) -> float32`` -- anti-aliased intensity (DN, 0..255) at NED
  ground coordinates (metres). The pyramid level is chosen per point from the ground footprint
  (``lambda = log2(footprint / mpp)``), bilinear inside a level, linear between the two nearest
  levels (trilinear).
* ``height(north, east) -> float64`` -- terrain height above the datum in metres (up positive, so
  the ground surface is at NED ``z = -height``). 0 for a flat terrain.

Internally every level is cut into square tiles of ``tile_size`` pixels stored with a one-pixel
apron (``(T+1, T+1)`` samples, the last row/column repeats the first of the neighbour tile), so
bilinear sampling never needs two tiles. Tiles live in an LRU :class:`TileCache` (a fixed
``(capacity, T+1, T+1)`` atlas) and are made on demand: nothing larger than a tile is ever
generated, so the procedural world is unbounded. Procedural tiles are also kept on disk for the
next process (sim/tile_store.py: ``~/.cache/companion/sim-tiles``, ``COMPANION_SIM_TILE_CACHE``).

Pixel convention of every level: level pixel ``(row, col)`` has its centre at
``north = n0 + (row + 0.5) * s_L``, ``east = e0 + (col + 0.5) * s_L`` (rows grow northwards);
``(n0, e0)`` is the south-west corner of the terrain's data (0, 0 for the procedural world).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
from numba import njit

from sim import tile_store

__all__ = ["TileCache", "TiledTerrain", "ProceduralTerrain", "OrthoTerrain"]


# ------------------------------------------------------------------------------------------------
# Tile cache and the shared sampler (numba)
# ------------------------------------------------------------------------------------------------

class TileCache:
    """LRU cache of ``(T+1, T+1)`` float32 tiles keyed by ``(level, ty, tx)``.

    ``make(level, ty, tx)`` produces a tile. :meth:`prepare` makes sure every tile of the given
    per-level index ranges is resident and returns the arrays the numba sampler reads:
    ``atlas (capacity, T+1, T+1)``, ``lut (n,) int32`` (slot of each tile, -1 = none) and
    ``linfo (levels, 5) int64`` rows ``[lut offset, ty0, tx0, ny, nx]``.
    """

    def __init__(self, make, tile_size: int, levels: int, capacity: int = 192):
        self.make = make
        self.T = int(tile_size)
        self.levels = int(levels)
        self.atlas = np.zeros((capacity, self.T + 1, self.T + 1), np.float32)
        self._slot: OrderedDict = OrderedDict()
        self._free = list(range(capacity - 1, -1, -1))
        self.generated = 0

    def _grow(self, need: int) -> None:
        cap = self.atlas.shape[0]
        new_cap = max(need, 2 * cap)
        atlas = np.zeros((new_cap, self.T + 1, self.T + 1), np.float32)
        atlas[:cap] = self.atlas
        self.atlas = atlas
        self._free.extend(range(new_cap - 1, cap - 1, -1))

    def prepare(self, ranges: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ranges: level -> (ty0, ty1, tx0, tx1) inclusive tile indices."""
        linfo = np.zeros((self.levels, 5), np.int64)
        keys = []
        off = 0
        for L in range(self.levels):
            if L not in ranges:
                continue
            ty0, ty1, tx0, tx1 = (int(v) for v in ranges[L])
            ny, nx = ty1 - ty0 + 1, tx1 - tx0 + 1
            if ny <= 0 or nx <= 0:
                continue
            linfo[L] = (off, ty0, tx0, ny, nx)
            off += ny * nx
            keys.extend((L, ty, tx) for ty in range(ty0, ty1 + 1) for tx in range(tx0, tx1 + 1))
        if len(keys) > self.atlas.shape[0]:
            self._grow(len(keys))
        for k in keys:                      # mark the needed resident tiles most recent
            if k in self._slot:
                self._slot.move_to_end(k)
        lut = np.empty(off, np.int32)
        i = 0
        for k in keys:
            s = self._slot.get(k)
            if s is None:
                if self._free:
                    s = self._free.pop()
                else:                       # evict the least recently used (never a needed one:
                    _, s = self._slot.popitem(last=False)   # those were moved to the end)
                self.atlas[s] = self.make(*k)
                self.generated += 1
                self._slot[k] = s
            else:
                self._slot.move_to_end(k)
            lut[i] = s
            i += 1
        return self.atlas, lut, linfo


@njit(cache=True, nogil=True, inline="always")
def _tile_bilinear(atlas, lut, linfo, L, x, y, T):
    """Bilinear sample of level ``L`` at level pixel coords (x = col, y = row). NaN if not resident."""
    ny = linfo[L, 3]
    nx = linfo[L, 4]
    fx = math.floor(x / T)
    fy = math.floor(y / T)
    jx = int(fx) - linfo[L, 2]
    jy = int(fy) - linfo[L, 1]
    if jx < 0 or jy < 0 or jx >= nx or jy >= ny:
        return np.nan
    # (no check of the slot: prepare() fills every entry; a data-dependent early return here
    # makes numba's code ~6x slower)
    s = lut[linfo[L, 0] + jy * nx + jx]
    lx = x - fx * T
    ly = y - fy * T
    ix = min(int(lx), T - 1)
    iy = min(int(ly), T - 1)
    ax = lx - ix
    ay = ly - iy
    v00 = atlas[s, iy, ix]
    v01 = atlas[s, iy, ix + 1]
    v10 = atlas[s, iy + 1, ix]
    v11 = atlas[s, iy + 1, ix + 1]
    return (v00 * (1.0 - ax) + v01 * ax) * (1.0 - ay) + (v10 * (1.0 - ax) + v11 * ax) * ay


@njit(cache=True, nogil=True, inline="always")
def _trilinear(atlas, lut, linfo, n, e, lam, n0, e0, mpp, T, nlev):
    """Intensity at ground (n, e) for continuous level ``lam`` (clamped to [0, nlev-1])."""
    if lam < 0.0:
        lam = 0.0
    top = nlev - 1
    if lam > top:
        lam = top
    L = int(lam)
    if L > top - 1:
        L = top - 1 if top >= 1 else 0
    f = lam - L
    if top == 0:
        f = 0.0
    s = mpp * (1 << L)
    v = 0.0
    if f < 0.999:
        v = _tile_bilinear(atlas, lut, linfo, L, (e - e0) / s - 0.5, (n - n0) / s - 0.5, T)
        if f <= 0.001:
            return v
    s2 = s * 2.0
    v2 = _tile_bilinear(atlas, lut, linfo, L + 1, (e - e0) / s2 - 0.5, (n - n0) / s2 - 0.5, T)
    if f >= 0.999:
        return v2
    return v * (1.0 - f) + v2 * f


@njit(cache=True, nogil=True)
def _sample_points(atlas, lut, linfo, n, e, lam, n0, e0, mpp, T, nlev, out):
    for i in range(n.shape[0]):
        out[i] = _trilinear(atlas, lut, linfo, n[i], e[i], lam[i], n0, e0, mpp, T, nlev)


def tile_ranges(n: np.ndarray, e: np.ndarray, lam: np.ndarray, n0: float, e0: float, mpp: float,
                T: int, nlev: int, margin_px: float = 2.0) -> dict:
    """Per-level inclusive tile index ranges needed to sample points (n, e) at levels ``lam``
    (each point needs floor(lam) and floor(lam)+1 after clamping)."""
    n = np.asarray(n, float)
    lam = np.clip(np.broadcast_to(np.asarray(lam, float), n.shape).ravel(), 0.0, nlev - 1)
    n = n.ravel()
    e = np.asarray(e, float).ravel()
    ok = np.isfinite(n) & np.isfinite(e) & np.isfinite(lam)
    n, e, lam = n[ok], e[ok], lam[ok]
    out = {}
    if n.size == 0:
        return out
    base = np.minimum(np.floor(lam).astype(int), max(nlev - 2, 0))
    for L in range(nlev):
        m = (base == L) | (base + 1 == L)
        if not m.any():
            continue
        s = mpp * 2.0 ** L
        x = (e[m] - e0) / s - 0.5
        y = (n[m] - n0) / s - 0.5
        out[L] = (int(math.floor((y.min() - margin_px) / T)), int(math.floor((y.max() + margin_px) / T)),
                  int(math.floor((x.min() - margin_px) / T)), int(math.floor((x.max() + margin_px) / T)))
    return out


def _check_mpp(mpp) -> float:
    try:
        v = float(mpp)
    except (TypeError, ValueError):
        raise ValueError(f"terrain: mpp = {mpp!r} is not a number (metres per pixel, > 0)") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"terrain: mpp = {mpp!r} must be a finite number > 0 (metres per pixel)")
    return v


class TiledTerrain:
    """Base of the terrains: tiles per level, LRU cache, anti-aliased :meth:`sample`.

    Subclasses set ``mpp``, ``levels``, ``tile_size``, ``n0``, ``e0``, ``fill`` and implement
    ``_make_tile(level, ty, tx) -> (T+1, T+1) float32`` and :meth:`height`.
    """
    mpp: float
    levels: int
    tile_size: int
    n0: float = 0.0
    e0: float = 0.0
    fill: float = 128.0
    has_relief: bool = False

    def _init_cache(self, capacity: int = 192) -> None:
        self.cache = TileCache(self._make_tile, self.tile_size, self.levels, capacity)

    def level_of(self, footprint_m) -> np.ndarray:
        """Continuous pyramid level for a ground footprint (m per image pixel)."""
        fp = np.maximum(np.asarray(footprint_m, float), 1e-9)
        return np.log2(fp / self.mpp)

    def sample(self, north, east, footprint_m=None) -> np.ndarray:
        """Anti-aliased intensity at NED ground points.

        north, east: arrays of equal shape (metres). footprint_m: ground size of one output pixel
        (metres; scalar or same shape); None = level 0. Returns float32 of the same shape, DN 0..255.
        """
        n = np.asarray(north, float)
        e = np.asarray(east, float)
        if n.shape != e.shape:
            raise ValueError(f"sample: north shape {n.shape} != east shape {e.shape}")
        if footprint_m is None:
            lam = np.zeros(n.shape)
        else:
            lam = np.broadcast_to(self.level_of(footprint_m), n.shape)
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(e)) and np.all(np.isfinite(lam))):
            raise ValueError("sample: north, east and footprint_m must be finite")
        rng = tile_ranges(n, e, lam, self.n0, self.e0, self.mpp, self.tile_size, self.levels)
        atlas, lut, linfo = self.cache.prepare(rng)
        out = np.empty(n.size, np.float64)
        _sample_points(atlas, lut, linfo, n.ravel(), e.ravel(), np.ascontiguousarray(lam, float).ravel(),
                       float(self.n0), float(self.e0), float(self.mpp), self.tile_size, self.levels, out)
        return out.reshape(n.shape).astype(np.float32)

    def level_image(self, level: int, north_range, east_range) -> np.ndarray:
        """Pixels of one pyramid level covering a ground box (for pictures and tests), rows
        north-up (first row = northmost). Returns float32 (H, W)."""
        s = self.mpp * 2.0 ** level
        n = np.arange(north_range[1] - s / 2, north_range[0], -s)
        e = np.arange(east_range[0] + s / 2, east_range[1], s)
        N, E = np.meshgrid(n, e, indexing="ij")
        return self.sample(N, E, np.full(N.shape, s))

    def height(self, north, east) -> np.ndarray:
        n = np.asarray(north, float)
        return np.zeros(n.shape)

    def mosaic(self, level: int, rng) -> tuple[np.ndarray, tuple[int, int]]:
        """A contiguous uint8 image (tiles rounded) of level ``level`` covering tile range ``rng`` = (ty0, ty1,
        tx0, tx1) inclusive (rows growing north; level pixel (ty0*T, tx0*T) at index (0, 0)), for
        cv2.remap. Returns (image, (ty0', tx0')) with the origin snapped to a multiple of 4 tiles. The
        last mosaic of each level is kept and reused while the asked range fits it (same origin)."""
        T = self.tile_size
        cache = self.__dict__.setdefault("_mosaics", {})
        if rng is None:
            rng = (0, 0, 0, 0)
        ty0, ty1, tx0, tx1 = (int(v) for v in rng)
        # the origin is snapped to a multiple of B tiles, so that the same view always gets the
        # same origin whatever was rendered before (bit-exact determinism of warps that compute
        # coordinates relative to the mosaic). Only the asked tiles are filled in (the rest holds
        # the fill value and is never sampled); the far end gets one tile of slack once the view
        # has moved, so a flight reuses the mosaic and just fills in new tiles.
        B = 4
        need = (ty0, ty1, tx0, tx1)
        ty0 = (ty0 // B) * B
        tx0 = (tx0 // B) * B
        hit = cache.get(level)
        if hit is not None:
            (a0, a1, b0, b1), img, filled = hit
            if a0 == ty0 and need[1] <= a1 and b0 == tx0 and need[3] <= b1:
                self._fill_mosaic(level, img, filled, a0, b0, need)
                return img, (a0, b0)
        slack = 1 if hit is not None else 0
        ty1, tx1 = ty1 + slack, tx1 + slack
        ny, nx = ty1 - ty0 + 1, tx1 - tx0 + 1
        if ny * T >= 32000 or nx * T >= 32000:
            raise ValueError(f"mosaic: level {level} range {rng} is too large for one remap "
                             f"({ny * T}x{nx * T} px); is the camera looking at the horizon?")
        img = np.full((ny * T + 1, nx * T + 1), round(self.fill), np.uint8)
        filled = np.zeros((ny, nx), bool)
        self._fill_mosaic(level, img, filled, ty0, tx0, need)
        cache[level] = ((ty0, ty1, tx0, tx1), img, filled)
        return img, (ty0, tx0)

    def _fill_mosaic(self, level, img, filled, ty0, tx0, need) -> None:
        T = self.tile_size
        for ty in range(need[0], need[1] + 1):
            for tx in range(need[2], need[3] + 1):
                jy, jx = ty - ty0, tx - tx0
                if not filled[jy, jx]:
                    img[jy * T:jy * T + T + 1, jx * T:jx * T + T + 1] = np.clip(
                        np.rint(self.tile(level, ty, tx)), 0, 255)
                    filled[jy, jx] = True

    def tile(self, level: int, ty: int, tx: int) -> np.ndarray:
        """One (T+1, T+1) float32 tile (through the LRU cache)."""
        key = (int(level), int(ty), int(tx))
        c = self.cache
        s = c._slot.get(key)
        if s is not None:
            c._slot.move_to_end(key)
            return c.atlas[s]
        _, lut, _ = c.prepare({key[0]: (key[1], key[1], key[2], key[2])})
        return c.atlas[lut[0]]


# ------------------------------------------------------------------------------------------------
# Procedural urban scene (numba). Everything is a pure function of the world position and the
# pixel size ``s`` of the level being made, so tiles match across borders by construction and a
# coarser level is the same scene filtered to its pixel size: edges are box-filtered analytically
# (coverage of axis-aligned boxes in the feature's own frame), noise octaves are attenuated by the
# response of a Gaussian of sigma s/2 and dropped below the pixel size.
# ------------------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _mix(h):
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return h


@njit(cache=True, nogil=True)
def _hash(a, b, c):
    """Uniform [0, 1) from three integers."""
    h = np.uint64(a & 0xFFFFFFFF) | (np.uint64(b & 0xFFFFFFFF) << np.uint64(32))
    h = _mix(h ^ _mix(np.uint64(c & 0xFFFFFFFFFFFF) + np.uint64(0x9E3779B97F4A7C15)))
    return float(h >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True)
def _vnoise(x, y, c):
    """Smooth value noise on the unit lattice, in [-1, 1]."""
    fx = math.floor(x)
    fy = math.floor(y)
    ix = int(fx)
    iy = int(fy)
    ax = x - fx
    ay = y - fy
    ax = ax * ax * (3.0 - 2.0 * ax)
    ay = ay * ay * (3.0 - 2.0 * ay)
    v00 = _hash(ix, iy, c)
    v01 = _hash(ix + 1, iy, c)
    v10 = _hash(ix, iy + 1, c)
    v11 = _hash(ix + 1, iy + 1, c)
    return 2.0 * ((v00 * (1 - ax) + v01 * ax) * (1 - ay) + (v10 * (1 - ax) + v11 * ax) * ay) - 1.0


@njit(cache=True, nogil=True)
def _atten(wl, s):
    """Response of the level's prefilter (Gaussian, sigma = s/2) at wavelength wl."""
    if wl < s:
        return 0.0
    q = s / wl
    return math.exp(-1.2337 * q * q * 4.0)   # exp(-2 pi^2 sigma^2 / wl^2), sigma = s/2


@njit(cache=True, nogil=True)
def _fbm(n, e, wl, octaves, s, c):
    """Band-limited fractal noise: octaves of wavelength wl, wl/2, ..., amplitude halving."""
    v = 0.0
    a = 1.0
    for k in range(octaves):
        at = _atten(wl, s)
        if at == 0.0:
            break
        v += a * at * _vnoise(n / wl, e / wl, c + 7919 * k)
        wl *= 0.5
        a *= 0.55
    return v


@njit(cache=True, nogil=True)
def _speckle(n, e, cell, s, c):
    """Zero-mean pebbles/clumps: one disc per ``cell`` (radius 15-40 % of the cell, offset in
    [-1, 1]), box-filtered; faded out with the level's prefilter once the cell is sub-pixel."""
    at = _atten(2.0 * cell, s)
    if at == 0.0:
        return 0.0
    fi = math.floor(n / cell)
    fj = math.floor(e / cell)
    i = int(fi)
    j = int(fj)
    r = cell * (0.15 + 0.25 * _hash(i, j, c))
    cn = (fi + 0.5) * cell + (0.5 * cell - r) * (2.0 * _hash(i, j, c + 1) - 1.0)
    ce = (fj + 0.5) * cell + (0.5 * cell - r) * (2.0 * _hash(i, j, c + 2) - 1.0)
    d = math.sqrt((n - cn) ** 2 + (e - ce) ** 2)
    cov = _box1(d, -1e9, r, s)
    return at * cov * (2.0 * _hash(i, j, c + 3) - 1.0)



@njit(cache=True, nogil=True)
def _box1(x, a, b, s):
    """Fraction of the pixel [x - s/2, x + s/2] inside [a, b]."""
    lo = x - 0.5 * s
    hi = x + 0.5 * s
    if lo < a:
        lo = a
    if hi > b:
        hi = b
    v = (hi - lo) / s
    if v < 0.0:
        return 0.0
    if v > 1.0:
        return 1.0
    return v


@njit(cache=True, nogil=True)
def _band(d, w, s):
    """Coverage of a strip |d| < w/2 (d = signed distance to its centre line)."""
    return _box1(d, -0.5 * w, 0.5 * w, s)


@njit(cache=True, nogil=True)
def _wrap(x, p):
    """x modulo p into [-p/2, p/2)."""
    return x - p * math.floor(x / p + 0.5)


@njit(cache=True, nogil=True)
def _lines(x, pitch, w, s):
    """Coverage of parallel strips of width w every ``pitch`` (centres at multiples of pitch)."""
    return _band(_wrap(x, pitch), w, s)


@njit(cache=True, nogil=True)
def _rows(x, period, s):
    """Band-limited sinusoidal crop rows in [-1, 1]."""
    return math.cos(6.283185307179586 * x / period) * _atten(period, s)


@njit(cache=True, nogil=True)
def _lerp(a, b, t):
    return a + (b - a) * t


_D = 220.0          # mean spacing of the arterial road grid (m)
_ART_W = 16.0       # arterial width (m)


@njit(cache=True, nogil=True)
def _line_pos(k, seed, salt):
    return k * _D + 70.0 * (_hash(k, salt, seed * 131 + 1) - 0.5)


@njit(cache=True, nogil=True)
def _cell(x, seed, salt):
    """Index of the arterial cell containing x, its lower line and upper line positions."""
    k = int(math.floor(x / _D))
    lo = _line_pos(k, seed, salt)
    if x < lo:
        k -= 1
        lo = _line_pos(k, seed, salt)
    hi = _line_pos(k + 1, seed, salt)
    if x >= hi:
        k += 1
        lo = hi
        hi = _line_pos(k + 1, seed, salt)
    return k, lo, hi


@njit(cache=True, nogil=True)
def _tree_layer(n, e, s, density, seed, base):
    """Trees (domed canopies with a shadow) over ``base``; world-aligned 7 m jittered cells."""
    if density <= 0.0:
        return base
    C = 7.0
    ci = int(math.floor(n / C))
    cj = int(math.floor(e / C))
    shade = 1.0
    canopy = 0.0
    cval = 0.0
    sn = 1.6   # shadow offset (m): sun from the south-east, shadows fall to the north-west
    se = -1.3
    for di in range(-1, 2):
        for dj in range(-1, 2):
            i = ci + di
            j = cj + dj
            h = _hash(i, j, seed * 977 + 11)
            if h >= density:
                continue
            tn = (i + 0.15 + 0.7 * _hash(i, j, seed * 977 + 12)) * C
            te = (j + 0.15 + 0.7 * _hash(i, j, seed * 977 + 13)) * C
            r = 1.4 + 2.4 * _hash(i, j, seed * 977 + 14)
            # shadow disc
            ds = math.sqrt((n - tn - sn) ** 2 + (e - te - se) ** 2)
            cs = _box1(ds, -1e9, r, s)
            if cs > 0.0:
                shade = min(shade, 1.0 - 0.45 * cs)
            d = math.sqrt((n - tn) ** 2 + (e - te) ** 2)
            cov = _box1(d, -1e9, r, s)
            if s > 2.0 * r:
                cov *= 2.0 * r / s
            if cov > canopy:
                dome = 1.0 - (d / r) ** 2 if d < r else 0.0
                lit = ((tn - n) * 0.6 + (e - te) * 0.8) / r   # brighter toward the sun
                v = 58.0 + 28.0 * _hash(i, j, seed * 977 + 15) + 22.0 * dome + 10.0 * lit
                v += 24.0 * _fbm(n, e, 0.7, 3, s, seed * 977 + 16)
                canopy = cov
                cval = v
    return _lerp(base * shade, cval, canopy)


@njit(cache=True, nogil=True)
def _scene(n, e, s, seed):
    """Intensity (DN) of the procedural world at NED ground (n, e) for pixel size s (m)."""
    i, n_lo, n_hi = _cell(n, seed, 1)
    j, e_lo, e_hi = _cell(e, seed, 2)
    dn_lo = n - n_lo
    dn_hi = n_hi - n
    de_lo = e - e_lo
    de_hi = e_hi - e
    dn = min(dn_lo, dn_hi)
    de = min(de_lo, de_hi)
    kind_h = _hash(i, j, seed * 31 + 3)
    if kind_h < 0.55:
        kind = 0    # urban blocks
    elif kind_h < 0.75:
        kind = 1    # fields
    elif kind_h < 0.9:
        kind = 2    # park with pond
    else:
        kind = 3    # industrial: big roofs, parking, plain asphalt
    ang = 0.0
    if _hash(i, j, seed * 31 + 4) < 0.6:
        ang = 1.5707963 * _hash(i, j, seed * 31 + 5)
    ca = math.cos(ang)
    sa = math.sin(ang)
    pn = n - n_lo
    pe = e - e_lo
    u = ca * pn + sa * pe
    v = -sa * pn + ca * pe
    # ground: grass/soil with patches
    # micro texture (grass clumps, gravel, grain) so that corners exist at 2-5 cm/px
    micro = _fbm(n, e, 0.8, 3, s, seed * 31 + 70) + 1.4 * _speckle(n, e, 0.35, s, seed * 31 + 72) \
        + 0.9 * _speckle(n + 0.17, e + 0.11, 0.23, s, seed * 31 + 73)
    micro2 = 0.5 * _fbm(n, e, 0.5, 3, s, seed * 31 + 71) + 1.2 * _speckle(n, e, 0.27, s, seed * 31 + 74)
    g = 100.0 + 18.0 * _fbm(n, e, 8.0, 4, s, seed * 31 + 6) + 10.0 * _fbm(n, e, 40.0, 2, s, seed * 31 + 7) \
        + 26.0 * micro
    val = g
    tree_density = 0.0
    if kind == 0 or kind == 3:
        if kind == 0:
            pu = 50.0 + 40.0 * _hash(i, j, seed * 31 + 8)
            pv = 36.0 + 34.0 * _hash(i, j, seed * 31 + 9)
            sw = 8.0 + 4.0 * _hash(i, j, seed * 31 + 10)
        else:
            pu = 85.0 + 50.0 * _hash(i, j, seed * 31 + 8)
            pv = 70.0 + 40.0 * _hash(i, j, seed * 31 + 9)
            sw = 12.0
        bi = int(math.floor(u / pu))
        bj = int(math.floor(v / pv))
        bu = u - bi * pu          # [0, pu): street in [0, sw), block in [sw, pu)
        bv = v - bj * pv
        cs = max(_band(_wrap(u - 0.5 * sw, pu), sw, s), _band(_wrap(v - 0.5 * sw, pv), sw, s))
        bid = (i * 7919 + bi) * 104729 + (j * 6151 + bj)
        bx = min(max(bu - sw, 0.0), pu - sw - 1e-6)
        by = min(max(bv - sw, 0.0), pv - sw - 1e-6)
        bw = pu - sw
        bh = pv - sw
        btype = _hash(bid, 1, seed * 31 + 12)
        # street surface: asphalt, kerb strips, dashed centre line, cars
        du = abs(_wrap(u - 0.5 * sw, pu))
        dv = abs(_wrap(v - 0.5 * sw, pv))
        if du < dv:
            across = _wrap(u - 0.5 * sw, pu)
            along = v
        else:
            across = _wrap(v - 0.5 * sw, pv)
            along = u
        st = 78.0 + 6.0 * _fbm(n, e, 2.0, 2, s, seed * 31 + 13) + 9.0 * micro2
        st = _lerp(st, 150.0, _band(abs(across) - 0.5 * sw + 0.9, 1.8, s))
        dash = _box1(_wrap(along, 6.0), -1.5, 1.5, s)
        st = _lerp(st, 200.0, _band(across, 0.15, s) * dash)
        cell = int(math.floor(along / 9.0))
        side = 1.0 if across > 0 else -1.0
        ch = _hash(cell, bid if side > 0 else bid + 1, seed * 31 + 14)
        if ch < 0.35:
            cv = 25.0 + 200.0 * _hash(cell, bid, seed * 31 + 15)
            ccov = _box1(_wrap(along, 9.0) , -2.2, 2.2, s) * _box1(across, side * 0.25 * sw - 0.9,
                                                                   side * 0.25 * sw + 0.9, s)
            st = _lerp(st, cv, ccov)
        # block content
        if kind == 3 and btype < 0.15:
            blk = 86.0 + 2.0 * _fbm(n, e, 3.0, 2, s, seed * 31 + 16)        # plain asphalt
        elif btype < (0.22 if kind == 3 else 0.1):
            # parking lot: stripes, parked cars
            blk = 84.0 + 3.0 * _fbm(n, e, 3.0, 2, s, seed * 31 + 16) + 9.0 * micro2
            rowp = 12.0
            rr = _wrap(by, rowp)
            stall = _lines(bx, 2.6, 0.15, s) * _box1(abs(rr), 0.6, 5.4, s)
            blk = _lerp(blk, 205.0, stall)
            sl = int(math.floor(bx / 2.6))
            rl = int(math.floor(by / rowp + 0.5)) * 2 + (1 if rr > 0 else 0)
            if _hash(sl, rl * 131 + bid, seed * 31 + 17) < 0.45:
                cv = 20.0 + 210.0 * _hash(sl, rl + bid, seed * 31 + 18)
                ccov = _box1(_wrap(bx - 1.3, 2.6), -0.9, 0.9, s) * _box1(abs(rr), 0.9, 5.1, s)
                blk = _lerp(blk, cv, ccov)
        elif btype < (0.3 if kind == 3 else 0.16):
            blk = g                                                      # green square
            tree_density = 0.4
        else:
            # lots with one building each
            if kind == 0:
                nu = 1 + int(3.0 * _hash(bid, 2, seed * 31 + 19))
                nv = 1 + int(2.0 * _hash(bid, 3, seed * 31 + 19))
            else:
                nu = 1
                nv = 1
            lw = bw / nu
            lh = bh / nv
            li = min(int(bx / lw), nu - 1)
            lj = min(int(by / lh), nv - 1)
            lx = bx - li * lw
            ly = by - lj * lh
            lid = bid * 17 + li * 5 + lj
            m0 = 1.0 + 3.0 * _hash(lid, 4, seed * 31 + 20)
            m1 = 1.0 + 3.0 * _hash(lid, 5, seed * 31 + 20)
            m2 = 1.0 + 3.0 * _hash(lid, 6, seed * 31 + 20)
            m3 = 1.0 + 3.0 * _hash(lid, 7, seed * 31 + 20)
            if kind == 3:
                m0 = m1 = m2 = m3 = 3.0
            rc = _box1(lx, m0, lw - m1, s) * _box1(ly, m2, lh - m3, s)
            # shadow: the roof shifted toward the sun (offset in the block frame)
            off = 1.5 + 2.5 * _hash(lid, 8, seed * 31 + 21)
            son = 1.0 * off
            soe = -0.8 * off
            osu = ca * son + sa * soe
            osv = -sa * son + ca * soe
            sc = _box1(lx - osu, m0, lw - m1, s) * _box1(ly - osv, m2, lh - m3, s)
            yard = g if kind == 0 else 88.0 + 3.0 * _fbm(n, e, 3.0, 2, s, seed * 31 + 22)
            yard *= 1.0 - 0.5 * sc
            rb = 45.0 + 185.0 * _hash(lid, 9, seed * 31 + 23)
            rt = _hash(lid, 10, seed * 31 + 23)
            rv = rb + 6.0 * _fbm(n, e, 1.5, 2, s, seed * 31 + 24) + (8.0 + 0.08 * rb) * micro2
            if kind == 3:
                # skylights in a regular grid
                rv = _lerp(rv, rb * 0.55, _lines(lx, 8.0, 2.0, s) * _lines(ly, 14.0, 6.0, s))
            elif rt < 0.55:
                # gable roof: ridge along the longer side, the two halves lit differently
                if lw - m0 - m1 > lh - m2 - m3:
                    mid = 0.5 * (m2 + lh - m3)
                    t = _box1(ly, mid, 1e9, s)
                else:
                    mid = 0.5 * (m0 + lw - m1)
                    t = _box1(lx, mid, 1e9, s)
                rv = rv * _lerp(1.12, 0.8, t)
            else:
                # flat roof: darker parapet rim and a roof box
                inner = _box1(lx, m0 + 0.4, lw - m1 - 0.4, s) * _box1(ly, m2 + 0.4, lh - m3 - 0.4, s)
                rv = _lerp(rv * 0.75, rv, inner)
                bxc = m0 + (lw - m0 - m1) * (0.2 + 0.5 * _hash(lid, 11, seed * 31 + 25))
                byc = m2 + (lh - m2 - m3) * (0.2 + 0.5 * _hash(lid, 12, seed * 31 + 25))
                rv = _lerp(rv, rv * 0.6 + 60.0, _box1(lx, bxc, bxc + 1.6, s) * _box1(ly, byc, byc + 1.2, s))
            blk = _lerp(yard, rv, rc)
            tree_density = 0.1 if kind == 0 else 0.0
        val = _lerp(_tree_layer(n, e, s, tree_density, seed, blk), st, cs)
    elif kind == 1:
        # fields: parcels with crop rows, tracks between them, hedge trees
        fu = 60.0 + 80.0 * _hash(i, j, seed * 31 + 30)
        fv = 40.0 + 60.0 * _hash(i, j, seed * 31 + 31)
        fi = int(math.floor(u / fu))
        fj = int(math.floor(v / fv))
        fid = (i * 7919 + fi) * 104729 + (j * 6151 + fj)
        x = u - fi * fu
        y = v - fj * fv
        base = 85.0 + 90.0 * _hash(fid, 1, seed * 31 + 32)
        ft = _hash(fid, 2, seed * 31 + 33)
        patch = 12.0 * _fbm(n, e, 18.0, 3, s, seed * 31 + 34) + 20.0 * micro
        if ft < 0.65:
            period = 0.6 + 1.6 * _hash(fid, 3, seed * 31 + 36)
            amp = 14.0 + 22.0 * _hash(fid, 4, seed * 31 + 36)
            coord = x if _hash(fid, 5, seed * 31 + 36) < 0.5 else y
            fv_ = base + amp * _rows(coord, period, s) + patch
        else:
            fv_ = base + 1.6 * patch + 10.0 * _fbm(n, e, 3.0, 3, s, seed * 31 + 37)
        track = max(_band(_wrap(u, fu), 4.0, s), _band(_wrap(v, fv), 4.0, s))
        val = _lerp(fv_, 150.0 + 10.0 * _fbm(n, e, 2.0, 2, s, seed * 31 + 38), track)
        hedge = max(_band(_wrap(u, fu) - 3.5, 3.0, s), _band(_wrap(v, fv) - 3.5, 3.0, s))
        if hedge > 0.0:
            val = _tree_layer(n, e, s, 0.5 * hedge, seed, val)
    else:
        # park: grass, paths, many trees, often a pond (a deliberate low-texture patch)
        pth = max(_band(_wrap(u + v, 70.0), 3.0, s), _band(_wrap(u - v, 90.0), 3.0, s))
        grass = g + 4.0
        val = _lerp(grass, 165.0 + 8.0 * _fbm(n, e, 1.0, 2, s, seed * 31 + 40), pth)
        pond = 0.0
        if _hash(i, j, seed * 31 + 41) < 0.65:
            w_ = (n_hi - n_lo) - _ART_W * 2
            h_ = (e_hi - e_lo) - _ART_W * 2
            cn = n_lo + _ART_W + w_ * (0.3 + 0.4 * _hash(i, j, seed * 31 + 42))
            ce = e_lo + _ART_W + h_ * (0.3 + 0.4 * _hash(i, j, seed * 31 + 43))
            a = 15.0 + 30.0 * _hash(i, j, seed * 31 + 44)
            b = 15.0 + 30.0 * _hash(i, j, seed * 31 + 45)
            q = math.sqrt(((n - cn) / a) ** 2 + ((e - ce) / b) ** 2)
            dist = (q - 1.0) * min(a, b)
            pond = _box1(dist, -1e9, 0.0, s)
            shore = _band(dist + 0.0, 1.5, s)
            val = _lerp(val, 120.0, shore)
        wet = 52.0 + 1.5 * _fbm(n, e, 6.0, 2, s, seed * 31 + 46)
        if pond < 1.0:
            val = _tree_layer(n, e, s, 0.45 * (1.0 - pond), seed, val)
        val = _lerp(val, wet, pond)
    # arterial roads on the cell borders (they also hide the district seams)
    if dn < de:
        across = dn
        along = e
    else:
        across = de
        along = n
    ac = _band(across, _ART_W, s)
    if ac > 0.0:
        a_ = 72.0 + 5.0 * _fbm(n, e, 2.0, 2, s, seed * 31 + 50) + 9.0 * micro2
        a_ = _lerp(a_, 160.0, _band(across - 0.5 * _ART_W + 1.25, 2.5, s))
        a_ = _lerp(a_, 210.0, _band(across - 0.5 * _ART_W + 3.0, 0.15, s))
        dash = _box1(_wrap(along, 9.0), -2.0, 2.0, s)
        a_ = _lerp(a_, 215.0, _band(across - 3.5, 0.15, s) * dash)
        cell = int(math.floor(along / 11.0))
        ch = _hash(cell, int(math.floor(across / 3.5)) + 7 * (i + j), seed * 31 + 51)
        if ch < 0.3 and across < 5.5:
            cv = 25.0 + 200.0 * _hash(cell, i * 3 + j, seed * 31 + 52)
            lane = 1.75 if across < 3.5 else 5.25
            ccov = _box1(_wrap(along, 11.0), -2.3, 2.3, s) * _box1(across, lane - 0.9, lane + 0.9, s)
            a_ = _lerp(a_, cv, ccov)
        if dn < _ART_W * 0.5 and de < _ART_W * 0.5:
            a_ = 72.0 + 5.0 * _fbm(n, e, 2.0, 3, s, seed * 31 + 50)   # intersection box
        val = _lerp(val, a_, ac)
    # slow albedo/illumination variation
    val *= 1.0 + 0.06 * _fbm(n, e, 60.0, 2, s, seed * 31 + 60)
    if val < 0.0:
        val = 0.0
    if val > 255.0:
        val = 255.0
    return val


@njit(cache=True, nogil=True)
def _gen_tile(out, n_first, e_first, step, s, seed):
    """out[r, c] = scene at (n_first + r*step, e_first + c*step) for pixel size s."""
    for r in range(out.shape[0]):
        n = n_first + r * step
        for c in range(out.shape[1]):
            out[r, c] = _scene(n, e_first + c * step, s, seed)


@njit(cache=True, nogil=True)
def _scene_points(n, e, s, seed, out):
    for k in range(n.shape[0]):
        out[k] = _scene(n[k], e[k], s[k], seed)


class ProceduralTerrain(TiledTerrain):
    """An unbounded urban-looking world generated lazily from a seed.

    Arterial roads on a jittered ~220 m grid bound districts; each district is urban blocks
    (street grid of its own orientation, lots with roofs of varied brightness, gable or flat, with
    shadows; parked cars; trees in yards), fields (parcels with crop rows, tracks, hedges), a park
    (paths, many trees, often a pond -- low texture) or industrial (large roofs with skylights,
    parking lots, plain asphalt -- low texture). Level ``L`` (pixel ``mpp * 2**L``) is the same
    scene prefiltered to its pixel size.

    seed: int, mpp: level-0 metres per pixel (> 0), relief_m: amplitude of the smooth hills of
    :meth:`height` (0 = flat), levels: pyramid levels (level ``levels-1`` is the coarsest),
    tile_size: pixels per tile side, cache_tiles: LRU capacity of the tile atlas.
    """

    def __init__(self, seed: int = 0, mpp: float = 0.05, relief_m: float = 3.0, levels: int = 8,
                 tile_size: int = 256, cache_tiles: int = 192):
        self.seed = int(seed)
        self.mpp = _check_mpp(mpp)
        relief_m = float(relief_m)
        if not math.isfinite(relief_m) or relief_m < 0:
            raise ValueError(f"ProceduralTerrain: relief_m = {relief_m!r} must be finite and >= 0")
        self.relief_m = relief_m
        self.has_relief = relief_m > 0
        self.levels = int(levels)
        if self.levels < 1:
            raise ValueError(f"ProceduralTerrain: levels = {levels!r} must be >= 1")
        self.tile_size = int(tile_size)
        self.n0 = 0.0
        self.e0 = 0.0
        self.fill = 110.0
        rng = np.random.default_rng([self.seed, 7])
        k = 6
        wl = rng.uniform(60.0, 260.0, k)
        th = rng.uniform(0, 2 * np.pi, k)
        self._hk = np.stack([np.cos(th), np.sin(th)], 1) * (2 * np.pi / wl)[:, None]
        self._hph = rng.uniform(0, 2 * np.pi, k)
        amp = rng.uniform(0.5, 1.0, k)
        self._ha = amp / amp.sum()
        self._init_cache(cache_tiles)
        # tiles shared on disk by the processes of the machine (sim/tile_store.py; None = off)
        self.store: tile_store.TileStore | None = tile_store.from_env(
            {"terrain": "procedural", "seed": self.seed, "mpp": repr(self.mpp), "tile_size": self.tile_size,
             "n0": self.n0, "e0": self.e0}, self.tile_size)

    def _make_tile(self, level, ty, tx):
        if self.store is not None and (hit := self.store.get(level, ty, tx)) is not None:
            return hit
        T = self.tile_size
        s = self.mpp * 2.0 ** level
        out = np.empty((T + 1, T + 1), np.float32)
        _gen_tile(out, self.n0 + (ty * T + 0.5) * s, self.e0 + (tx * T + 0.5) * s, s, s, self.seed)
        if self.store is not None:
            self.store.put(level, ty, tx, out)
        return out

    def scene(self, north, east, pixel_m) -> np.ndarray:
        """The scene function itself (no tiles): intensity at points for a prefilter of pixel
        size pixel_m. For references and tests (slow for big arrays)."""
        n = np.ascontiguousarray(north, float)
        e = np.ascontiguousarray(east, float)
        s = np.ascontiguousarray(np.broadcast_to(np.asarray(pixel_m, float), n.shape))
        out = np.empty(n.size)
        _scene_points(n.ravel(), e.ravel(), s.ravel(), self.seed, out)
        return out.reshape(n.shape)

    def height(self, north, east) -> np.ndarray:
        """Smooth hills: relief_m * sum of 6 weighted sinusoids (wavelengths 60-260 m), in
        [-relief_m, relief_m] metres, up positive (ground at NED z = -height)."""
        n = np.asarray(north, float)
        e = np.asarray(east, float)
        if not self.has_relief:
            return np.zeros(np.broadcast(n, e).shape)
        h = np.zeros(np.broadcast(n, e).shape)
        for (kn, ke), ph, a in zip(self._hk, self._hph, self._ha):
            h += a * np.sin(kn * n + ke * e + ph)
        return self.relief_m * h

    def height_gradient(self, north, east) -> tuple[np.ndarray, np.ndarray]:
        n = np.asarray(north, float)
        e = np.asarray(east, float)
        gn = np.zeros(np.broadcast(n, e).shape)
        ge = np.zeros_like(gn)
        for (kn, ke), ph, a in zip(self._hk, self._hph, self._ha):
            c = a * np.cos(kn * n + ke * e + ph) * self.relief_m
            gn += c * kn
            ge += c * ke
        return gn, ge


# ------------------------------------------------------------------------------------------------
# Orthophoto
# ------------------------------------------------------------------------------------------------

def _to_gray(img: np.ndarray, bgr: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(gray float64 0..255, valid mask or None) from gray/RGB(A)/BGR(A) of any numeric dtype."""
    a = np.asarray(img)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 2, 3, 4)):
        raise ValueError(f"OrthoTerrain: image shape {a.shape} is not (H, W) gray or (H, W, 3/4) colour")
    if a.dtype == np.uint8:
        scale = 1.0
    elif a.dtype == np.uint16:
        scale = 255.0 / 65535.0
    elif np.issubdtype(a.dtype, np.floating):
        mx = float(np.nanmax(a)) if a.size else 0.0
        scale = 255.0 if mx <= 1.0 else 1.0
    else:
        scale = 1.0
    a = a.astype(np.float64) * scale
    alpha = None
    if a.ndim == 3:
        if a.shape[2] in (2, 4):
            alpha = a[..., -1] >= 127.5
            a = a[..., :-1]
        if a.shape[2] == 3:
            w = np.array([0.114, 0.587, 0.299]) if bgr else np.array([0.299, 0.587, 0.114])
            a = a @ w
        else:
            a = a[..., 0]
    bad = ~np.isfinite(a)
    if bad.any():
        alpha = ~bad if alpha is None else (alpha & ~bad)
    return a, alpha


def _down2(img: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted 2x decimation with the [1,3,3,1]/8 kernel (output pixel j centred between input
    pixels 2j and 2j+1), normalised by the weights so no-data does not darken borders."""
    def filt(a, axis):
        a = np.moveaxis(a, axis, 0)
        m = a.shape[0]
        if m % 2:
            a = np.concatenate([a, a[-1:]], 0)
        p = np.concatenate([a[:1], a, a[-1:]], 0)
        out = (p[0:-3:2] + 3 * p[1:-2:2] + 3 * p[2:-1:2] + p[3::2]) / 8.0
        return np.moveaxis(out, 0, axis)
    iw = filt(filt(img * w, 0), 1)
    ww = filt(filt(w, 0), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(ww > 1e-6, iw / np.maximum(ww, 1e-12), 0.0)
    return out, ww


class OrthoTerrain(TiledTerrain):
    """A user's orthophoto (north-up) as the ground.

    path_or_array: a PNG/JPG/TIFF file (read with OpenCV, any bit depth, gray or colour) or an
    array (H, W) gray or (H, W, 3/4) RGB(A); uint8, uint16 or float (float with max <= 1 is taken
    as 0..1). Colour is converted to gray (Rec. 601 luma). An alpha channel marks no-data where
    alpha < 50 %; no-data pixels and the world outside the image take the mean valid intensity,
    and the pyramid is built with weights so no-data does not bleed into valid pixels.
    mpp: metres per image pixel (> 0). origin_ned: NED (north, east) of the image **centre**
    (metres). height: optional (H', W') array of terrain heights in metres (up positive) covering
    the same ground as the image (any resolution; bilinear); None = flat.
    """

    def __init__(self, path_or_array, mpp: float, origin_ned=(0.0, 0.0), height=None,
                 tile_size: int = 256, cache_tiles: int = 128):
        self.mpp = _check_mpp(mpp)
        if isinstance(path_or_array, (str, Path)):
            p = Path(path_or_array)
            if not p.is_file():
                raise FileNotFoundError(f"OrthoTerrain: image file {str(p)!r} does not exist")
            import cv2
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"OrthoTerrain: {str(p)!r} could not be read as an image "
                                 "(PNG, JPG or TIFF expected)")
            gray, valid = _to_gray(img, bgr=True)
            self.source = str(p)
        else:
            gray, valid = _to_gray(path_or_array, bgr=False)
            self.source = "<array>"
        H, W = gray.shape
        if H < 2 or W < 2:
            raise ValueError(f"OrthoTerrain: image is {W}x{H} px; need at least 2x2")
        o = tuple(float(v) for v in origin_ned)
        if len(o) != 2 or not all(math.isfinite(v) for v in o):
            raise ValueError(f"OrthoTerrain: origin_ned = {origin_ned!r} must be two finite metres")
        self.origin_ned = o
        self.shape = (H, W)
        w = np.ones((H, W)) if valid is None else valid.astype(np.float64)
        if w.sum() == 0:
            raise ValueError("OrthoTerrain: the image has no valid pixel (alpha is 0 everywhere)")
        self.fill = float((gray * w).sum() / w.sum())
        self.valid_fraction = float(w.mean())
        # rows north-up in the file -> rows growing north internally
        g = np.where(w > 0, gray, 0.0)[::-1]
        w = w[::-1]
        self.n0 = o[0] - H * self.mpp / 2.0
        self.e0 = o[1] - W * self.mpp / 2.0
        self.tile_size = int(tile_size)
        pyr = []
        ws = []
        cur, cw = g, w
        while True:
            filled = np.where(cw > 1e-6, cur, self.fill)
            # blend partially covered pixels toward the fill so edges do not ring
            cov = np.clip(cw, 0, 1)
            pyr.append((filled * cov + self.fill * (1 - cov)).astype(np.float32))
            ws.append(cov.astype(np.float32))
            if min(cur.shape) <= 2 or len(pyr) >= 12:
                break
            cur, cw = _down2(cur, cw)
        # a few extra flat levels so very high views still find a level
        self.levels = len(pyr)
        self._pyr = pyr
        self._valid = ws
        self._hgt = None
        if height is not None:
            h = np.asarray(height, float)
            if h.ndim != 2 or min(h.shape) < 2 or not np.all(np.isfinite(h)):
                raise ValueError(f"OrthoTerrain: height must be a finite 2-D array, got shape {h.shape}")
            self._hgt = h[::-1].copy()
            self.has_relief = bool(np.ptp(h) > 0 or h.flat[0] != 0)
        self._init_cache(cache_tiles)

    def _make_tile(self, level, ty, tx):
        T = self.tile_size
        img = self._pyr[level]
        H, W = img.shape
        out = np.full((T + 1, T + 1), self.fill, np.float32)
        r0, c0 = ty * T, tx * T
        r1, c1 = r0 + T + 1, c0 + T + 1
        rr0, cc0 = max(r0, 0), max(c0, 0)
        rr1, cc1 = min(r1, H), min(c1, W)
        if rr1 > rr0 and cc1 > cc0:
            out[rr0 - r0:rr1 - r0, cc0 - c0:cc1 - c0] = img[rr0:rr1, cc0:cc1]
        return out

    def valid(self, north, east) -> np.ndarray:
        """True where (north, east) falls on a valid (not no-data, inside the image) pixel."""
        n = np.asarray(north, float)
        e = np.asarray(east, float)
        r = np.floor((n - self.n0) / self.mpp).astype(np.int64)
        c = np.floor((e - self.e0) / self.mpp).astype(np.int64)
        H, W = self.shape
        inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
        out = np.zeros(n.shape, bool)
        out[inside] = self._valid[0][r[inside], c[inside]] > 0.5
        return out

    def height(self, north, east) -> np.ndarray:
        """Bilinear height from the ``height`` array (clamped at its border); 0 if none."""
        n = np.asarray(north, float)
        e = np.asarray(east, float)
        shape = np.broadcast(n, e).shape
        if self._hgt is None:
            return np.zeros(shape)
        h = self._hgt
        Hh, Wh = h.shape
        H, W = self.shape
        sy = H * self.mpp / Hh
        sx = W * self.mpp / Wh
        y = np.clip((n - self.n0) / sy - 0.5, 0, Hh - 1)
        x = np.clip((e - self.e0) / sx - 0.5, 0, Wh - 1)
        y0 = np.minimum(np.floor(y).astype(int), Hh - 2)
        x0 = np.minimum(np.floor(x).astype(int), Wh - 2)
        ay = y - y0
        ax = x - x0
        v = (h[y0, x0] * (1 - ax) + h[y0, x0 + 1] * ax) * (1 - ay) + \
            (h[y0 + 1, x0] * (1 - ax) + h[y0 + 1, x0 + 1] * ax) * ay
        return np.broadcast_to(v, shape).copy()
