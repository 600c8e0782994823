"""Local query service for planners in another process, and its client ``connect(address)``.

``nbx-edge run --serve ADDRESS`` answers ``is_free``, ``is_free_batch`` and ``occupancy`` from
the live map. Addresses: ``unix:PATH`` or a plain path (Unix socket, created mode 0600, the
default) or ``tcp:HOST:PORT`` with HOST a loopback address (127.0.0.1, ::1, localhost; other
hosts are refused).

Wire protocol (both directions, any number of messages per connection): a 4-byte big-endian
unsigned length L (1 <= L <= 64 MiB), then L bytes of UTF-8 JSON.
  request:  {"id": <int>, "method": "is_free" | "is_free_batch" | "occupancy" | "stats" | "ping",
             "params": {...}}
  response: {"id": <same>, "result": ...} or {"id": ..., "error": {"code": C, "message": M}}
  C is one of "bad_request", "too_large", "unknown_method", "internal", "busy".
At most ``max_connections`` connections are served at once (one thread each); one more gets a
single "busy" error (id null) and is closed. A message must arrive whole within
``message_timeout_s`` of its length prefix, else its connection is closed (a stalled sender
cannot hold a thread and a buffer forever); between messages a connection may idle.
Arrays travel as {"__ndarray__": {"dtype": "<f8", "shape": [...], "data": <base64 of the bytes>}}
(dtypes <f8, <f4, <i8, |u1, |b1), so answers are bit-identical to the in-process ``Edge``.
params: is_free {"segment": [2,3], "radius": float, "unknown_is_free": bool};
is_free_batch {"segments": [N,2,3], ...}; occupancy {"points": [N,3]} -> [probability, state].
No pickle, no code execution; a malformed message gets an error and the connection stays usable
(unless its length prefix was over the limit, which closes it).
"""

from __future__ import annotations

import base64
import ipaddress
import json
import logging
import math
import os
import socket
import socketserver
import struct
import threading
import time

import numpy as np

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 << 20
MAX_POINTS = 2_000_000
MAX_CONNECTIONS = 16
MESSAGE_TIMEOUT_S = 10.0
DTYPES = {"<f8", "<f4", "<i8", "|u1", "|b1"}
_LEN = struct.Struct(">I")


