"""``nbx-edge demo``: the whole live path on a machine with no drone and no camera.

A procedural room (nbx_edge.sim) and a flight through it; a simulated autopilot process
speaking MAVLink 2 over loopback UDP (heartbeat, ODOMETRY or LOCAL_POSITION_NED +
ATTITUDE_QUATERNION on request, TIMESYNC; it also records the OBSTACLE_DISTANCE it receives);
a simulated depth device process rendering the flight into a FIFO. The real ``run`` path maps
them; then the map's ``is_free`` answers on sampled segments are checked against the scene's
exact geometry. Writes DIR/map.nbx, DIR/mesh.ply, DIR/topdown.png, DIR/summary.json.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nbx_edge.frames import R_ENU_NED, R_FLU_FRD, make_transform, rotation_to_quat

CAMERA_RATE_HZ = 5.0
SEGMENT_RADIUS_M = 0.1
N_SEGMENTS = 400
T_NED_ENU = make_transform(R_ENU_NED)  # R_ENU_NED is its own inverse
T_FLU_FRD = make_transform(R_FLU_FRD)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ned_trajectory(flight) -> dict:
    """Body poses of a sim flight (ENU world, FLU body) as the autopilot reports them (NED, FRD)."""
    T = T_NED_ENU[None] @ flight.T_world_body @ T_FLU_FRD[None]
    q = np.stack([rotation_to_quat(R) for R in T[:, :3, :3]])
    return {"t_s": flight.body_stamps_s - flight.body_stamps_s[0], "p_ned": T[:, :3, 3], "q": q}


def sample_segments(scene, T_world_cam: np.ndarray, intrinsics, rng, n: int) -> np.ndarray:
    """Segments [n,2,3] (world ENU) starting in the cameras' views (0.3..2.5 m ahead), 0.2..1 m long."""
    cams = T_world_cam[rng.integers(0, len(T_world_cam), n)]
    u = rng.uniform(0, intrinsics.width, n)
    v = rng.uniform(0, intrinsics.height, n)
    ray = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(n)], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    d = rng.uniform(0.3, 2.5, n)
    a = np.einsum("nij,nj->ni", cams[:, :3, :3], ray * d[:, None]) + cams[:, :3, 3]
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    b = a + dirs * rng.uniform(0.2, 1.0, n)[:, None]
    return np.stack([a, b], 1)


def ground_truth_free(scene, segments: np.ndarray, radius_m: float, step_m: float = 0.01) -> np.ndarray:
    """[n] bool: every point within radius_m of the segment is outside all solids (scene SDF)."""
    out = np.empty(len(segments), dtype=bool)
    for i, (a, b) in enumerate(segments):
        k = max(2, int(np.ceil(np.linalg.norm(b - a) / step_m)) + 1)
        pts = a + np.linspace(0, 1, k)[:, None] * (b - a)
        out[i] = scene.sdf(pts).min() > radius_m
    return out


def check_is_free(edge, scene, flight, intrinsics, rng) -> dict:
    seg_world = sample_segments(scene, flight.T_world_cam, intrinsics, rng, N_SEGMENTS)
    seg_map = seg_world @ R_ENU_NED.T  # world ENU -> map NED
    gt = ground_truth_free(scene, seg_world, SEGMENT_RADIUS_M)
    a = edge.is_free_batch(seg_map, SEGMENT_RADIUS_M)
    b = edge.is_free_batch(seg_map, SEGMENT_RADIUS_M, unknown_is_free=True)
    return {
        "segments": int(len(gt)), "radius_m": SEGMENT_RADIUS_M,
        "ground_truth_free": int(gt.sum()), "answered_free": int(a.sum()),
        "false_free": int((a & ~gt).sum()),  # said free, hits a solid: the unsafe error
        "false_blocked": int((~b & gt).sum()),  # said occupied, truly free
        "blocked_by_unknown": int((b & ~a).sum()),  # not free only because of unknown space
        "correct_free": int((a & gt).sum()), "correct_blocked": int((~b & ~gt).sum()),
    }


