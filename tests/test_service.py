"""Query service: a client in the same test talks to a running service over a real Unix socket
(and TCP loopback); its answers must equal the in-process Edge's; malformed requests get errors."""

from __future__ import annotations

import json
import os
import socket
import stat
import struct

import numpy as np
import pytest

import nbx_edge
from nbx_edge import Edge, EdgeConfig
from nbx_edge.service import QueryService, ServiceError, parse_address


@pytest.fixture(scope="module")
def edge(random_models_dir):
    from nbx_edge.nets import read_manifest
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    scene = make_scene(seed=1, kind="room")
    flight = make_flight(scene, seed=1, duration_s=2.0, camera_rate_hz=2.0)
    cam = DepthCamera(seed=1)
    precision = "int8" if "int8" in read_manifest(random_models_dir)["graphs"] else "fp32"
    e = Edge(EdgeConfig(map_frame="enu", model_dir=str(random_models_dir), model_precision=precision))
    for f in list(simulate_frames(scene, flight, cam))[:2]:
        e.integrate(f.depth_mm, f.T_world_cam, cam.intrinsics, stamp=f.stamp_s)
    e.flush()
    e.test_bounds = scene.bounds_m
    e.test_origin = flight.T_world_cam[0][:3, 3]
    return e


@pytest.fixture(scope="module")
def service(edge, tmp_path_factory):
    path = tmp_path_factory.mktemp("svc") / "edge.sock"
    svc = QueryService(edge, f"unix:{path}").start()
    yield svc
    svc.stop()
    assert not path.exists()


