"""Optional rerun view: a folder replay logged to a .rrd file (skips without rerun-sdk)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rerun")


def test_run_logs_to_rrd(tmp_path, random_models_dir):
    from nbx_edge.config import EdgeConfig
    from nbx_edge.dataset import write_redwood_folder
    from nbx_edge.nets import read_manifest
    from nbx_edge.run import CameraConfig, RunConfig, RunOptions, run
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    scene = make_scene(seed=3, kind="room")
    flight = make_flight(scene, seed=3, duration_s=2.0, camera_rate_hz=2.0)
    cam = DepthCamera(seed=3)
    write_redwood_folder(tmp_path / "f", list(simulate_frames(scene, flight, cam))[:2], cam.intrinsics)
    precision = "int8" if "int8" in read_manifest(random_models_dir)["graphs"] else "fp32"
    cfg = RunConfig(edge=EdgeConfig(map_frame="enu", model_dir=str(random_models_dir), model_precision=precision),
                    camera=CameraConfig(intrinsics=cam.intrinsics.as_dict()))
    rrd = tmp_path / "view.rrd"
    summary, edge = run(cfg, RunOptions(depth=str(tmp_path / "f"), rerun=f"save:{rrd}", status=False))
    assert summary["frames"] == 2
    assert rrd.stat().st_size > 10_000  # two depth images at least
    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    r = subprocess.run([exe, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=60)
    if r.returncode == 0:  # the CLI ships with rerun-sdk; check what was logged
        assert "/world/camera/depth" in r.stdout and "/world/occupied" in r.stdout and "/world/path" in r.stdout
    with pytest.raises(ValueError, match="save:PATH"):
        from nbx_edge.viz import RerunLogger

        RerunLogger("nowhere")
    assert edge.stats()["frames"] == 2