def pose_errors(poses_used, flight) -> dict:
    """Largest error of the camera poses the run path built (MAVLink pose, interpolated at the
    frame stamp, times the mount) against the simulator's true camera poses."""
    dt, dr = [0.0], [0.0]
    for seq, _, T in poses_used:
        T_true = T_NED_ENU @ flight.T_world_cam[seq]
        dt.append(float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])))
        c = (np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2
        dr.append(float(np.degrees(np.arccos(np.clip(c, -1, 1)))))
    return {"frames": len(poses_used), "max_translation_m": max(dt), "max_rotation_deg": max(dr)}


def topdown_png(path, edge, scene, flight, height_m: float) -> None:
    """Occupancy slice at height_m (world z) with the ground-truth solids and the flight path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nbx_edge.edge import FREE, OCCUPIED

    lo, hi = scene.bounds_m
    step = 0.04
    xs = np.arange(lo[0], hi[0], step) + step / 2
    ys = np.arange(lo[1], hi[1], step) + step / 2
    X, Y = np.meshgrid(xs, ys)
    P = np.stack([X.ravel(), Y.ravel(), np.full(X.size, height_m)], 1)
    _, state = edge.occupancy(P @ R_ENU_NED.T)
    img = np.full(X.size, 0.75)
    img[state == FREE] = 1.0
    img[state == OCCUPIED] = 0.0
    gt = scene.occupied(P).reshape(X.shape)
    fig, ax = plt.subplots(figsize=(7, 7 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-6) + 0.6), dpi=110)
    ax.imshow(img.reshape(X.shape), origin="lower", cmap="gray", vmin=0, vmax=1, extent=(lo[0], hi[0], lo[1], hi[1]))
    ax.contour(X, Y, gt.astype(float), levels=[0.5], colors="tab:red", linewidths=0.8)
    track = flight.T_world_body[:, :3, 3]
    ax.plot(track[:, 0], track[:, 1], color="tab:blue", lw=1.2, label="flight path")
    cams = flight.T_world_cam[:, :3, 3]
    ax.plot(cams[:, 0], cams[:, 1], ".", color="tab:orange", ms=3, label="depth frames")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"occupancy at {height_m:.2f} m: black occupied, white free, grey unknown; red: true solids")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


def _table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="nbx-edge demo", show_header=True)
    t.add_column("figure")
    t.add_column("value", justify="right")
    r, f = summary["run"], summary["is_free"]
    od = r.get("obstacle_distance", {})
    ap = summary["autopilot"]
    rows = [
        ("frames integrated / rendered", f"{summary['frames']} / {summary['frames_rendered']}"),
        ("frames dropped", json.dumps(r["frames_dropped"]) if r["frames_dropped"] else "0"),
        ("mapping rate", f"{r['frame_rate_hz']:.2f} frames/s"),
        ("integrate per frame (mean / p95)", f"{r['integrate_ms_mean']:.0f} / {r['integrate_ms_p95']:.0f} ms" if r["integrate_ms_mean"] else "-"),
        ("frame age when integrated (mean)", f"{r['frame_age_ms_mean'] / 1e3:.1f} s (queued in the FIFO)"
         if r["frame_age_ms_mean"] else "-"),
        ("voxels allocated / encoded", f"{r['voxels_allocated']} / {r['voxels_encoded']}"),
        ("pose messages", json.dumps(r["mavlink"]["pose_messages"])),
        ("TIMESYNC round trips (best rtt)", f"{r['mavlink']['timesync_round_trips']} ({r['mavlink']['timesync_rtt_ms'] or float('nan'):.2f} ms)"),
        ("OBSTACLE_DISTANCE received by autopilot", f"{ap['obstacle_distance']} ({ap['obstacle_distance_rate_hz']:.1f} Hz)"),
        ("OBSTACLE_DISTANCE compute (last)", f"{od.get('compute_ms_last', float('nan')):.1f} ms"),
        (f"is_free segments (r = {f['radius_m']} m)", f"{f['segments']} ({f['ground_truth_free']} truly free)"),
        ("answered free", str(f["answered_free"])),
        ("false_free (unsafe)", str(f["false_free"])),
        ("false_blocked", str(f["false_blocked"])),
        ("blocked by unknown", str(f["blocked_by_unknown"])),
        ("camera pose error vs truth (max)", f"{1e3 * summary['camera_pose_error']['max_translation_m']:.2f} mm, "
                                             f"{summary['camera_pose_error']['max_rotation_deg']:.3f} deg"),
        ("wall time", f"{summary['wall_s']:.1f} s"),
    ]
    for k, v in rows:
        t.add_row(k, v)
    Console().print(t)


def _precision(models: str | None) -> str:
    """INT8 when the model folder has it (the default), else fp32."""
    from nbx_edge.nets import default_model_dir, read_manifest

    graphs = read_manifest(Path(models) if models else default_model_dir()).get("graphs", {})
    return "int8" if "int8" in graphs else "fp32"


def run_demo(out: str = "out/demo", frames: int = 60, models: str | None = None, style: str = "px4",
             seed: int = 0, status: bool = True, time_limit_s: float = 90.0) -> dict:
    """Run the demo; returns the summary (also written to DIR/summary.json)."""
    if frames < 2:
        raise ValueError(f"--frames must be at least 2, got {frames}")
    if style not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot style must be px4 or ardupilot, got {style!r}")
    t_start = time.monotonic()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)

    from nbx_edge.config import EdgeConfig
    from nbx_edge.edge import Edge
    from nbx_edge.run import CameraConfig, LoopConfig, RunConfig, RunOptions, Runner
    from nbx_edge.mavlink.link import MavlinkConfig
    from nbx_edge.sim import DepthCamera, make_flight, make_scene

    scene = make_scene(seed, kind="room")
    flight = make_flight(scene, seed, duration_s=frames / CAMERA_RATE_HZ + 1.0, camera_rate_hz=CAMERA_RATE_HZ,
                         body_rate_hz=100.0, speed_mps=0.5)
    n = min(frames, len(flight.camera_stamps_s))
    cam_stamps = flight.camera_stamps_s[:n] - flight.body_stamps_s[0]
    intrinsics = DepthCamera(seed=seed).intrinsics
    # Camera mount in body FRD: T_frd_cam = T_FRD_FLU @ T_flu_cam.
    T_frd_cam = T_FLU_FRD @ flight.T_body_cam
    cfg = RunConfig(
        edge=EdgeConfig(map_frame="ned", model_dir=models, model_precision=_precision(models)),
        camera=CameraConfig(intrinsics=intrinsics.as_dict(), T_body_cam=T_frd_cam.tolist()),
        mavlink=MavlinkConfig(pose_history_s=600.0),
        run=LoopConfig(pose_wait_s=1.0),
    )
    edge = Edge(cfg.edge, models=models)  # load and warm the nets before the clocks start

    tmp = Path(tempfile.mkdtemp(prefix="nbx-demo-"))
    np.savez(tmp / "trajectory.npz", **ned_trajectory(flight))
    np.savez(tmp / "camera.npz", camera_stamps_s=cam_stamps, T_world_cam=flight.T_world_cam[:n])
    fifo = tmp / "depth.fifo"
    os.mkfifo(fifo, 0o600)
    port = free_udp_port()
    t0_file = tmp / "t0"
    env = dict(os.environ)
    procs = []
    record = tmp / "autopilot.json"
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "nbx_edge.mavlink.sim_autopilot", "--connect",
                                       f"udpout:127.0.0.1:{port}", "--trajectory", str(tmp / "trajectory.npz"),
                                       "--style", style, "--t0-file", str(t0_file), "--record", str(record),
                                       "--duration", str(time_limit_s + 30)], env=env))
        procs.append(subprocess.Popen([sys.executable, "-m", "nbx_edge.depth.sim_device", "--fifo", str(fifo),
                                       "--scene-seed", str(seed), "--camera-seed", str(seed), "--poses",
                                       str(tmp / "camera.npz"), "--t0-file", str(t0_file)], env=env))

        def start_flight(runner) -> None:
            """Flight time 0 once poses flow (the autopilot hovers and streams until then)."""
            end = time.monotonic() + 30.0
            while len(runner.link.buffer) < 5 and time.monotonic() < end:
                if any(p.poll() is not None for p in procs):
                    raise RuntimeError("a simulator process exited early")
                time.sleep(0.05)
            if len(runner.link.buffer) < 5:
                raise RuntimeError("the simulated autopilot sent no poses within 30 s")
            (tmp / "t0.tmp").write_text(repr(time.monotonic() + 0.5))
            os.replace(tmp / "t0.tmp", t0_file)

        opts = RunOptions(depth=f"fifo:{fifo}?once=1", mavlink=f"udpin:127.0.0.1:{port}", save=str(out_dir / "map.nbx"),
                          max_frames=n, duration_s=max(10.0, time_limit_s - (time.monotonic() - t_start)),
                          status=status, edge=edge, on_ready=start_flight)
        runner = Runner(cfg, opts)
        run_summary = runner.run()
        ap = json.loads(record.read_text()) if record.exists() else {}
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        if procs and procs[0].returncode in (0, -15):  # terminated cleanly: its final record is on disk
            ap = json.loads(record.read_text()) if record.exists() else {}
        shutil.rmtree(tmp, ignore_errors=True)
    span = (ap.get("obstacle_distance_last_s") or 0) - (ap.get("obstacle_distance_first_s") or 0)
    ap_summary = {
        "style": style,
        "heartbeat_seen": ap.get("heartbeat"),
        "all_mavlink2": ap.get("all_mavlink2"),
        "obstacle_distance": ap.get("obstacle_distance", 0),
        "obstacle_distance_rate_hz": (ap.get("obstacle_distance", 1) - 1) / span if span > 0 else 0.0,
        "message_interval_requests": len(ap.get("requests", [])),
        "timesync_answered": ap.get("timesync_answered", 0),
        "last_obstacle_distance": ap.get("last_obstacle_distance"),
    }
    pose_err = pose_errors(runner.poses_used, flight)
    rng = np.random.default_rng(seed)
    is_free = check_is_free(edge, scene, flight, intrinsics, rng)
    mesh_info = edge.export_mesh(out_dir / "mesh.ply")
    height = float(np.median(flight.T_world_cam[:n, 2, 3]))
    topdown_png(str(out_dir / "topdown.png"), edge, scene, flight, height)
    summary = {
        "frames": run_summary["frames"],
        "frames_rendered": n,
        "frame_rate_hz": run_summary["frame_rate_hz"],
        "obstacle_distance_rate_hz": ap_summary["obstacle_distance_rate_hz"],
        "pose_message_rate_hz": sum(run_summary["mavlink"]["pose_messages"].values()) / max(run_summary["wall_s"], 1e-9),
        "voxels_allocated": run_summary["voxels_allocated"],
        "voxels_encoded": run_summary["voxels_encoded"],
        "false_free": is_free["false_free"],
        "false_blocked": is_free["false_blocked"],
        "is_free": is_free,
        "camera_pose_error": pose_err,
        "run": run_summary,
        "autopilot": ap_summary,
        "mesh": mesh_info if isinstance(mesh_info, dict) else None,
        "scene": {"seed": seed, "kind": "room", "bounds_m": [list(map(float, b)) for b in scene.bounds_m]},
        "models": models or "bundled default",
        "outputs": {k: str(out_dir / k) for k in ("map.nbx", "mesh.ply", "topdown.png", "summary.json")},
        "wall_s": time.monotonic() - t_start,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    _table(summary)
    return summary
