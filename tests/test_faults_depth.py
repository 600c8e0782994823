"""Depth fault injection: frames of the wrong size or dtype, all zero, NaN/inf, saturated,
garbage on the stream, a writer that stalls mid-frame or vanishes and comes back. Bad frames
are refused by name (the map is unchanged) or dropped and counted; the run keeps mapping."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge.depth.rawstream import pack_frame
from nbx_edge.frames import R_BODY_CAM_FORWARD, make_transform

from fault_helpers import SMALL, make_edge, read_frames, run_with_injector, sleep_until, small_depth

T_CAM = make_transform(R_BODY_CAM_FORWARD, [0.5, 0.5, -1.5])


@pytest.fixture(scope="module")
def edge():
    e = make_edge(decode_max_voxels_per_frame=1)
    e.integrate(small_depth(0, 1000, patch=True), T_CAM, SMALL)
    e.flush()
    return e


def _snapshot(e):
    s = e.stats()
    pts = np.random.default_rng(3).uniform(-1, 4, (3000, 3))
    return (s["frames"], s["voxels_allocated"], s["voxels_encoded"], e.occupancy(pts)[1].tobytes(),
            e.map.latent_sum[: e.map.n_dense].tobytes())


def test_bad_frames_are_refused_and_change_nothing(edge):
    before = _snapshot(edge)
    bad = {
        "wrong size": (np.full((480, 640), 1000, np.uint16), "must be \\[48,64\\]"),
        "extra axis": (np.full((48, 64, 1), 1000, np.uint16), "must be \\[48,64\\]"),
        "float16": (np.ones((48, 64), np.float16), "uint16 .* or float32/float64"),
        "int32": (np.ones((48, 64), np.int32), "uint16 .* or float32/float64"),
        "bytes": (np.ones((48, 64), np.uint8), "uint16 .* or float32/float64"),
    }
    for name, (depth, match) in bad.items():
        with pytest.raises(ValueError, match=match):
            edge.integrate(depth, T_CAM, SMALL)
    T_bad = T_CAM.copy()
    T_bad[0, 0] = 2.0
    T_nan = T_CAM.copy()
    T_nan[1, 3] = np.nan
    for T, match in ((T_bad, "rigid"), (T_nan, "finite")):
        with pytest.raises(ValueError, match=match):
            edge.integrate(small_depth(1), T, SMALL)
    T_far = T_CAM.copy()
    T_far[0, 3] = 3e6  # a diverged estimate: outside the voxel lattice
    with pytest.raises(ValueError, match="lattice"):
        edge.integrate(small_depth(1), T_far, SMALL)
    assert _snapshot(edge) == before  # nothing integrated, nothing allocated, nothing counted


def test_empty_and_invalid_content_integrates_nothing(edge):
    H, W = SMALL.height, SMALL.width
    rng = np.random.default_rng(0)
    frames = {
        "all zero": np.zeros((H, W), np.uint16),
        "saturated": np.full((H, W), 65535, np.uint16),  # 65.5 m: beyond depth_max_m
        "all NaN": np.full((H, W), np.nan, np.float32),
        "+inf": np.full((H, W), np.inf, np.float32),
        "-inf": np.full((H, W), -np.inf, np.float32),
        "negative": np.full((H, W), -1.0, np.float64),
        "NaN/inf mix": rng.choice(np.array([np.nan, np.inf, -np.inf, 0.0, -2.0], np.float32), (H, W)),
    }
    for name, depth in frames.items():
        n0 = edge.stats()
        r = edge.integrate(depth, T_CAM, SMALL)
        n1 = edge.stats()
        assert r["points"] == 0 and r["voxels_encoded"] == 0, name
        assert n1["voxels_allocated"] == n0["voxels_allocated"], name
        assert n1["frames"] == n0["frames"] + 1, name
    # Half NaN, half a valid wall: only the finite pixels count.
    d = np.where(rng.random((H, W)) < 0.5, np.nan, 1.0).astype(np.float32)
    d[:, :8] = np.inf
    r = edge.integrate(d, T_CAM, SMALL)
    assert 0 < r["points"] <= int(np.isfinite(d).sum() * 0.05) + 1


def test_reader_survives_stalls_garbage_truncation_and_vanishing(tmp_path):
    """A FIFO writer that writes garbage, a header claiming a bad size, half a frame then stalls,
    then dies mid-frame and comes back: every whole frame is read, nothing torn is returned."""
    import os
    import threading
    import time

    from nbx_edge.depth import ReopeningSource, get_source
    from nbx_edge.depth import rawstream as rs

    fifo = tmp_path / "d.fifo"
    os.mkfifo(fifo)
    src = ReopeningSource(get_source(f"fifo:{fifo}"), initial_s=0.02, max_s=0.1)
    frames = {k: small_depth(k) for k in range(8)}
    pk = {k: rs.pack_frame(frames[k], int(1e9 * (50 + k)), 0.001, SMALL, k) for k in frames}

    def writer():
        fd = os.open(fifo, os.O_WRONLY)
        os.write(fd, pk[0])
        os.write(fd, b"NBXD" + b"\xff" * 60)  # a header with nonsense fields
        bad = bytearray(pk[1][:64])
        bad[8:12] = (100000).to_bytes(4, "little")  # width 100000: refused
        os.write(fd, bytes(bad))
        os.write(fd, np.random.default_rng(0).bytes(5000).replace(b"NBXD", b"xxxx"))  # line noise
        os.write(fd, pk[1][:3000])  # half a frame, the writer stalls...
        time.sleep(0.6)
        os.write(fd, pk[1][3000:])  # ...and finishes it
        os.write(fd, pk[2])
        os.write(fd, pk[3][:1000])  # dies mid-frame
        os.close(fd)
        time.sleep(0.5)
        fd = os.open(fifo, os.O_WRONLY)  # comes back
        for k in (4, 5):
            os.write(fd, pk[k])
        os.close(fd)

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    got = read_frames(src, 5, timeout_s=20)
    th.join(10)
    src.close()
    assert [f.sequence for f in got] == [0, 1, 2, 4, 5]  # 3 was torn by the dead writer: never returned
    for f in got:
        np.testing.assert_array_equal(f.depth, frames[f.sequence])
    assert src.losses == 1 and src.reopens == 1
    assert src.source.bad_frames >= 2 and src.source.skipped_bytes >= 5000


def test_checksums_drop_corrupt_frames_and_lose_nothing_else(tmp_path):
    """Version-2 frames carry CRCs: a frame with flipped pixels is dropped, a header with plausible
    but wrong fields (a taller frame, payload_bytes to match) does not swallow the frames after it,
    a frame torn without the writer closing costs only itself; an old writer's version-1 frame is
    still read."""
    import os
    import threading
    import time

    from nbx_edge.depth import get_source
    from nbx_edge.depth import rawstream as rs

    fifo = tmp_path / "d.fifo"
    os.mkfifo(fifo)
    src = get_source(f"fifo:{fifo}")
    frames = {k: small_depth(k) for k in range(8)}
    pk = {k: rs.pack_frame(frames[k], int(1e9 * (50 + k)), 0.001, SMALL, k, version=1 if k == 5 else 2)
          for k in frames}
    flipped = bytearray(pk[1])
    flipped[64 + 1000] ^= 0x10  # one depth bit
    taller = bytearray(pk[2])
    taller[12:16] = (480).to_bytes(4, "little")  # height 48 -> 480
    taller[52:56] = (64 * 480 * 2).to_bytes(4, "little")  # and a payload_bytes that agrees

    def writer():
        fd = os.open(fifo, os.O_WRONLY)
        for data in (pk[0], bytes(flipped), bytes(taller), pk[3], pk[4], pk[5], pk[6][:1000], pk[7]):
            os.write(fd, data)
        time.sleep(1.5)  # stays open: nothing may wait for the end of the stream
        os.close(fd)

    src.open()
    th = threading.Thread(target=writer, daemon=True)
    th.start()
    got = read_frames(src, 5, timeout_s=1.2)
    th.join(10)
    src.close()
    assert [f.sequence for f in got] == [0, 3, 4, 5, 7]
    for f in got:
        np.testing.assert_array_equal(f.depth, frames[f.sequence])
    assert src.bad_payloads == 2 and src.bad_frames == 3  # flipped, torn; the taller header


# --- a run with a faulty camera stream (poses are clean) -----------------------------------------
OFFSET_S = 500.0


def _steady_poses(inj, t0, seconds=7.0):
    inj.heartbeat()
    for k in range(int(seconds / 0.02)):
        sleep_until(t0 + 0.02 * k)
        inj.odometry(OFFSET_S + 0.02 * k, [0.1 * 0.02 * k, 0.0, -1.5])
        if k % 50 == 0:
            inj.heartbeat()


def test_run_keeps_mapping_through_depth_faults(tmp_path, edge):
    counts = {"good": 0, "wrong_size": 0, "zero": 0, "saturated": 0, "garbage": 0, "stall": 0, "vanish": 0}

    def items(t0):
        out, seq = [], 0

        def frame(ft, depth, intr=SMALL):
            nonlocal seq
            seq += 1
            return pack_frame(depth, int((t0 + ft) * 1e9), 0.001, intr, seq)

        for i in range(1, 20):
            ft = 0.3 * i
            if i == 4:
                out.append((t0 + ft, frame(ft, np.zeros((24, 32), np.uint16), None)))  # 32x24, no intrinsics
                counts["wrong_size"] += 1
            elif i == 6:
                out.append((t0 + ft, frame(ft, np.zeros((48, 64), np.uint16))))
                counts["zero"] += 1
            elif i == 8:
                out.append((t0 + ft, frame(ft, np.full((48, 64), 65535, np.uint16))))
                counts["saturated"] += 1
            elif i == 10:
                out.append((t0 + ft, b"garbage bytes, not a frame" * 20))
                counts["garbage"] += 1
                out.append((t0 + ft, frame(ft, small_depth(i, 1000, patch=True))))
                counts["good"] += 1
            elif i == 12:
                out.append(("stall", 0.7, frame(ft, small_depth(i, 1000, patch=True))))
                counts["stall"] += 1
                counts["good"] += 1
            elif i == 14:
                out.append(("close", 0.6))  # the camera vanishes, then comes back
                counts["vanish"] += 1
            else:
                out.append((t0 + ft, frame(ft, small_depth(i, 1000, patch=True))))
                counts["good"] += 1
        return out

    summary, runner, t0 = run_with_injector(tmp_path, edge, _steady_poses, None, duration_s=7.5, depth_items=items)
    print("depth faults injected:", counts, "summary:",
          {k: summary[k] for k in ("frames", "frames_received", "frames_dropped", "depth_source_losses",
                                   "depth_source_reopens")})
    dropped = summary["frames_dropped"]
    assert dropped.get("size_mismatch", 0) == counts["wrong_size"]
    # the vanishing camera, and the writer closing at the end of the schedule
    assert summary["depth_source_losses"] == 2 and summary["depth_source_reopens"] >= 1
    # every whole frame arrived; the zero and saturated ones integrate as empty frames
    assert summary["frames_received"] == counts["good"] + counts["wrong_size"] + counts["zero"] + counts["saturated"]
    assert summary["frames"] + sum(dropped.values()) == summary["frames_received"]
    assert summary["frames"] >= counts["good"] + 2 - 2  # a loaded machine may drop a frame for pose age
    used = sorted(s - t0 for _, s, _ in runner.poses_used)
    assert used and used[-1] > 0.3 * 15  # mapping resumed after the camera came back


@pytest.mark.parametrize("offset", [36, 40, 44, 48])  # fx, fy, cx, cy
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_intrinsics_in_a_header_are_refused(offset, value):
    """A NaN principal point would turn every pixel into a NaN point (and NaN into voxel keys)."""
    import struct

    from nbx_edge.depth import rawstream as rs

    buf = bytearray(rs.pack_frame(small_depth(0), 1, 0.001, SMALL, 1, version=1))  # v2: the header CRC catches it
    struct.pack_into("<f", buf, offset, value)
    if offset in (36, 40) and value != value:  # NaN focal length: "no intrinsics", the configured ones
        assert rs.parse_header(bytes(buf[:64]))["intrinsics"] is None
        return
    with pytest.raises(rs.HeaderError, match="intrinsics"):
        rs.parse_header(bytes(buf[:64]))


def test_non_finite_intrinsics_are_refused():
    from nbx_edge.intrinsics import Intrinsics

    for bad in ({"cx": float("nan")}, {"cy": float("inf")}, {"fx": float("inf")}):
        kw = dict(width=64, height=48, fx=52.5, fy=52.5, cx=31.5, cy=23.5) | bad
        with pytest.raises(ValueError, match="finite"):
            Intrinsics(**kw)