def _queries(edge, n=300, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = edge.test_bounds
    a = edge.test_origin + rng.normal(0, 1.0, (n, 3))
    b = a + rng.normal(0, 0.5, (n, 3))
    segs = np.stack([a, b], 1)
    pts = rng.uniform(lo - 0.5, hi + 0.5, (2000, 3))
    return segs, pts


def test_socket_is_private(service):
    assert stat.S_IMODE(os.stat(service.target).st_mode) == 0o600


def test_answers_identical_to_edge(edge, service):
    segs, pts = _queries(edge)
    with nbx_edge.connect(service.address) as c:
        assert c.ping()
        for radius, uif in [(0.0, False), (0.15, False), (0.15, True)]:
            want = edge.is_free_batch(segs, radius, uif)
            got = c.is_free_batch(segs, radius=radius, unknown_is_free=uif)
            assert got.dtype == np.bool_ and np.array_equal(got, want)
            assert [c.is_free(s, radius, uif) for s in segs[:20]] == [edge.is_free(s, radius, uif) for s in segs[:20]]
        assert want.any() and not want.all()  # the queries exercise both answers
        p_want, s_want = edge.occupancy(pts)
        p_got, s_got = c.occupancy(pts)
        assert p_got.dtype == p_want.dtype and s_got.dtype == s_want.dtype
        assert np.array_equal(s_got, s_want)
        assert np.array_equal(p_got, p_want, equal_nan=True)
        assert len(np.unique(s_want)) == 3  # unknown, free and occupied all present
        assert c.stats()["frames"] == edge.stats()["frames"]


def _raw(sock, payload: bytes):
    sock.sendall(struct.pack(">I", len(payload)) + payload)
    n = struct.unpack(">I", sock.recv(4))[0]
    buf = b""
    while len(buf) < n:
        buf += sock.recv(n - len(buf))
    return json.loads(buf)


def test_malformed_requests_get_errors(service):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(10)
    s.connect(service.target)
    assert _raw(s, b"{not json")["error"]["code"] == "bad_request"
    assert _raw(s, b'{"id": 1, "method": "launch"}')["error"]["code"] == "unknown_method"
    r = _raw(s, json.dumps({"id": 2, "method": "is_free", "params": {"segment": [[0, 0, 0]]}}).encode())
    assert r["id"] == 2 and "2x3" in r["error"]["message"]
    r = _raw(s, json.dumps({"id": 3, "method": "is_free_batch", "params": {"segments": [[[0, 0, 0], [1, 1, "x"]]]}}).encode())
    assert r["error"]["code"] == "bad_request"
    r = _raw(s, json.dumps({"id": 4, "method": "is_free", "params": {"segment": [[0, 0, 0], [1, 1, 1]], "radius": -1}}).encode())
    assert "radius" in r["error"]["message"]
    r = _raw(s, json.dumps({"id": 5, "method": "occupancy", "params": {"points": {"__ndarray__": {
        "dtype": "<f8", "shape": [2, 3], "data": "AAAA"}}}}).encode())
    assert "do not match" in r["error"]["message"]
    r = _raw(s, json.dumps({"id": 6, "method": "occupancy", "params": {"points": [[0, 0, 0]], "pickle": 1}}).encode())
    assert "unknown parameters" in r["error"]["message"]
    # After all that the connection still answers.
    assert _raw(s, b'{"id": 7, "method": "ping"}')["result"] == "pong"
    # A length prefix over the limit is refused and the connection closed.
    s.sendall(struct.pack(">I", 1 << 30))
    n = struct.unpack(">I", s.recv(4))[0]
    assert json.loads(s.recv(n))["error"]["code"] == "too_large"
    assert s.recv(1) == b""
    s.close()
    with nbx_edge.connect(service.address) as c, pytest.raises(ServiceError, match="bad_request"):
        c.is_free(np.zeros((3, 3)))


def test_tcp_loopback_only(edge):
    with pytest.raises(ValueError, match="non-loopback"):
        parse_address("tcp:0.0.0.0:5000")
    with pytest.raises(ValueError, match="loopback"):
        parse_address("tcp:example.com:5000")
    svc = QueryService(edge, "tcp:127.0.0.1:0").start()
    try:
        segs, _ = _queries(edge, 50, seed=1)
        with nbx_edge.connect(svc.address) as c:
            assert np.array_equal(c.is_free_batch(segs, 0.1), edge.is_free_batch(segs, 0.1))
    finally:
        svc.stop()


def test_refuses_a_live_socket(service, edge):
    with pytest.raises(OSError, match="in use"):
        QueryService(edge, service.address).start()


def _read_reply(sock):
    n = struct.unpack(">I", sock.recv(4))[0]
    buf = b""
    while len(buf) < n:
        buf += sock.recv(n - len(buf))
    return json.loads(buf)


def test_connection_cap_and_stalled_senders(edge, tmp_path):
    """At most max_connections are served (one more gets "busy" and is closed); a sender that
    stalls inside a message is cut off after message_timeout_s and frees its slot; idling between
    messages is fine."""
    import time

    svc = QueryService(edge, f"unix:{tmp_path / 'cap.sock'}", max_connections=3, message_timeout_s=0.5).start()
    socks = []
    try:
        for _ in range(3):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(10)
            s.connect(svc.target)
            assert _raw(s, b'{"id": 1, "method": "ping"}')["result"] == "pong"
            socks.append(s)
        extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        extra.settimeout(10)
        extra.connect(svc.target)
        assert _read_reply(extra)["error"]["code"] == "busy"
        assert extra.recv(1) == b"" and svc.connections_refused == 1
        extra.close()
        with pytest.raises(ServiceError, match="busy"), nbx_edge.connect(svc.address) as c:
            c.ping()
        # A stalled sender: half a message, then nothing. Cut off, not waited for.
        t0 = time.monotonic()
        socks[0].sendall(struct.pack(">I", 100) + b'{"id": 2, "meth')
        assert socks[0].recv(1) == b""
        assert time.monotonic() - t0 < 5.0
        socks[0].close()
        # Its slot is free again (the handler thread may take a moment to finish).
        for _ in range(50):
            try:
                with nbx_edge.connect(svc.address) as c:
                    assert c.ping()
                break
            except ServiceError:
                time.sleep(0.05)
        else:
            raise AssertionError("the stalled connection's slot was never freed")
        time.sleep(1.0)  # longer than message_timeout_s, between messages: still served
        assert _raw(socks[1], b'{"id": 3, "method": "ping"}')["result"] == "pong"
    finally:
        for s in socks:
            s.close()
        svc.stop()
