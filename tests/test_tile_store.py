"""The on-disk cache of procedural terrain tiles (sim/tile_store.py): the same tiles as the
generator, keyed by everything the pixels depend on, damaged or foreign files made again, atomic
and safe with concurrent processes, never required."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim import terrain, tile_store
from sim.terrain import ProceduralTerrain

ROOT = Path(__file__).resolve().parents[1]
TILES = [(0, 3, -2), (2, 0, 0), (5, -1, 1)]


@pytest.fixture
def store_env(tmp_path, monkeypatch):
    monkeypatch.setenv(tile_store.ENV, str(tmp_path / "tiles"))
    return tmp_path / "tiles"


def _no_store(seed=5, mpp=0.05):
    t = ProceduralTerrain(seed=seed, mpp=mpp)
    t.store = None
    return t


def _generated(seed=5, mpp=0.05):
    """Tiles made by the generator itself (no store)."""
    t = _no_store(seed, mpp)
    return {k: t._make_tile(*k) for k in TILES}


def _count_gen(monkeypatch):
    calls = []
    real = terrain._gen_tile
    monkeypatch.setattr(terrain, "_gen_tile", lambda *a: calls.append(1) or real(*a))
    return calls


def test_where_it_lives_and_off(monkeypatch, tmp_path):
    monkeypatch.delenv(tile_store.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert ProceduralTerrain(seed=1).store.dir.parents[1] == tmp_path / "xdg" / "companion" / "sim-tiles"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert tile_store.default_root() == tmp_path / "home" / ".cache" / "companion" / "sim-tiles"
    for off in ("off", "", "  ", "0"):
        monkeypatch.setenv(tile_store.ENV, off)
        assert ProceduralTerrain(seed=1).store is None
    monkeypatch.setenv(tile_store.ENV, str(tmp_path / "mine"))
    assert ProceduralTerrain(seed=1).store.dir.parents[1] == tmp_path / "mine"
    assert not (tmp_path / "mine").exists()          # nothing written until a tile is made


def test_stored_tiles_are_the_generated_ones_and_are_reused(store_env, monkeypatch):
    ref = _generated()
    calls = _count_gen(monkeypatch)
    first = ProceduralTerrain(seed=5)
    for k in TILES:
        assert first._make_tile(*k).tobytes() == ref[k].tobytes()
    assert len(calls) == len(TILES) and first.store.writes == len(TILES)
    second = ProceduralTerrain(seed=5)                 # another process sees the same files
    for k in TILES:
        got = second._make_tile(*k)
        assert got.dtype == np.float32 and got.flags.writeable and got.tobytes() == ref[k].tobytes()
    assert len(calls) == len(TILES) and second.store.hits == len(TILES)   # nothing made again
    # the sampler reads them through the LRU atlas like made ones
    n, e = np.meshgrid(np.arange(0, 30, 0.5), np.arange(0, 30, 0.5), indexing="ij")
    assert np.array_equal(ProceduralTerrain(seed=5).sample(n, e, 0.2), _no_store().sample(n, e, 0.2))
    assert not list(store_env.rglob("*.tmp"))


def test_key_covers_seed_mpp_tile_size_and_code_version(store_env, monkeypatch, tmp_path):
    base = ProceduralTerrain(seed=5).store
    dirs = {base.dir, ProceduralTerrain(seed=6).store.dir, ProceduralTerrain(seed=5, mpp=0.1).store.dir,
            ProceduralTerrain(seed=5, tile_size=128).store.dir}
    assert len(dirs) == 4
    # what does not change the pixels does not change the folder
    assert ProceduralTerrain(seed=5, relief_m=0.0, levels=4, cache_tiles=8).store.dir == base.dir
    ProceduralTerrain(seed=5)._make_tile(*TILES[0])
    assert json.loads((base.dir / "key.json").read_text())["seed"] == 5
    # another seed's tile at the same index is its own, not the stored one of seed 5
    assert ProceduralTerrain(seed=6)._make_tile(*TILES[0]).tobytes() == _generated(seed=6)[TILES[0]].tobytes()
    # a changed generator (sim/terrain.py's bytes) is another code version: another folder
    changed = tmp_path / "terrain.py"
    changed.write_bytes(tile_store._SOURCES[0].read_bytes() + b"\n# changed\n")
    monkeypatch.setattr(tile_store, "_SOURCES", (changed, tile_store._SOURCES[1]))
    monkeypatch.setattr(tile_store, "_version", None)
    assert ProceduralTerrain(seed=5).store.dir.parent != base.dir.parent


def test_damaged_or_foreign_files_are_made_again(store_env, monkeypatch):
    ref = _generated()
    t = ProceduralTerrain(seed=5)
    for k in TILES:
        t._make_tile(*k)
    a, b, c = (t.store._path(*k) for k in TILES)
    a.write_bytes(a.read_bytes()[:1000])                      # truncated
    data = bytearray(b.read_bytes())
    data[len(data) // 2] ^= 0x40                              # one bit flipped in the pixels
    b.write_bytes(bytes(data))
    other = ProceduralTerrain(seed=6)                         # another terrain's file, same index
    other._make_tile(*TILES[2])
    c.write_bytes(other.store._path(*TILES[2]).read_bytes())
    calls = _count_gen(monkeypatch)
    u = ProceduralTerrain(seed=5)
    for k in TILES:
        assert u._make_tile(*k).tobytes() == ref[k].tobytes()
    assert len(calls) == 3 and u.store.hits == 0
    v = ProceduralTerrain(seed=5)                             # written again: served now
    assert all(v._make_tile(*k).tobytes() == ref[k].tobytes() for k in TILES) and v.store.hits == 3
    # a file of another tile of the same terrain, renamed: refused too
    c.write_bytes(a.read_bytes())
    assert ProceduralTerrain(seed=5).store.get(*TILES[2]) is None


def test_unwritable_folder_warns_once_and_tiles_are_still_made(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(tile_store.ENV, str(blocker / "tiles"))
    ref = _generated()
    t = ProceduralTerrain(seed=5)
    with pytest.warns(RuntimeWarning, match="not writable") as w:
        got = [t._make_tile(*k) for k in TILES]
    assert len(w) == 1
    assert all(g.tobytes() == ref[k].tobytes() for g, k in zip(got, TILES))


CHILD = """
from sim.terrain import ProceduralTerrain
t = ProceduralTerrain(seed=5)
for L in range(4):
    for ty in range(3):
        t.tile(L, ty, 0)
print(t.store.writes, t.store.hits)
"""


def test_concurrent_processes_write_whole_identical_tiles(store_env):
    """Several processes making the same tiles at once: every file ends whole and right, no
    temporary file is left, a later reader is served every tile."""
    env = {**os.environ, tile_store.ENV: str(store_env)}
    procs = [subprocess.Popen([sys.executable, "-c", CHILD], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert not list(store_env.rglob("*.tmp"))
    files = sorted(store_env.rglob("*.tile"))
    assert len(files) == 12
    ref = _no_store()
    reader = ProceduralTerrain(seed=5)
    for f in files:
        k = tuple(int(v) for v in f.stem.split("_"))
        assert reader.store.get(*k).tobytes() == ref._make_tile(*k).tobytes()
    assert reader.store.hits == 12
    # each process either made or read each of its 12 tiles
    assert all(sum(int(v) for v in o[0].split()) == 12 for o in outs)