class ServiceError(RuntimeError):
    """An error answer from the service (``code`` names the kind)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


class BadRequest(ValueError):
    pass


# -- encoding ---------------------------------------------------------------------------------------
def encode_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype == np.bool_:
        dt = "|b1"
    else:
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        dt = a.dtype.str
    if dt not in DTYPES:
        a, dt = a.astype("<f8"), "<f8"
    return {"__ndarray__": {"dtype": dt, "shape": list(a.shape), "data": base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()}}


def decode_array(obj, name: str) -> np.ndarray:
    """Array from the wire form (or a nested list of numbers); BadRequest naming ``name``."""
    if isinstance(obj, dict) and "__ndarray__" in obj:
        d = obj["__ndarray__"]
        if not isinstance(d, dict) or d.get("dtype") not in DTYPES:
            raise BadRequest(f"{name}: dtype must be one of {sorted(DTYPES)}")
        shape = d.get("shape")
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 4:
            raise BadRequest(f"{name}: shape must be a list of at most 4 non-negative integers")
        try:
            raw = base64.b64decode(d.get("data", ""), validate=True)
        except (ValueError, TypeError) as e:
            raise BadRequest(f"{name}: data is not base64 ({e})") from None
        dt = np.dtype(d["dtype"])
        if len(raw) != int(np.prod(shape)) * dt.itemsize:
            raise BadRequest(f"{name}: {len(raw)} bytes do not match shape {shape} of {d['dtype']}")
        return np.frombuffer(raw, dtype=dt).reshape(shape).astype(dt.newbyteorder("="))
    try:
        return np.asarray(obj, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        raise BadRequest(f"{name}: not an array of numbers") from None


def _encode(value):
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, (tuple, list)):
        return [_encode(v) for v in value]
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _decode(value):
    if isinstance(value, dict) and "__ndarray__" in value:
        return decode_array(value, "result")
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def send_message(sock: socket.socket, obj) -> None:
    body = json.dumps(_encode(obj), separators=(",", ":"), allow_nan=True).encode()
    if len(body) > MAX_MESSAGE_BYTES:
        raise ValueError(f"message of {len(body)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    sock.sendall(_LEN.pack(len(body)) + body)


def _recv_exact(sock: socket.socket, n: int, deadline: float | None = None) -> bytes | None:
    """n bytes (None at a clean end of stream before the first); deadline: time.monotonic() by
    which all must have arrived (socket.timeout otherwise)."""
    chunks, got = [], 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise socket.timeout(f"message not complete within its deadline ({got} of {n} bytes)")
            sock.settimeout(left)
        c = sock.recv(min(n - got, 1 << 20))
        if not c:
            if got == 0:
                return None
            raise ConnectionError("connection closed inside a message")
        chunks.append(c)
        got += len(c)
    return b"".join(chunks)


def recv_message(sock: socket.socket, max_bytes: int = MAX_MESSAGE_BYTES, body_timeout_s: float | None = None):
    """Next JSON message, None at a clean end of stream. Raises OverflowError for a bad length;
    body_timeout_s: the whole message must arrive within this long of its first byte
    (socket.timeout otherwise; the socket is blocking again afterwards)."""
    head = _recv_exact(sock, 1)
    if head is None:
        return None
    deadline = None if body_timeout_s is None else time.monotonic() + body_timeout_s
    try:
        head += _recv_exact(sock, 3, deadline) or b""
        if len(head) < 4:
            raise ConnectionError("connection closed inside a message")
        (n,) = _LEN.unpack(head)
        if n == 0 or n > max_bytes:
            raise OverflowError(f"message length {n} outside 1..{max_bytes}")
        body = _recv_exact(sock, n, deadline)
    finally:
        if deadline is not None:
            sock.settimeout(None)
    if body is None:
        raise ConnectionError("connection closed inside a message")
    msg = json.loads(body)
    if msg is None:  # None means end of stream to the caller: a JSON null is no message
        raise json.JSONDecodeError("a message must not be null", body.decode(), 0)
    return msg


# -- addresses ----------------------------------------------------------------------------------
def default_address() -> str:
    base = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    return f"unix:{os.path.join(base, f'nbx-edge-{os.getuid()}.sock')}"


def parse_address(address: str) -> tuple[str, object]:
    """("unix", path) or ("tcp", (host, port)); ValueError for non-loopback TCP or a bad form."""
    if address.startswith("tcp:"):
        host, sep, port = address[4:].rpartition(":")
        if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
            raise ValueError(f"TCP address must be tcp:HOST:PORT, got {address!r}")
        host = host.strip("[]")
        if host != "localhost":
            try:
                ip = ipaddress.ip_address(host)
            except ValueError:
                raise ValueError(f"TCP host must be a loopback address, got {host!r}") from None
            if not ip.is_loopback:
                raise ValueError(f"refusing to serve on non-loopback address {host!r} (use 127.0.0.1 or ::1)")
        return "tcp", (host, int(port))
    path = address[5:] if address.startswith("unix:") else address
    if not path:
        raise ValueError("empty Unix socket path")
    return "unix", path


# -- server -------------------------------------------------------------------------------------
class _Handler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        service: QueryService = self.server.service  # type: ignore[attr-defined]
        sock = self.request
        while True:
            try:
                req = recv_message(sock, service.max_message_bytes, service.message_timeout_s)
            except OverflowError as e:
                send_message(sock, {"id": None, "error": {"code": "too_large", "message": str(e)}})
                return
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:  # (nested too deep)
                send_message(sock, {"id": None, "error": {"code": "bad_request", "message": f"not JSON: {e}"}})
                continue
            except (ConnectionError, OSError):  # also socket.timeout: a stalled message
                return
            if req is None:
                return
            send_message(sock, service.answer(req))


class _Capped:
    """ThreadingMixIn servers with at most service.max_connections handler threads."""

    def process_request(self, request, client_address):
        service = self.service  # type: ignore[attr-defined]
        if not service._slots.acquire(blocking=False):
            service.connections_refused += 1
            try:
                request.settimeout(0.5)
                send_message(request, {"id": None, "error": {
                    "code": "busy", "message": f"{service.max_connections} connections already open"}})
            except OSError:
                pass
            self.shutdown_request(request)  # type: ignore[attr-defined]
            return
        try:
            super().process_request(request, client_address)  # type: ignore[misc]
        except BaseException:
            service._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)  # type: ignore[misc]
        finally:
            self.service._slots.release()  # type: ignore[attr-defined]


class QueryService:
    """Serves an Edge-like object (``is_free``, ``is_free_batch``, ``occupancy``, ``stats``)."""

    def __init__(self, edge, address: str | None = None, max_message_bytes: int = MAX_MESSAGE_BYTES,
                 max_points: int = MAX_POINTS, max_connections: int = MAX_CONNECTIONS,
                 message_timeout_s: float = MESSAGE_TIMEOUT_S):
        if max_connections < 1 or not message_timeout_s > 0:
            raise ValueError(f"need max_connections >= 1 and message_timeout_s > 0, got {max_connections}, "
                             f"{message_timeout_s}")
        self.edge = edge
        self.address = address or default_address()
        self.kind, self.target = parse_address(self.address)
        self.max_message_bytes, self.max_points = max_message_bytes, max_points
        self.max_connections, self.message_timeout_s = int(max_connections), float(message_timeout_s)
        self._slots = threading.BoundedSemaphore(self.max_connections)
        self.connections_refused = 0
        self.requests = 0
        self.errors = 0
        self.latency_s = 0.0  # of the last request
        self.observer = None  # optional callback(segments [N,2,3], answers [N]) after is_free queries
        self._server: socketserver.BaseServer | None = None
        self._thread: threading.Thread | None = None

    def answer(self, req) -> dict:
        rid = req.get("id") if isinstance(req, dict) else None
        t0 = time.perf_counter()
        try:
            if not isinstance(req, dict) or not isinstance(req.get("method"), str):
                raise BadRequest("a request is an object with a string 'method'")
            params = req.get("params") or {}
            if not isinstance(params, dict):
                raise BadRequest("'params' must be an object")
            result = self._dispatch(req["method"], params)
            out = {"id": rid, "result": result}
        except BadRequest as e:
            out = {"id": rid, "error": {"code": "bad_request", "message": str(e)}}
        except KeyError as e:
            out = {"id": rid, "error": {"code": "unknown_method", "message": str(e.args[0])}}
        except ValueError as e:  # the map's own validation (shapes, non-finite values)
            out = {"id": rid, "error": {"code": "bad_request", "message": str(e)}}
        except Exception as e:  # noqa: BLE001 - answer, never crash the service
            log.exception("query failed")
            out = {"id": rid, "error": {"code": "internal", "message": f"{type(e).__name__}: {e}"}}
        self.requests += 1
        self.errors += "error" in out
        self.latency_s = time.perf_counter() - t0
        return out

    def _array(self, params: dict, name: str, tail: tuple) -> np.ndarray:
        """params[name] as float64 [N, *tail]."""
        if name not in params:
            raise BadRequest(f"missing parameter {name!r}")
        a = decode_array(params[name], name)
        if a.ndim != len(tail) + 1 or a.shape[1:] != tail:
            want = "x".join(["N"] + [str(s) for s in tail])
            raise BadRequest(f"{name} must have shape [{want}], got {list(a.shape)}")
        if a.size // 3 > self.max_points:
            raise BadRequest(f"{name}: more than {self.max_points} points in one request")
        if a.dtype.kind not in "fiu":
            raise BadRequest(f"{name} must hold numbers, got dtype {a.dtype}")
        return a.astype(np.float64, copy=False)

    @staticmethod
    def _options(params: dict) -> dict:
        radius = params.get("radius", 0.0)
        try:  # an integer too large for a float is no radius either
            bad = isinstance(radius, bool) or not isinstance(radius, (int, float)) or not math.isfinite(radius)
        except OverflowError:
            bad = True
        if bad or radius < 0:
            raise BadRequest(f"radius must be a finite number >= 0, got {radius!r}")
        uif = params.get("unknown_is_free", False)
        if not isinstance(uif, bool):
            raise BadRequest(f"unknown_is_free must be true or false, got {uif!r}")
        extra = set(params) - {"segment", "segments", "points", "radius", "unknown_is_free"}
        if extra:
            raise BadRequest(f"unknown parameters {sorted(extra)}")
        return {"radius": float(radius), "unknown_is_free": uif}

    def _dispatch(self, method: str, params: dict):
        if method == "ping":
            return "pong"
        if method == "stats":
            return self.edge.stats()
        if method == "is_free":
            seg = self._array(params, "segment", (3,))
            if seg.shape != (2, 3):
                raise BadRequest(f"segment must have shape [2x3], got {list(seg.shape)}")
            answer = bool(self.edge.is_free(seg, **self._options(params)))
            self._observe(seg[None], np.array([answer]))
            return answer
        if method == "is_free_batch":
            seg = self._array(params, "segments", (2, 3))
            answers = np.asarray(self.edge.is_free_batch(seg, **self._options(params)), dtype=bool)
            self._observe(seg, answers)
            return answers
        if method == "occupancy":
            pts = self._array(params, "points", (3,))
            if set(params) - {"points"}:
                raise BadRequest(f"unknown parameters {sorted(set(params) - {'points'})}")
            prob, state = self.edge.occupancy(pts)
            return [np.asarray(prob), np.asarray(state)]
        raise KeyError(f"unknown method {method!r} (is_free, is_free_batch, occupancy, stats, ping)")

    def _observe(self, segments, answers) -> None:
        if self.observer is not None:
            try:
                self.observer(segments, answers)
            except Exception:  # a viewer problem must not fail a planner's query
                log.exception("query observer failed")

    def start(self) -> "QueryService":
        if self.kind == "unix":
            path = self.target
            if os.path.exists(path):
                probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    probe.connect(path)
                    raise OSError(f"{path} is in use by a running service")
                except (ConnectionRefusedError, FileNotFoundError):
                    os.unlink(path)  # stale socket of a dead process
                finally:
                    probe.close()
            class _Unix(_Capped, socketserver.ThreadingUnixStreamServer):
                pass

            old = os.umask(0o177)
            try:
                server = _Unix(path, _Handler)
            finally:
                os.umask(old)
            os.chmod(path, 0o600)
        else:
            host, port = self.target
            family = socket.AF_INET6 if ":" in host else socket.AF_INET

            class _TCP(_Capped, socketserver.ThreadingTCPServer):
                address_family = family
                allow_reuse_address = True

            server = _TCP((host, port), _Handler)
            self.address = f"tcp:{host}:{server.server_address[1]}"
        server.daemon_threads = True
        server.service = self  # type: ignore[attr-defined]
        self._server = server
        self._thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, name="query-service", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        if self.kind == "unix" and os.path.exists(self.target):
            os.unlink(self.target)
        self._server = None


# -- client ------------------------------------------------------------------------------------
class EdgeClient:
    """Remote twin of ``Edge``'s query API; one connection, safe to share between threads."""

    def __init__(self, address: str, timeout_s: float = 10.0):
        kind, target = parse_address(address)
        if kind == "unix":
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        else:
            self.sock = socket.socket(socket.AF_INET6 if ":" in target[0] else socket.AF_INET, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        self.sock.connect(target)
        self.address = address
        self._id = 0
        self._lock = threading.Lock()

    def call(self, method: str, **params):
        with self._lock:
            self._id += 1
            try:
                send_message(self.sock, {"id": self._id, "method": method, "params": params})
            except (BrokenPipeError, ConnectionResetError):
                resp = recv_message(self.sock)  # the service's last word before it closed ("busy")
                if resp is None or "error" not in resp:
                    raise
            else:
                resp = recv_message(self.sock)
        if resp is None:
            raise ConnectionError(f"service at {self.address} closed the connection")
        if "error" in resp:
            raise ServiceError(resp["error"].get("code", "internal"), resp["error"].get("message", ""))
        return _decode(resp["result"])

    def is_free(self, segment, radius: float = 0.0, unknown_is_free: bool = False) -> bool:
        """Segment [2,3] (map frame, m): True iff everything within ``radius`` of it is known free."""
        return self.call("is_free", segment=np.asarray(segment, dtype=np.float64), radius=float(radius), unknown_is_free=bool(unknown_is_free))

    def is_free_batch(self, segments, radius: float = 0.0, unknown_is_free: bool = False) -> np.ndarray:
        """Segments [N,2,3] -> bool [N]."""
        return self.call("is_free_batch", segments=np.asarray(segments, dtype=np.float64), radius=float(radius), unknown_is_free=bool(unknown_is_free))

    def occupancy(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Points [N,3] -> (probability [N], state [N])."""
        prob, state = self.call("occupancy", points=np.asarray(points, dtype=np.float64))
        return prob, state

    def stats(self) -> dict:
        return self.call("stats")

    def ping(self) -> bool:
        return self.call("ping") == "pong"

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def connect(address: str | None = None, timeout_s: float = 10.0) -> EdgeClient:
    """Client for a running ``nbx-edge run --serve`` (default address: :func:`default_address`)."""
    return EdgeClient(address or default_address(), timeout_s)
