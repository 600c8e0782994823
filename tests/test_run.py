"""`nbx-edge run`: a folder replay through the real CLI, SIGTERM saves the map, --load resumes,
bad configs are refused by name."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from nbx_edge import Edge
from nbx_edge.config import ConfigError
from nbx_edge.run import CameraConfig, RunConfig

CLI = "from nbx_edge.cli import app; app()"


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    from nbx_edge.dataset import write_redwood_folder
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    scene = make_scene(seed=2, kind="room")
    flight = make_flight(scene, seed=2, duration_s=3.0, camera_rate_hz=2.0)
    cam = DepthCamera(seed=2)
    path = tmp_path_factory.mktemp("folder")
    write_redwood_folder(path, list(simulate_frames(scene, flight, cam))[:4], cam.intrinsics)
    return path


def _config(tmp_path, models, rate_hz=0.0):
    from nbx_edge.nets import read_manifest

    precision = "int8" if "int8" in read_manifest(models)["graphs"] else "fp32"
    p = tmp_path / "cfg.yaml"
    p.write_text(f"edge: {{map_frame: enu, model_dir: '{models}', model_precision: {precision}}}\n"
                 f"camera: {{intrinsics: primesense}}\nrun: {{replay_rate_hz: {rate_hz}}}\n")
    return p


def test_sigterm_saves_and_load_resumes(tmp_path, sim_folder, random_models_dir):
    cfg = _config(tmp_path, random_models_dir, rate_hz=0.5)  # slow replay: still running when signalled
    saved = tmp_path / "map.nbx"
    proc = subprocess.Popen([sys.executable, "-c", CLI, "run", "--depth", str(sim_folder), "--config", str(cfg),
                             "--save", str(saved), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not any("first frame integrated" in ln for ln in lines):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out = proc.stdout.read()
    proc.wait(timeout=120)
    reader.join(timeout=10)
    err = "".join(lines)
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads(out)
    assert 1 <= summary["frames"] < 4 and summary["saved"] == str(saved)
    assert "SIGTERM" in err
    edge = Edge.load(saved, models=str(random_models_dir))
    assert edge.stats()["frames"] == summary["frames"]
    # Resume that map and add the rest of the folder.
    r = subprocess.run([sys.executable, "-c", CLI, "run", "--depth", str(sim_folder), "--config",
                        str(_config(tmp_path, random_models_dir)), "--load", str(saved), "--save", str(saved),
                        "--max-frames", "2", "--quiet"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["frames"] == 2
    assert Edge.load(saved, models=str(random_models_dir)).stats()["frames"] == summary["frames"] + 2


def test_bad_config_is_refused(tmp_path, sim_folder):
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: {intrinsics: d435, lens: fisheye}\n")
    r = subprocess.run([sys.executable, "-c", CLI, "run", "--depth", str(sim_folder), "--config", str(bad),
                        "--no-save"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "lens" in r.stderr
    with pytest.raises(ConfigError, match="unknown config section"):
        RunConfig.from_dict({"edge": {}, "camra": {}})
    with pytest.raises(ConfigError, match="mount"):
        CameraConfig(mount="sideways").get_T_body_cam()
    assert RunConfig.from_dict({"voxel_size_m": 1.0}).edge.voxel_size_m == 1.0  # a bare EdgeConfig file


def test_camera_mount_extrinsics():
    from nbx_edge.frames import R_BODY_CAM_FORWARD

    T = CameraConfig(mount="forward", mount_rpy_deg=[0, -30, 0], mount_translation_m=[0.1, 0, 0.05]).get_T_body_cam()
    z_cam_in_body = T[:3, :3] @ [0, 0, 1]  # optical axis
    np.testing.assert_allclose(z_cam_in_body, [np.cos(np.radians(30)), 0, np.sin(np.radians(30))], atol=1e-12)  # pitched down
    np.testing.assert_allclose(T[:3, 3], [0.1, 0, 0.05])
    np.testing.assert_allclose(CameraConfig().get_T_body_cam()[:3, :3], R_BODY_CAM_FORWARD)
    down = CameraConfig(mount="down").get_T_body_cam()
    np.testing.assert_allclose(down[:3, :3] @ [0, 0, 1], [0, 0, 1])  # looks along body z (down)
    np.testing.assert_allclose(down[:3, :3] @ [0, -1, 0], [1, 0, 0])  # image top towards the nose
