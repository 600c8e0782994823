"""Map file container: round trip, atomic write, corrupt/foreign/truncated files refused, nothing lost."""

import os

import numpy as np
import pytest

from nbx_edge import mapfile
from nbx_edge.mapfile import MapFileError


def _arrays():
    rng = np.random.default_rng(0)
    return {"keys": rng.integers(-9, 9, 7).astype(np.int64), "lat": rng.normal(size=(3, 4, 5)).astype(np.float32),
            "q": rng.integers(-300, 300, (2, 5, 5, 5)).astype(np.int16), "flags": rng.random(7) > 0.5,
            "empty": np.zeros((0, 3), np.float32)}


def test_round_trip(tmp_path):
    p = tmp_path / "m.nbxmap"
    a = _arrays()
    mapfile.save(p, {"config": {"x": 1}, "frames": 3}, a)
    meta, b = mapfile.load(p)
    assert meta == {"config": {"x": 1}, "frames": 3}
    assert set(b) == set(a)
    for k in a:
        assert b[k].dtype == a[k].dtype and np.array_equal(b[k], a[k])
    assert not [f for f in os.listdir(tmp_path) if f != "m.nbxmap"]  # no temp files left


@pytest.mark.parametrize("damage", ["flip_data", "flip_header", "truncate", "magic", "version", "empty", "append"])
def test_damaged_file_is_refused(tmp_path, damage):
    p = tmp_path / "m.nbxmap"
    mapfile.save(p, {"frames": 1}, _arrays())
    raw = bytearray(p.read_bytes())
    if damage == "flip_data":
        raw[len(raw) // 2] ^= 0x10
    elif damage == "flip_header":
        raw[30] ^= 0x01
    elif damage == "truncate":
        raw = raw[: len(raw) - 100]
    elif damage == "magic":
        raw[0:8] = b"PK\x03\x04xxxx"
    elif damage == "version":
        raw[8] = 99
    elif damage == "empty":
        raw = bytearray()
    elif damage == "append":
        raw += b"\0"
    p.write_bytes(bytes(raw))
    with pytest.raises(MapFileError):
        mapfile.load(p)


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "m.nbxmap"
    mapfile.save(p, {"frames": 1}, _arrays())
    before = p.read_bytes()
    bad = dict(_arrays(), obj=np.array([object()], dtype=object))
    with pytest.raises(TypeError):
        mapfile.save(p, {"frames": 2}, bad)
    with pytest.raises(TypeError):
        mapfile.save(p, {"frames": 2, "not_json": object()}, _arrays())
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.nbxmap"]
    with pytest.raises(IsADirectoryError):
        mapfile.save(tmp_path, {}, _arrays())


def test_no_pickle_in_format(tmp_path):
    p = tmp_path / "m.nbxmap"
    mapfile.save(p, {"frames": 1}, _arrays())
    raw = p.read_bytes()
    assert raw.startswith(mapfile.MAGIC) and b"\x80\x04\x95" not in raw[:200]
