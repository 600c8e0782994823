"""Redwood-style folders: writer/reader round trip (simulated flight), the real Redwood frames,
and clear errors on bad files."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from nbx_edge.dataset import Frame, RedwoodFolder, write_redwood_folder
from nbx_edge.intrinsics import PRIMESENSE, REALSENSE_D435
from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames


@pytest.fixture(scope="module")
def sim():
    scene = make_scene(2, "room")
    flight = make_flight(scene, seed=2, duration_s=1.0)
    return scene, flight


def test_round_trip(tmp_path, sim):
    scene, flight = sim
    frames = list(itertools.islice(simulate_frames(scene, flight, DepthCamera(REALSENSE_D435, seed=1)), 6))
    assert [f.frame_id for f in frames] == list(range(6))
    n = write_redwood_folder(tmp_path, frames, REALSENSE_D435, mesh=scene.mesh(), body_poses=(flight.body_stamps_s, flight.T_world_body))
    assert n == 6
    assert sorted(p.name for p in tmp_path.iterdir())[:3] == ["body_poses.txt", "frame-000000.depth.png", "frame-000000.pose.txt"]
    r = RedwoodFolder(tmp_path)
    assert len(r) == 6 and r.intrinsics == REALSENSE_D435
    for a, b in zip(frames, r):
        assert b.frame_id == a.frame_id
        assert b.depth_mm.dtype == np.uint16
        np.testing.assert_array_equal(b.depth_mm, a.depth_mm)
        np.testing.assert_array_equal(b.T_world_cam, a.T_world_cam)
        assert b.stamp_s == pytest.approx(a.stamp_s, abs=1e-9)
    V, F = r.gt_mesh()
    np.testing.assert_array_equal(V, scene.mesh()[0])
    np.testing.assert_array_equal(F, scene.mesh()[1])
    t, T = r.body_poses()
    np.testing.assert_allclose(t, flight.body_stamps_s, atol=1e-9)
    np.testing.assert_allclose(T, flight.T_world_body, atol=1e-8)
    assert r[-1].frame_id == 5


def test_real_redwood_frames(redwood_dir):
    r = RedwoodFolder(redwood_dir)
    assert len(r) > 100 and r.intrinsics == PRIMESENSE
    assert r.frame_ids[:3] == [0, 30, 60]  # ids are not contiguous
    for i in (0, 1):
        f = r[i]
        assert f.depth_mm.dtype == np.uint16 and f.depth_mm.shape == (480, 640)
        assert 0.3 < (f.depth_mm > 0).mean() <= 1.0 and f.depth_mm.max() < 10_000
        R = f.T_world_cam[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-4)
        assert f.stamp_s is None
    assert r.gt_mesh_path is None and r.body_poses() is None


def _one_frame_folder(tmp_path):
    d = np.full((480, 640), 1500, dtype=np.uint16)
    write_redwood_folder(tmp_path, [Frame(0, d, np.eye(4), 0.0), Frame(1, d, np.eye(4), 0.1)])
    return tmp_path


def test_bad_files_are_named(tmp_path):
    folder = _one_frame_folder(tmp_path)
    (folder / "frame-000001.depth.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="frame-000001.depth.png"):
        RedwoodFolder(folder)[1]
    import imageio.v3 as iio

    iio.imwrite(folder / "frame-000001.depth.png", np.zeros((480, 640), dtype=np.uint8))
    with pytest.raises(ValueError, match="frame-000001.depth.png.*16-bit"):
        RedwoodFolder(folder)[1]
    iio.imwrite(folder / "frame-000001.depth.png", np.zeros((240, 320), dtype=np.uint16))
    with pytest.raises(ValueError, match="frame-000001.depth.png.*320x240"):
        RedwoodFolder(folder)[1]
    np.savetxt(folder / "frame-000000.pose.txt", np.eye(4)[:3])
    with pytest.raises(ValueError, match="frame-000000.pose.txt.*4x4"):
        RedwoodFolder(folder)[0]
    np.savetxt(folder / "frame-000000.pose.txt", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="frame-000000.pose.txt.*rigid"):
        RedwoodFolder(folder)[0]
    (folder / "frame-000000.pose.txt").unlink()
    with pytest.raises(ValueError, match="frame-000000.pose.txt: missing"):
        RedwoodFolder(folder)
    with pytest.raises(FileNotFoundError):
        RedwoodFolder(folder / "nope")
    with pytest.raises(ValueError, match="6-digit"):
        write_redwood_folder(tmp_path / "big", [Frame(1_000_000, np.zeros((480, 640), np.uint16), np.eye(4))])


def test_bad_intrinsics_and_stamps(tmp_path):
    folder = _one_frame_folder(tmp_path)
    assert RedwoodFolder(folder)[1].stamp_s == pytest.approx(0.1)
    (folder / "intrinsics.json").write_text(json.dumps({"width": 640}))
    with pytest.raises(ValueError, match="intrinsics.json"):
        RedwoodFolder(folder)
    (folder / "intrinsics.json").unlink()
    (folder / "stamps.txt").write_text("0 0.0 7\n")
    with pytest.raises(ValueError, match="stamps.txt"):
        RedwoodFolder(folder)


def test_record_flight_writes_a_readable_folder(tmp_path):
    from nbx_edge.sim.record import record_flight

    summary = record_flight(tmp_path / "rec", kind="room", seed=0, duration_s=0.25, camera_rate_hz=10.0, progress=False)
    r = RedwoodFolder(tmp_path / "rec")
    assert summary["frames"] == len(r) == 3
    assert r.gt_mesh_path is not None and r.body_poses()[1].shape[1:] == (4, 4)
    assert [f.stamp_s for f in r] == pytest.approx([0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="camera"):
        record_flight(tmp_path / "x", camera="kinect2", progress=False)
