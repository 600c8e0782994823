"""Raw depth frame stream over a FIFO, character device or any byte stream.

Each frame is a 64-byte little-endian header followed by the pixels:

| offset | type    | field          | meaning                                                   |
|--------|---------|----------------|-----------------------------------------------------------|
| 0      | char[4] | magic          | ``b"NBXD"``                                               |
| 4      | u16     | version        | 2 (1: the same without checksums, still read)             |
| 6      | u16     | header_bytes   | 64 (payload starts here)                                  |
| 8      | u32     | width          | pixels, 1..8192                                           |
| 12     | u32     | height         | pixels, 1..8192                                           |
| 16     | u32     | pixel_format   | 1 = uint16 depth, little-endian, row-major (Z16)          |
| 20     | u32     | sequence       | frame counter of the producer                             |
| 24     | u64     | stamp_ns       | capture time, CLOCK_MONOTONIC ns of this host; 0 = on arrival |
| 32     | f32     | depth_scale_m  | metres per depth unit (0.001 for millimetres)             |
| 36     | f32x4   | fx, fy, cx, cy | pinhole intrinsics in pixels; all 0 = use the configured ones |
| 52     | u32     | payload_bytes  | width * height * 2                                        |
| 56     | u32     | payload_crc32  | zlib CRC-32 of the payload (version 1: reserved, zero)    |
| 60     | u32     | header_crc32   | zlib CRC-32 of bytes 0..59 (version 1: reserved, zero)    |

A reader that loses sync (bytes that are not a header) skips to the next ``NBXD`` and counts
the bytes it skipped; a header with bad fields (or, version 2, a bad header CRC) is skipped and
counted. A version-2 frame whose payload CRC does not match is dropped and counted, and the reader
looks for the next header right after the bad one's magic, so a torn or corrupted frame costs only
itself (a version-1 header with plausible but wrong fields still swallows what its payload_bytes
claim). The stream is
back-pressured: a writer blocks while nbx-edge is busy integrating, so a live producer should
drop frames itself rather than queue them.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import stat
import struct
import time
import zlib

import numpy as np

from nbx_edge.depth.base import DepthFrame, SourceGone
from nbx_edge.intrinsics import Intrinsics

log = logging.getLogger(__name__)

MAGIC = b"NBXD"
VERSION = 2  # what pack_frame writes; VERSIONS are read
VERSIONS = (1, 2)
HEADER = struct.Struct("<4sHHIIIIQfffffI8x")  # the fields of both versions; version 2 puts CRCS at 56
CRCS = struct.Struct("<II")  # payload_crc32, header_crc32 (over bytes 0..59)
CRC_OFFSET = 56
HEADER_BYTES = HEADER.size  # 64
PIXEL_Z16 = 1
MAX_SIDE = 8192
assert HEADER_BYTES == 64


def pack_frame(depth: np.ndarray, stamp_ns: int = 0, depth_scale_m: float = 0.001,
               intrinsics: Intrinsics | None = None, sequence: int = 0, version: int = VERSION) -> bytes:
    """Header + pixels for one uint16 depth image [H, W] (version 2: with CRCs; 1: without)."""
    if version not in VERSIONS:
        raise ValueError(f"version must be one of {VERSIONS}, got {version}")
    depth = np.ascontiguousarray(depth, dtype="<u2")
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
    h, w = depth.shape
    k = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy) if intrinsics else (0.0, 0.0, 0.0, 0.0)
    payload = depth.tobytes()
    header = bytearray(HEADER.pack(MAGIC, version, HEADER_BYTES, w, h, PIXEL_Z16, sequence & 0xFFFFFFFF,
                                   int(stamp_ns), float(depth_scale_m), *k, len(payload)))
    if version >= 2:
        struct.pack_into("<I", header, CRC_OFFSET, zlib.crc32(payload))
        struct.pack_into("<I", header, CRC_OFFSET + 4, zlib.crc32(header[:CRC_OFFSET + 4]))
    return bytes(header) + payload


class HeaderError(ValueError):
    pass


def parse_header(buf: bytes) -> dict:
    """Fields of a 64-byte header; HeaderError naming the bad field."""
    if len(buf) < HEADER_BYTES:
        raise HeaderError(f"header needs {HEADER_BYTES} bytes, got {len(buf)}")
    (magic, version, header_bytes, w, h, fmt, seq, stamp_ns, scale, fx, fy, cx, cy, payload) = HEADER.unpack(buf[:HEADER_BYTES])
    payload_crc, header_crc = CRCS.unpack_from(buf, CRC_OFFSET)
    if magic != MAGIC:
        raise HeaderError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version not in VERSIONS:
        raise HeaderError(f"unsupported frame version {version} (this reader speaks {VERSIONS})")
    if version >= 2 and zlib.crc32(bytes(buf[:CRC_OFFSET + 4])) != header_crc:
        raise HeaderError("header_crc32 mismatch (a corrupted header)")
    if header_bytes < HEADER_BYTES or header_bytes > 4096:
        raise HeaderError(f"bad header_bytes {header_bytes}")
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise HeaderError(f"frame size {w}x{h} outside 1..{MAX_SIDE}")
    if fmt != PIXEL_Z16:
        raise HeaderError(f"unsupported pixel_format {fmt} (1 = uint16 depth)")
    if payload != w * h * 2:
        raise HeaderError(f"payload_bytes {payload} != width*height*2 = {w * h * 2}")
    if not (np.isfinite(scale) and scale > 0):
        raise HeaderError(f"depth_scale_m must be positive, got {scale}")
    intr = None
    if fx > 0 and fy > 0:
        if not all(np.isfinite(v) for v in (fx, fy, cx, cy)):
            raise HeaderError(f"intrinsics must be finite, got fx={fx} fy={fy} cx={cx} cy={cy}")
        intr = Intrinsics(w, h, float(fx), float(fy), float(cx), float(cy))
    return dict(header_bytes=header_bytes, width=w, height=h, sequence=seq, stamp_ns=stamp_ns,
                depth_scale_m=float(scale), intrinsics=intr, payload_bytes=payload,
                payload_crc32=payload_crc if version >= 2 else None)


class RawStreamSource:
    """Frames from a FIFO / character device / file path in the format above."""

    def __init__(self, path: str, chunk_bytes: int = 1 << 20, once: bool = False):
        self.path = path
        self.once = once  # the stream ends (EndOfStream) when the writer closes, instead of waiting for another
        self.name = f"stream:{path}"
        self.chunk_bytes = chunk_bytes
        self.fd: int | None = None
        self.buf = bytearray()
        self.skipped_bytes = 0
        self.bad_frames = 0  # headers refused and (version 2) payloads with a wrong CRC
        self.bad_payloads = 0
        self.frames = 0
        self._regular = False

    def open(self) -> None:
        if not os.path.exists(self.path):
            raise SourceGone(errno.ENOENT, f"{self.path} does not exist")
        self.fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK)
        self._regular = stat.S_ISREG(os.fstat(self.fd).st_mode)
        self.buf.clear()

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        self.buf.clear()

    def _fill(self, deadline: float) -> bool:
        """Read what is available, waiting until ``deadline``; False on timeout."""
        if self.fd is None:
            raise SourceGone(errno.EBADF, f"{self.path} is not open")
        wait = max(0.0, deadline - time.monotonic())
        r, _, _ = select.select([self.fd], [], [], wait)
        if not r:
            return False
        try:
            data = os.read(self.fd, self.chunk_bytes)
        except BlockingIOError:
            return False
        except OSError as e:  # ENODEV, EIO: device gone
            raise SourceGone(e.errno, f"{self.path}: {e.strerror}") from e
        if not data:
            if self._regular or self.once:
                from nbx_edge.depth.base import EndOfStream

                raise EndOfStream(self.path)
            raise SourceGone(errno.EPIPE, f"{self.path}: writer closed the stream")
        self.buf += data
        return True

    def _next_frame(self) -> DepthFrame | None:
        while True:
            i = self.buf.find(MAGIC)
            if i < 0:
                keep = len(MAGIC) - 1  # a magic split across reads
                drop = max(0, len(self.buf) - keep)
                self.skipped_bytes += drop
                del self.buf[:drop]
                return None
            if i > 0:
                self.skipped_bytes += i
                del self.buf[:i]
            if len(self.buf) < HEADER_BYTES:
                return None
            try:
                h = parse_header(bytes(self.buf[:HEADER_BYTES]))
            except HeaderError as e:
                self.bad_frames += 1
                log.warning("%s: skipping a bad frame header: %s", self.path, e)
                del self.buf[: len(MAGIC)]  # resync on the next magic
                continue
            total = h["header_bytes"] + h["payload_bytes"]
            if len(self.buf) < total:
                return None
            payload = bytes(self.buf[h["header_bytes"]:total])
            if h["payload_crc32"] is not None and zlib.crc32(payload) != h["payload_crc32"]:
                self.bad_frames += 1
                self.bad_payloads += 1
                log.warning("%s: dropping frame %d: payload CRC mismatch (torn or corrupted)", self.path,
                            h["sequence"])
                del self.buf[: len(MAGIC)]  # the next frame may start inside the claimed payload
                continue
            del self.buf[:total]
            depth = np.frombuffer(payload, dtype="<u2").reshape(h["height"], h["width"]).astype(np.uint16)
            stamp = h["stamp_ns"] * 1e-9 if h["stamp_ns"] else time.monotonic()
            self.frames += 1
            return DepthFrame(depth, stamp, h["depth_scale_m"], h["intrinsics"], h["sequence"])

    def read(self, timeout_s: float) -> DepthFrame | None:
        deadline = time.monotonic() + timeout_s
        while True:
            frame = self._next_frame()
            if frame is not None:
                return frame
            if not self._fill(deadline):
                return None
