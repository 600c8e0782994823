"""Record a simulated flight as a Redwood-style folder (depth PNGs, poses, stamps, GT mesh,
intrinsics, body poses): what `nbx-edge simulate` writes."""

from __future__ import annotations

from pathlib import Path

from nbx_edge.intrinsics import PRESETS


def record_flight(
    out,
    kind: str = "apartment",
    seed: int = 0,
    duration_s: float = 20.0,
    speed_mps: float = 1.0,
    camera_rate_hz: float = 30.0,
    body_rate_hz: float = 100.0,
    camera: str = "primesense",
    progress: bool = True,
) -> dict:
    """Simulate scene `kind`/`seed`, fly it and write everything to folder out; returns a
    summary dict (paths, frame count)."""
    from nbx_edge.dataset import write_redwood_folder
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    if camera not in PRESETS:
        raise ValueError(f"camera must be one of {sorted(PRESETS)}, got {camera!r}")
    out = Path(out)
    scene = make_scene(seed, kind)
    flight = make_flight(scene, seed, duration_s=duration_s, speed_mps=speed_mps, camera_rate_hz=camera_rate_hz, body_rate_hz=body_rate_hz)
    cam = DepthCamera(PRESETS[camera], seed=seed)
    n = write_redwood_folder(
        out,
        simulate_frames(scene, flight, cam),
        cam.intrinsics,
        mesh=scene.mesh(),
        body_poses=(flight.body_stamps_s, flight.T_world_body),
        progress=progress,
    )
    return {"out": str(out), "frames": n, "scene": {"kind": kind, "seed": seed, "primitives": len(scene)}, "duration_s": duration_s, "camera": camera, "gt_mesh": str(out / "gt_mesh.ply")}
