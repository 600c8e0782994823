"""Property-based fuzzing (hypothesis) of the three parsers that read untrusted bytes: the raw
depth-frame header/stream, the map file, and the query service's requests (in process and over
a real Unix socket). Each either parses or raises its own documented error; nothing else."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import struct
import tempfile
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from nbx_edge import mapfile
from nbx_edge.depth import rawstream as rs
from nbx_edge.depth.base import EndOfStream

from fault_helpers import SMALL, make_edge, small_depth

# derandomized: the same examples on every run (CI), no example database on disk
FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
                database=None, derandomize=True)
EXAMPLES = {"header": 400, "stream": 150, "mapfile_bytes": 200, "mapfile_header": 200, "request": 400,
            "socket": 60}


# --- raw frame header and stream -----------------------------------------------------------------
header_fields = st.tuples(
    st.sampled_from([rs.MAGIC, b"NBXE", b"\0\0\0\0"]), st.sampled_from([1, 0, 2, 65535]),
    st.sampled_from([64, 0, 63, 128, 5000]), st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 32 - 1),
    st.sampled_from([1, 0, 2]), st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 64 - 1),
    st.floats(allow_nan=True, allow_infinity=True, width=32), *[st.floats(width=32)] * 4,
    st.integers(0, 2 ** 32 - 1))


@settings(FUZZ, max_examples=EXAMPLES["header"])
@example(fields=(rs.MAGIC, 2, 64, 8, 6, 1, 7, 123, 0.001, 525.0, 525.0, 3.5, 2.5, 96), small_side=False, tail=b"",
         crc=True, payload_crc=0xDEADBEEF)   # a valid version-2 header is accepted with its payload CRC
@given(fields=header_fields, small_side=st.booleans(), tail=st.binary(max_size=8), crc=st.booleans(),
       payload_crc=st.integers(0, 2 ** 32 - 1))
def test_header_parser(fields, small_side, tail, crc, payload_crc):
    f = list(fields)
    if small_side:  # make the size plausible often enough to reach the later checks
        f[3], f[4] = f[3] % 9000, f[4] % 9000
        if f[13] % 2:
            f[13] = f[3] * f[4] * 2
    head = bytearray(rs.HEADER.pack(*f))
    if crc:  # a valid header CRC-32 (version 2), so the field checks behind it are fuzzed too
        struct.pack_into("<I", head, rs.CRC_OFFSET, payload_crc)
        struct.pack_into("<I", head, rs.CRC_OFFSET + 4, zlib.crc32(head[:rs.CRC_OFFSET + 4]))
    buf = bytes(head) + tail
    try:
        h = rs.parse_header(buf)
    except rs.HeaderError:
        return
    assert 1 <= h["width"] <= rs.MAX_SIDE and 1 <= h["height"] <= rs.MAX_SIDE
    assert h["payload_bytes"] == h["width"] * h["height"] * 2 and h["depth_scale_m"] > 0
    k = h["intrinsics"]
    assert k is None or (k.fx > 0 and k.fy > 0 and np.all(np.isfinite([k.fx, k.fy, k.cx, k.cy])))
    assert h["payload_crc32"] == (payload_crc if crc and f[1] >= 2 else None)


@settings(FUZZ, max_examples=50)
@given(buf=st.binary(max_size=200))
def test_header_parser_short_or_random_bytes(buf):
    try:
        rs.parse_header(buf)
    except rs.HeaderError:
        pass


@settings(FUZZ, max_examples=EXAMPLES["stream"])
@given(chunks=st.lists(st.one_of(st.binary(max_size=300), st.integers(0, 3)), max_size=8))
def test_stream_recovers_every_whole_frame(chunks):
    """Random garbage (never containing the magic) between valid frames: every frame comes out,
    in order and bit-exact; garbage is skipped and counted."""
    frames = {k: small_depth(k)[:8, :12].copy() for k in range(4)}
    data, want, seq = b"", [], 0
    for c in chunks:
        if isinstance(c, bytes):
            data += c.replace(rs.MAGIC, b"NBX_")
        else:
            seq += 1
            data += rs.pack_frame(frames[c], seq, 0.001, None, seq)
            want.append((seq, c))
    with tempfile.NamedTemporaryFile(suffix=".nbxd", delete=False) as f:
        f.write(data)
    try:
        src = rs.RawStreamSource(f.name, chunk_bytes=97)  # small reads: frames split across reads
        src.open()
        got = []
        try:
            while True:
                fr = src.read(0.5)
                if fr is None:
                    break
                got.append(fr)
        except EndOfStream:
            pass
        src.close()
    finally:
        os.unlink(f.name)
    assert [g.sequence for g in got] == [s for s, _ in want]
    for g, (_, k) in zip(got, want):
        np.testing.assert_array_equal(g.depth, frames[k])


# --- map file ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def map_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("fz") / "a.nbxmap"
    mapfile.save(p, {"config": {}, "frames": 1}, {"x": np.arange(20, dtype=np.int16), "y": np.ones((2, 3), bool)})
    return p.read_bytes()


def _load_bytes(b: bytes):
    with tempfile.NamedTemporaryFile(suffix=".nbxmap", delete=False) as f:
        f.write(b)
    try:
        return mapfile.load(f.name)
    finally:
        os.unlink(f.name)


@settings(FUZZ, max_examples=EXAMPLES["mapfile_bytes"])
@given(data=st.data())
def test_mapfile_damage_is_always_refused(map_bytes, data):
    b = bytearray(map_bytes)
    kind = data.draw(st.sampled_from(["flip", "truncate", "insert", "overwrite"]))
    i = data.draw(st.integers(0, len(b) - 1))
    if kind == "flip":
        b[i] ^= 1 << data.draw(st.integers(0, 7))
    elif kind == "truncate":
        del b[i:]
    elif kind == "insert":
        b[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    else:
        new = data.draw(st.binary(min_size=1, max_size=16))
        if bytes(b[i:i + len(new)]) == new:
            return
        b[i:i + len(new)] = new
    with pytest.raises(mapfile.MapFileError):
        _load_bytes(bytes(b))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=20)
entry = st.fixed_dictionaries({}, optional={
    "name": st.one_of(st.sampled_from(["x", "y"]), json_values),
    "dtype": st.one_of(st.sampled_from(sorted(mapfile.ALLOWED_DTYPES) + ["object", "<U4"]), json_values),
    "shape": st.one_of(st.lists(st.integers(-2, 2 ** 40), max_size=4), json_values),
    "offset": st.one_of(st.integers(-8, 200), json_values),
    "nbytes": st.one_of(st.integers(-8, 200), json_values)})


@settings(FUZZ, max_examples=EXAMPLES["mapfile_header"])
@given(meta=json_values, entries=st.one_of(st.lists(st.one_of(entry, json_values), max_size=4), json_values),
       payload=st.binary(max_size=256))
def test_mapfile_crafted_header_with_valid_checksum(meta, entries, payload):
    """A file nbx-edge never wrote, but with a correct checksum: parsed or MapFileError, never another."""
    h = json.dumps({"meta": meta, "arrays": entries}).encode()
    body = mapfile.MAGIC + struct.pack("<IQ", mapfile.FORMAT_VERSION, len(h)) + h + payload
    try:
        meta2, arrays = _load_bytes(body + hashlib.sha256(body).digest())
    except mapfile.MapFileError:
        return
    assert isinstance(meta2, dict) and all(isinstance(a, np.ndarray) for a in arrays.values())


# --- query service -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from nbx_edge.frames import R_BODY_CAM_FORWARD, make_transform
    from nbx_edge.service import QueryService

    edge = make_edge(decode_max_voxels_per_frame=2)
    edge.integrate(small_depth(0, 1000, patch=True), make_transform(R_BODY_CAM_FORWARD, [0.5, 0.5, -1.5]), SMALL)
    edge.flush()
    path = tmp_path_factory.mktemp("svc") / "q.sock"
    svc = QueryService(edge, f"unix:{path}", max_points=10_000).start()
    yield svc
    svc.stop()


def _arr(a):
    from nbx_edge.service import encode_array

    return encode_array(np.asarray(a))


numbers = st.one_of(st.floats(), st.integers(-10 ** 30, 10 ** 30), st.booleans(), st.none(), st.text(max_size=3))
arrays = st.one_of(
    st.lists(st.lists(numbers, max_size=4), max_size=4),
    st.lists(st.lists(st.lists(numbers, max_size=4), max_size=3), max_size=3),
    st.builds(lambda n, v: _arr(np.full((n, 3), v)), st.integers(0, 20), st.floats()),
    st.builds(lambda n, v: _arr(np.full((n, 2, 3), v)), st.integers(0, 20), st.floats(-5, 5)),
    st.fixed_dictionaries({"__ndarray__": st.fixed_dictionaries({}, optional={
        "dtype": st.one_of(st.sampled_from(["<f8", "<f4", "<i8", "|u1", "|b1", "<U2", "O"]), json_values),
        "shape": st.one_of(st.lists(st.integers(-1, 2 ** 33), max_size=5), json_values),
        "data": st.one_of(st.binary(max_size=64).map(lambda b: __import__("base64").b64encode(b).decode()),
                          json_values)})}),
    json_values)
params = st.fixed_dictionaries({}, optional={
    "segment": arrays, "segments": arrays, "points": arrays,
    "radius": st.one_of(st.floats(), st.integers(-10 ** 400, 10 ** 400), json_values),
    "unknown_is_free": st.one_of(st.booleans(), json_values),
    "extra": json_values})
requests = st.one_of(
    st.fixed_dictionaries({"method": st.sampled_from(["is_free", "is_free_batch", "occupancy", "stats", "ping"])},
                          optional={"id": json_values, "params": st.one_of(params, json_values)}),
    st.fixed_dictionaries({}, optional={"method": json_values, "id": json_values, "params": json_values}),
    json_values)


@settings(FUZZ, max_examples=EXAMPLES["request"])
@given(req=requests)
@example({"method": "is_free", "params": {"segment": [[0, 0, 0], [1, 1, 1]], "radius": 10 ** 400}})
@example({"method": "is_free", "params": {"segment": [[0, 0, 0], [1, 1, 10 ** 400]]}})
@example({"method": "occupancy", "params": {"points": {"__ndarray__": {"dtype": "<f8", "shape": [2 ** 32, 2 ** 32],
                                                                       "data": ""}}}})
@example({"method": "is_free_batch", "params": {"segments": [[[0, 0, 0], [1, 1, 1]]] * 3, "radius": float("nan")}})
def test_service_answers_every_request(service, req):
    out = service.answer(req)
    assert set(out) == {"id", "result"} or set(out) == {"id", "error"}
    if "error" in out:
        # a caller's mistake is never the service's: no "internal" errors from bad input
        assert out["error"]["code"] in ("bad_request", "unknown_method"), out
    json.dumps(__import__("nbx_edge.service", fromlist=["_encode"])._encode(out), allow_nan=True)


@settings(FUZZ, max_examples=EXAMPLES["socket"])
@given(msgs=st.lists(st.one_of(st.binary(min_size=1, max_size=200),
                               requests.map(lambda r: json.dumps(r, allow_nan=True).encode()),
                               st.just(b"[" * 5000 + b"]" * 5000),  # deeper than the JSON parser goes
                               st.just(b"\xff\xfe not utf-8")), min_size=1, max_size=5))
def test_service_socket_survives_garbage_messages(service, msgs):
    from nbx_edge.service import recv_message

    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(20)
    s.connect(service.target)
    try:
        for m in msgs:
            s.sendall(struct.pack(">I", len(m)) + m)
            r = recv_message(s)
            assert r is not None and ("result" in r or "error" in r)
        s.sendall(struct.pack(">I", 29) + b'{"id": 9, "method": "ping"}  ')
        assert recv_message(s)["result"] == "pong"  # the connection is still usable
    finally:
        s.close()


def test_oversized_requests_are_refused_and_the_service_keeps_serving(service):
    from nbx_edge.service import encode_array, recv_message

    out = service.answer({"id": 1, "method": "occupancy", "params": {"points": encode_array(np.zeros((10_001, 3)))}})
    assert out["error"]["code"] == "bad_request" and "more than 10000 points" in out["error"]["message"]
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(20)
    s.connect(service.target)
    try:
        s.sendall(struct.pack(">I", service.max_message_bytes + 1))  # announced, never sent
        assert recv_message(s)["error"]["code"] == "too_large"
        assert s.recv(1) == b""  # that connection is closed ...
    finally:
        s.close()
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # ... the service is not
    s.settimeout(20)
    s.connect(service.target)
    try:
        s.sendall(struct.pack(">I", 27) + b'{"id": 2, "method": "ping"}')
        assert recv_message(s)["result"] == "pong"
    finally:
        s.close()
