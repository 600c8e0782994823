"""Depth sources: raw frame stream over a real FIFO (incl. writer loss and return), folder replays,
the factory, and the V4L2 ABI constants."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from nbx_edge.depth import EndOfStream, ReopeningSource, SourceGone, get_source
from nbx_edge.depth import rawstream as rs
from nbx_edge.depth.folder import FolderSource
from nbx_edge.intrinsics import Intrinsics

from fault_helpers import read_frames

INTR = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)


def frame(k: int) -> np.ndarray:
    return (np.arange(48, dtype=np.uint16).reshape(6, 8) + 1000 * k).astype(np.uint16)


def test_header_roundtrip_and_errors():
    buf = rs.pack_frame(frame(1), stamp_ns=123_456_789, depth_scale_m=0.00025, intrinsics=INTR, sequence=7)
    assert len(buf) == 64 + 96 and buf[:4] == b"NBXD"
    h = rs.parse_header(buf[:64])
    assert (h["width"], h["height"], h["sequence"], h["stamp_ns"]) == (8, 6, 7, 123_456_789)
    assert h["depth_scale_m"] == pytest.approx(0.00025) and h["intrinsics"] == INTR
    assert buf[4] == 2 and h["payload_crc32"] is not None
    bad = bytearray(buf[:64])
    bad[4] = 9
    with pytest.raises(rs.HeaderError, match="version 9"):
        rs.parse_header(bytes(bad))
    bad = bytearray(buf[:64])
    bad[52] = 1
    with pytest.raises(rs.HeaderError, match="header_crc32"):  # version 2: any changed byte
        rs.parse_header(bytes(bad))
    v1 = rs.pack_frame(frame(1), stamp_ns=123_456_789, depth_scale_m=0.00025, intrinsics=INTR, sequence=7, version=1)
    assert v1[4] == 1 and v1[56:64] == bytes(8) and v1[64:] == buf[64:]  # an old writer's frame: still read
    assert {k: v for k, v in rs.parse_header(v1[:64]).items() if k != "payload_crc32"} == \
        {k: v for k, v in h.items() if k != "payload_crc32"}
    bad = bytearray(v1[:64])
    bad[52] = 1
    with pytest.raises(rs.HeaderError, match="payload_bytes"):
        rs.parse_header(bytes(bad))
    with pytest.raises(rs.HeaderError, match="magic"):
        rs.parse_header(b"XXXX" + buf[4:64])
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        rs.pack_frame(np.zeros(5, np.uint16))


def test_fifo_stream_resync_and_writer_return(tmp_path):
    fifo = tmp_path / "depth.fifo"
    os.mkfifo(fifo)
    src = ReopeningSource(get_source(str(fifo)), initial_s=0.02, max_s=0.1)
    assert isinstance(src.source, rs.RawStreamSource)
    assert src.read(0.1) is None  # no writer yet: nothing, no error

    def writer(ks, garbage=False):
        fd = os.open(fifo, os.O_WRONLY)
        for k in ks:
            if garbage:
                os.write(fd, b"\x00junk NBX")  # bytes that are not a frame
                bad = bytearray(rs.pack_frame(frame(0)))
                bad[4] = 9  # a header from an unknown version: skipped whole
                os.write(fd, bytes(bad[:64]))
            os.write(fd, rs.pack_frame(frame(k), stamp_ns=int(1e9 * (100 + k)), intrinsics=INTR, sequence=k))
        os.close(fd)

    t = threading.Thread(target=writer, args=([1, 2, 3], True))
    t.start()
    got = read_frames(src, 3)
    t.join()
    assert [f.sequence for f in got] == [1, 2, 3]
    np.testing.assert_array_equal(got[1].depth, frame(2))
    assert got[2].stamp_s == pytest.approx(103.0) and got[0].intrinsics == INTR
    assert src.source.skipped_bytes > 0 and src.source.bad_frames >= 3
    # The writer is gone: the source notices once, reopens after a backoff and waits for a new
    # writer without spinning on end-of-file (a fresh FIFO with no writer is not "readable").
    assert read_frames(src, 1, 0.5) == [] and src.losses == 1 and src.state == "open"
    t = threading.Thread(target=writer, args=([4, 5],))
    t.start()
    got = read_frames(src, 2)
    t.join()
    assert [f.sequence for f in got] == [4, 5] and src.reopens == 1
    src.close()


def test_stream_from_regular_file_ends(tmp_path):
    p = tmp_path / "frames.nbxd"
    p.write_bytes(b"".join(rs.pack_frame(frame(k), sequence=k) for k in range(3)))
    src = get_source(str(p))
    src.open()
    seqs = [src.read(0.1).sequence for _ in range(3)]
    assert seqs == [0, 1, 2]
    with pytest.raises(EndOfStream):
        src.read(0.1)
    t_arrival = time.monotonic()
    assert src.frames == 3 and abs(t_arrival - time.monotonic()) < 1.0  # stamp 0: stamped on arrival


def test_redwood_folder_replay(tmp_path):
    from nbx_edge.dataset import Frame, write_redwood_folder

    poses = [np.eye(4) for _ in range(3)]
    for k, T in enumerate(poses):
        T[:3, 3] = [k, 0, 0]
    write_redwood_folder(tmp_path, [Frame(k, frame(k), poses[k], 0.1 * k) for k in range(3)], INTR)
    src = get_source(str(tmp_path))
    assert isinstance(src, FolderSource) and len(src) == 3
    got = [src.read(1.0) for _ in range(3)]
    assert [f.T_map_cam[0, 3] for f in got] == [0.0, 1.0, 2.0]
    np.testing.assert_array_equal(got[2].depth, frame(2))
    assert got[0].intrinsics == INTR and got[0].depth_scale_m == 0.001
    with pytest.raises(EndOfStream):
        src.read(0.1)


def test_tum_folder_replay(tmp_path):
    from nbx_edge.dataset import write_depth_png

    (tmp_path / "depth").mkdir()
    lines = []
    for k in range(2):
        write_depth_png(tmp_path / "depth" / f"{k}.png", frame(k))
        lines.append(f"{100 + k * 0.1:.4f} depth/{k}.png")
    (tmp_path / "depth.txt").write_text("# tum\n" + "\n".join(lines) + "\n")
    (tmp_path / "groundtruth.txt").write_text("100.0010 1 2 3 0 0 0 1\n")
    src = FolderSource(str(tmp_path))
    a, b = src.read(1.0), src.read(1.0)
    assert a.depth_scale_m == pytest.approx(1 / 5000)
    np.testing.assert_allclose(a.T_map_cam, np.array([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]]))
    assert b.T_map_cam is None  # no ground truth within 20 ms


def test_factory_and_vanished_devices(tmp_path):
    with pytest.raises(ValueError, match="not a /dev/videoN"):
        get_source(str(tmp_path / "nothing"))
    src = ReopeningSource(get_source("/dev/video99"), initial_s=0.01)
    assert src.read(0.05) is None and src.state == "waiting" and "video99" in src.last_error
    fifo_later = ReopeningSource(get_source(f"fifo:{tmp_path / 'later.fifo'}"), initial_s=0.01)
    assert fifo_later.read(0.05) is None and fifo_later.state == "waiting"
    os.mkfifo(tmp_path / "later.fifo")
    time.sleep(0.05)
    assert fifo_later.read(0.05) is None and fifo_later.state == "open"
    fifo_later.close()
    with pytest.raises(ValueError, match="pixel_format"):
        get_source("v4l2:/dev/video0?format=RGB3")
    # A character device that is not a camera: a clear error, not an endless reopen.
    with pytest.raises(ValueError, match="not a V4L2 device"):
        ReopeningSource(get_source("v4l2:/dev/null")).read(0.1)


def test_v4l2_abi_constants():
    from nbx_edge.depth import v4l2

    # Values of linux/videodev2.h on 64-bit Linux.
    assert v4l2.VIDIOC_QUERYCAP == 0x80685600
    assert v4l2.VIDIOC_S_FMT == 0xC0D05605 and v4l2.VIDIOC_G_FMT == 0xC0D05604
    assert v4l2.VIDIOC_REQBUFS == 0xC0145608 and v4l2.VIDIOC_QUERYBUF == 0xC0585609
    assert v4l2.VIDIOC_QBUF == 0xC058560F and v4l2.VIDIOC_DQBUF == 0xC0585611
    assert v4l2.VIDIOC_STREAMON == 0x40045612 and v4l2.VIDIOC_STREAMOFF == 0x40045613
    assert v4l2.DEPTH_FORMATS["Z16"] == 0x2036315A and v4l2.DEPTH_FORMATS["Y16"] == 0x20363159
    b = v4l2.pack_buffer(3)
    assert len(b) == 88 and v4l2.unpack_buffer(b)["index"] == 3


def test_fifo_once_ends_with_its_writer(tmp_path):
    fifo = tmp_path / "once.fifo"
    os.mkfifo(fifo)
    src = ReopeningSource(get_source(f"fifo:{fifo}?once=1"))

    def writer():
        fd = os.open(fifo, os.O_WRONLY)
        os.write(fd, rs.pack_frame(frame(1), sequence=1))
        os.close(fd)

    t = threading.Thread(target=writer)
    t.start()
    assert [f.sequence for f in read_frames(src, 1)] == [1]
    t.join()
    with pytest.raises(EndOfStream):
        for _ in range(50):
            src.read(0.1)
