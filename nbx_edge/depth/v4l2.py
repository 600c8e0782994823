"""V4L2 depth capture (``/dev/videoN``, Z16 or Y16, e.g. a RealSense depth node) with plain
ioctl + mmap streaming, falling back to read() for drivers without streaming. No dependency.

V4L2 gives no intrinsics: they come from the configuration. Buffer timestamps are taken as
CLOCK_MONOTONIC (V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC, what uvcvideo sets); otherwise the
dequeue time is used. When several frames are queued, the newest is returned and the others
counted in ``skipped`` (the mapper wants the freshest frame, not a backlog).
Struct layouts are those of linux/videodev2.h on 64-bit Linux.
"""

from __future__ import annotations

import errno
import fcntl
import mmap
import os
import select
import struct
import time

import numpy as np

from nbx_edge.depth.base import DepthFrame, SourceGone


def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


_R, _W, _RW = 2, 1, 3
CAPABILITY = struct.Struct("16s32s32sIII12x")  # 104 bytes
PIX_FORMAT = struct.Struct("IIIIIIIIIIII")  # v4l2_pix_format, 48 bytes
FORMAT_BYTES = 208  # v4l2_format: u32 type, pad, 200-byte union aligned to 8
REQBUFS = struct.Struct("IIIIB3x")  # 20 bytes
BUFFER = struct.Struct("IIIII4xqqIIBBBB4sIIQIII4x")  # v4l2_buffer, 88 bytes
assert CAPABILITY.size == 104 and REQBUFS.size == 20 and BUFFER.size == 88

VIDIOC_QUERYCAP = _ioc(_R, 0, CAPABILITY.size)
VIDIOC_G_FMT = _ioc(_RW, 4, FORMAT_BYTES)
VIDIOC_S_FMT = _ioc(_RW, 5, FORMAT_BYTES)
VIDIOC_REQBUFS = _ioc(_RW, 8, REQBUFS.size)
VIDIOC_QUERYBUF = _ioc(_RW, 9, BUFFER.size)
VIDIOC_QBUF = _ioc(_RW, 15, BUFFER.size)
VIDIOC_DQBUF = _ioc(_RW, 17, BUFFER.size)
VIDIOC_STREAMON = _ioc(_W, 18, 4)
VIDIOC_STREAMOFF = _ioc(_W, 19, 4)

BUF_TYPE_VIDEO_CAPTURE = 1
MEMORY_MMAP = 1
FIELD_NONE = 1
CAP_VIDEO_CAPTURE = 0x00000001
CAP_READWRITE = 0x01000000
CAP_STREAMING = 0x04000000
CAP_DEVICE_CAPS = 0x80000000
BUF_FLAG_TIMESTAMP_MASK = 0xE000
BUF_FLAG_TIMESTAMP_MONOTONIC = 0x2000


def fourcc(code: str) -> int:
    a, b, c, d = (code + "    ")[:4]
    return ord(a) | ord(b) << 8 | ord(c) << 16 | ord(d) << 24


DEPTH_FORMATS = {"Z16": fourcc("Z16 "), "Y16": fourcc("Y16 ")}


def pack_buffer(index: int = 0) -> bytearray:
    return bytearray(BUFFER.pack(index, BUF_TYPE_VIDEO_CAPTURE, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, b"", 0, MEMORY_MMAP, 0, 0, 0, 0))


def unpack_buffer(buf) -> dict:
    f = BUFFER.unpack(bytes(buf))
    return dict(index=f[0], bytesused=f[2], flags=f[3], tv_sec=f[5], tv_usec=f[6], sequence=f[12], offset=f[14] & 0xFFFFFFFF, length=f[15])


