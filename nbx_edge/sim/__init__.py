"""Simulated indoor worlds with exact ground truth: scenes, a depth camera, MAV flights.

World frame ENU (z up, metres, floor at z = 0); camera poses T_world_cam are optical
(x right, y down, z forward) to world; body poses are FLU to world.

    from nbx_edge.sim import make_scene, DepthCamera, make_flight, simulate_frames
    scene = make_scene(seed=0, kind="apartment")
    flight = make_flight(scene, seed=0, duration_s=20.0)
    for frame in simulate_frames(scene, flight, DepthCamera(seed=0)):
        ...  # nbx_edge.dataset.Frame: frame_id, depth_mm uint16 [H,W], T_world_cam, stamp_s
"""

from __future__ import annotations

from nbx_edge.sim.camera import DepthCamera
from nbx_edge.sim.scene import Door, Scene, ThinStructure, make_scene
from nbx_edge.sim.trajectory import Flight, make_flight


def simulate_frames(scene: Scene, flight: Flight, camera: DepthCamera, rng=None):
    """Iterator of nbx_edge.dataset.Frame: one rendered depth frame per camera pose of the flight.

    rng: numpy Generator for the sensor noise (default: the camera's own seeded stream)."""
    from nbx_edge.dataset import Frame

    for i, (t, T) in enumerate(zip(flight.camera_stamps_s, flight.T_world_cam)):
        yield Frame(frame_id=i, depth_mm=camera.render(scene, T, rng=rng), T_world_cam=T.copy(), stamp_s=float(t))


__all__ = ["DepthCamera", "Door", "Flight", "Scene", "ThinStructure", "make_flight", "make_scene", "simulate_frames"]
