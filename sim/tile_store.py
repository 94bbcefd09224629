"""An on-disk cache of procedural terrain tiles, shared by the processes of one machine.

Every SITL process, every rendered flight and every test makes the same procedural tiles again
(~30-50 ms a tile on one core: ~35 per short SITL mission, ~290 over the square, ~1200 over the
fixed-wing racetrack, ~70 for the placement search of one `companion render`). :class:`ProceduralTerrain
<sim.terrain.ProceduralTerrain>` reads its tiles from this store and writes there the tiles it
had to make.

Where: ``$COMPANION_SIM_TILE_CACHE`` if set (a folder; ``off`` -- or empty -- turns the store
off), else ``$XDG_CACHE_HOME/companion/sim-tiles`` (``~/.cache/companion/sim-tiles``). Never
required: a folder that cannot be made or written gives one warning per process and the tiles are
made in memory as without the store. The test session uses a fresh folder of its own
(tests/conftest.py), so no test depends on a warm cache and the generator runs for every tile
the session needs.

Layout: ``ROOT/<code version>/<terrain key>/<level>_<ty>_<tx>.tile``. The code version is a
digest of sim/terrain.py and this file, the numba, numpy and Python versions and the CPU numba
compiles for: any change to the generator (another numba, another CPU) uses a new folder. The
terrain key is a digest of everything else the pixels depend on (terrain class, seed, metres
per pixel, tile size, origin; written out in ``key.json`` beside the tiles). A tile file is
``MAGIC``, a SHA-256 of (terrain key, code version, tile index, pixels) and the ``(T+1, T+1)``
float32 pixels: a file that is short, long, damaged, of another tile or another terrain fails the
check and is treated as missing (the tile is made and written again).

Concurrent processes: a tile is written to a temporary file in the same folder and renamed over
the final name (``os.replace``, atomic on POSIX), so a reader sees no file or a whole one; two
processes making the same tile write the same bytes. Size: ~265 kB a tile (~80 MB after a
square-mission demo, ~320 MB after a fixed-wing one); the folders of old code versions are not deleted by themselves: delete
the folder (``rm -rf ~/.cache/companion/sim-tiles``) to reclaim the space.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import uuid
import warnings
from pathlib import Path

import numpy as np

__all__ = ["ENV", "TileStore", "code_version", "default_root", "from_env"]

ENV = "COMPANION_SIM_TILE_CACHE"
MAGIC = b"CSIMTILE1\n"
_SOURCES = (Path(__file__).with_name("terrain.py"), Path(__file__))
_version: str | None = None


def code_version() -> str:
    """Digest of the generator's code and format (sim/terrain.py, sim/tile_store.py), the numba,
    numpy and Python versions and the CPU numba compiles for."""
    global _version
    if _version is None:
        import llvmlite.binding
        import numba
        h = hashlib.sha256()
        for p in _SOURCES:
            h.update(p.read_bytes())
        h.update(f"numba {numba.__version__} numpy {np.__version__} python {platform.python_version()} "
                 f"{platform.machine()} cpu {llvmlite.binding.get_host_cpu_name()}".encode())
        _version = h.hexdigest()[:16]
    return _version


def default_root() -> Path:
    """``$XDG_CACHE_HOME/companion/sim-tiles`` (``~/.cache/companion/sim-tiles``)."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "companion" / "sim-tiles"


class TileStore:
    """Tiles of one terrain under ``root`` (see the module docstring). ``key``: a JSON-able dict
    of every parameter the pixels depend on besides the tile index and the code."""

    def __init__(self, root: str | os.PathLike, key: dict, tile_size: int):
        self.key = dict(key)
        self._key_text = json.dumps(self.key, sort_keys=True)
        self._id = f"{code_version()}/{hashlib.sha256(self._key_text.encode()).hexdigest()[:16]}"
        self.dir = Path(root) / self._id
        self.shape = (int(tile_size) + 1, int(tile_size) + 1)
        self._nbytes = 4 * self.shape[0] * self.shape[1]
        self._writable = True
        self.hits = 0
        self.writes = 0

    def _path(self, level: int, ty: int, tx: int) -> Path:
        return self.dir / f"{int(level)}_{int(ty)}_{int(tx)}.tile"

    def _digest(self, level: int, ty: int, tx: int, pixels) -> bytes:
        h = hashlib.sha256(f"{self._key_text}\n{self._id}\n{int(level)} {int(ty)} {int(tx)}\n".encode())
        h.update(pixels)
        return h.digest()

    def get(self, level: int, ty: int, tx: int) -> np.ndarray | None:
        """The stored tile (float32, writable), or None: not stored, unreadable or failing the
        check (short, damaged, another tile's)."""
        try:
            data = self._path(level, ty, tx).read_bytes()
        except OSError:
            return None
        n0 = len(MAGIC) + 32
        if len(data) != n0 + self._nbytes or not data.startswith(MAGIC):
            return None
        pixels = memoryview(data)[n0:]
        if self._digest(level, ty, tx, pixels) != data[len(MAGIC):n0]:
            return None
        self.hits += 1
        return np.frombuffer(pixels, "<f4").reshape(self.shape).astype(np.float32)

    def put(self, level: int, ty: int, tx: int, tile: np.ndarray) -> None:
        """Store a tile (atomically); warns once and stops writing if the folder is not writable."""
        if not self._writable:
            return
        a = np.ascontiguousarray(tile, "<f4")
        if a.shape != self.shape:
            raise ValueError(f"TileStore.put: tile shape {a.shape}, expected {self.shape}")
        pixels = a.tobytes()
        try:
            if not self.dir.is_dir():
                self.dir.mkdir(parents=True, exist_ok=True)
                self._atomic_write(self.dir / "key.json", self._key_text.encode())
            self._atomic_write(self._path(level, ty, tx),
                               MAGIC + self._digest(level, ty, tx, pixels) + pixels)
            self.writes += 1
        except OSError as e:
            self._writable = False
            warnings.warn(f"terrain tile cache {self.dir} is not writable ({e}); tiles are made "
                          f"in memory only (set {ENV}=off to turn the cache off, or to another "
                          "folder)", RuntimeWarning, stacklevel=2)

    @staticmethod
    def _atomic_write(path: Path, data: bytes) -> None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            tmp.write_bytes(data)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def from_env(key: dict, tile_size: int) -> TileStore | None:
    """The store for a terrain: under ``$COMPANION_SIM_TILE_CACHE`` if set, None if that is
    ``off`` or empty, else under :func:`default_root`."""
    root = os.environ.get(ENV)
    if root is not None:
        root = root.strip()
        if root.lower() in ("", "off", "0", "no", "false"):
            return None
    try:
        return TileStore(root or default_root(), key, tile_size)
    except (OSError, RuntimeError) as e:      # no home folder, unreadable sources: no store
        warnings.warn(f"terrain tile cache off ({e})", RuntimeWarning, stacklevel=2)
        return None