class V4L2Source:
    """Z16/Y16 frames from a V4L2 capture node; ``width``/``height`` 0 keep the driver's format."""

    def __init__(self, path: str, width: int = 0, height: int = 0, pixel_format: str = "Z16",
                 depth_scale_m: float = 0.001, n_buffers: int = 4):
        if pixel_format not in DEPTH_FORMATS:
            raise ValueError(f"pixel_format must be one of {sorted(DEPTH_FORMATS)}, got {pixel_format!r}")
        self.path, self.name = path, f"v4l2:{path}"
        self.width, self.height, self.pixel_format = width, height, pixel_format
        self.depth_scale_m, self.n_buffers = depth_scale_m, n_buffers
        self.fd: int | None = None
        self.maps: list[mmap.mmap] = []
        self.streaming = False
        self.skipped = 0
        self.bytesperline = 0

    def open(self) -> None:
        try:
            self.fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)
        except OSError as e:
            raise SourceGone(e.errno, f"{self.path}: {e.strerror}") from e
        try:
            self._setup()
        except Exception:
            self.close()
            raise

    def _setup(self) -> None:
        cap = bytearray(CAPABILITY.size)
        try:
            fcntl.ioctl(self.fd, VIDIOC_QUERYCAP, cap)
        except OSError as e:
            if e.errno in (errno.ENOTTY, errno.EINVAL):
                raise ValueError(f"{self.path} is not a V4L2 device (VIDIOC_QUERYCAP: {e.strerror})") from None
            raise
        driver, card, _, _, caps, device_caps = CAPABILITY.unpack(bytes(cap))
        caps = device_caps if caps & CAP_DEVICE_CAPS else caps
        if not caps & CAP_VIDEO_CAPTURE:
            name = card.rstrip(b"\0").decode(errors="replace")
            raise ValueError(f"{self.path} ({name}) is not a video capture node")
        fmt = bytearray(FORMAT_BYTES)
        struct.pack_into("I", fmt, 0, BUF_TYPE_VIDEO_CAPTURE)
        fcntl.ioctl(self.fd, VIDIOC_G_FMT, fmt)
        pix = list(PIX_FORMAT.unpack_from(fmt, 8))
        if self.width:
            pix[0], pix[1] = self.width, self.height
        pix[2], pix[3] = DEPTH_FORMATS[self.pixel_format], FIELD_NONE
        pix[4] = pix[5] = 0  # let the driver compute bytesperline / sizeimage
        PIX_FORMAT.pack_into(fmt, 8, *pix)
        fcntl.ioctl(self.fd, VIDIOC_S_FMT, fmt)
        pix = PIX_FORMAT.unpack_from(fmt, 8)
        if pix[2] != DEPTH_FORMATS[self.pixel_format]:
            raise ValueError(f"{self.path} refused pixel format {self.pixel_format} (not a depth node?)")
        self.width, self.height, self.bytesperline = pix[0], pix[1], pix[4] or pix[0] * 2
        if caps & CAP_STREAMING:
            self._start_streaming()
        elif not caps & CAP_READWRITE:
            raise ValueError(f"{self.path} supports neither streaming nor read()")

    def _start_streaming(self) -> None:
        req = bytearray(REQBUFS.pack(self.n_buffers, BUF_TYPE_VIDEO_CAPTURE, MEMORY_MMAP, 0, 0))
        fcntl.ioctl(self.fd, VIDIOC_REQBUFS, req)
        count = REQBUFS.unpack(bytes(req))[0]
        if count < 1:
            raise OSError(errno.ENOMEM, f"{self.path}: driver gave no buffers")
        for i in range(count):
            b = pack_buffer(i)
            fcntl.ioctl(self.fd, VIDIOC_QUERYBUF, b)
            info = unpack_buffer(b)
            self.maps.append(mmap.mmap(self.fd, info["length"], mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE, offset=info["offset"]))
            fcntl.ioctl(self.fd, VIDIOC_QBUF, b)
        fcntl.ioctl(self.fd, VIDIOC_STREAMON, struct.pack("I", BUF_TYPE_VIDEO_CAPTURE))
        self.streaming = True

    def close(self) -> None:
        if self.fd is None:
            return
        try:
            if self.streaming:
                fcntl.ioctl(self.fd, VIDIOC_STREAMOFF, struct.pack("I", BUF_TYPE_VIDEO_CAPTURE))
        except OSError:
            pass
        for m in self.maps:
            m.close()
        self.maps, self.streaming = [], False
        os.close(self.fd)
        self.fd = None

    def _image(self, data: bytes | memoryview, nbytes: int) -> np.ndarray:
        rows = np.frombuffer(data, dtype="<u2", count=self.bytesperline * self.height // 2)
        return rows.reshape(self.height, self.bytesperline // 2)[:, : self.width].astype(np.uint16)

    def read(self, timeout_s: float) -> DepthFrame | None:
        if self.fd is None:
            raise SourceGone(errno.EBADF, f"{self.path} is not open")
        r, _, x = select.select([self.fd], [], [self.fd], timeout_s)
        if x:
            raise SourceGone(errno.ENODEV, f"{self.path}: device error")
        if not r:
            return None
        try:
            if not self.streaming:
                data = os.read(self.fd, self.bytesperline * self.height)
                return DepthFrame(self._image(data, len(data)), time.monotonic(), self.depth_scale_m)
            newest = None
            while True:  # drain the queue, keep the newest buffer
                b = pack_buffer()
                try:
                    fcntl.ioctl(self.fd, VIDIOC_DQBUF, b)
                except BlockingIOError:
                    break
                if newest is not None:
                    fcntl.ioctl(self.fd, VIDIOC_QBUF, pack_buffer(newest["index"]))
                    self.skipped += 1
                newest = unpack_buffer(b)
            if newest is None:
                return None
            depth = self._image(self.maps[newest["index"]], newest["bytesused"])
            fcntl.ioctl(self.fd, VIDIOC_QBUF, pack_buffer(newest["index"]))
        except OSError as e:
            if e.errno in (errno.ENODEV, errno.EIO, errno.ENXIO, errno.EBADF):
                raise SourceGone(e.errno, f"{self.path}: {e.strerror}") from e
            raise
        if newest["flags"] & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC:
            stamp = newest["tv_sec"] + newest["tv_usec"] * 1e-6
        else:
            stamp = time.monotonic()
        return DepthFrame(depth, stamp, self.depth_scale_m, None, newest["sequence"])
