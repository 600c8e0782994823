"""MAV flights through a scene: smooth, collision-free, yawing, at realistic speeds.

Frames: world ENU (z up); body FLU (x forward, y left, z up); camera optical (x right, y down,
z forward). T_world_cam = T_world_body @ T_body_cam with a forward-looking camera pitched down
by camera_pitch_deg. Camera poses come at camera_rate_hz, body poses (what an autopilot would
stream) at body_rate_hz, both sampled from the same continuous trajectory.

How: a roadmap of free points and door passages (edges checked against the scene SDF with a
margin); shortest routes between random goals, mostly in other rooms, shortcut and
Gaussian-smoothed, re-checked for clearance, timed with a speed profile limited by
lateral and longitudinal acceleration (starts and ends in hover), heading towards the path a
little ahead plus a slow yaw sweep, rate-limited; roll and pitch follow the acceleration (thrust along
body z), as a multirotor's do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nbx_edge.frames import make_transform, quat_slerp, quat_to_rotation, rotation_to_quat

# Optical axes in body FLU: x_opt = -y_body (right), y_opt = -z_body (down), z_opt = x_body.
R_FLU_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
GRAVITY_MPS2 = 9.81


def body_cam_transform(camera_pitch_deg: float = 10.0, camera_offset_m=(0.08, 0.0, 0.03)) -> np.ndarray:
    """T_body_cam [4,4] (optical -> FLU) of a forward camera pitched down by camera_pitch_deg."""
    th = math.radians(camera_pitch_deg)
    c, s = math.cos(th), math.sin(th)
    R_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about body y: nose down
    return make_transform(R_pitch @ R_FLU_OPTICAL, camera_offset_m)


@dataclass
class Flight:
    """A timestamped flight: camera poses [N] and body poses [M] of one trajectory (seconds)."""

    camera_stamps_s: np.ndarray  # [N]
    T_world_cam: np.ndarray  # [N,4,4] optical -> world
    body_stamps_s: np.ndarray  # [M]
    T_world_body: np.ndarray  # [M,4,4] FLU -> world
    T_body_cam: np.ndarray  # [4,4] optical -> FLU

    @property
    def duration_s(self) -> float:
        return float(self.body_stamps_s[-1] - self.body_stamps_s[0])

    def pose_at(self, t_s: float) -> np.ndarray:
        """T_world_body [4,4] at time t_s, interpolated between body samples (linear
        translation, slerp rotation); ValueError outside the body stamps."""
        ts = self.body_stamps_s
        if not ts[0] <= t_s <= ts[-1]:
            raise ValueError(f"t_s={t_s} outside the flight's body stamps [{ts[0]}, {ts[-1]}]")
        i = int(np.clip(np.searchsorted(ts, t_s) - 1, 0, len(ts) - 2))
        a = (t_s - ts[i]) / (ts[i + 1] - ts[i])
        T0, T1 = self.T_world_body[i], self.T_world_body[i + 1]
        q = quat_slerp(rotation_to_quat(T0[:3, :3]), rotation_to_quat(T1[:3, :3]), a)
        return make_transform(quat_to_rotation(q), (1 - a) * T0[:3, 3] + a * T1[:3, 3])

    def camera_pose_at(self, t_s: float) -> np.ndarray:
        """T_world_cam [4,4] at time t_s (pose_at @ T_body_cam)."""
        return self.pose_at(t_s) @ self.T_body_cam


def _gauss_smooth(x: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian filter along axis 0 with edge padding; x [N, D]."""
    if sigma_samples <= 0:
        return x.copy()
    r = int(math.ceil(3 * sigma_samples))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_samples) ** 2)
    k /= k.sum()
    xp = np.pad(x, ((r, r), (0, 0)), mode="edge")
    return np.stack([np.convolve(xp[:, d], k, mode="valid") for d in range(x.shape[1])], axis=1)


def _resample_polyline(p: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(q, s, p[:, d]) for d in range(3)], axis=1)


def _segments_free(scene, a: np.ndarray, b: np.ndarray, clearance_m: float, step_m: float = 0.05) -> np.ndarray:
    """[E] bool: every point of segment a[e] -> b[e] is at least clearance_m from any solid."""
    L = np.linalg.norm(b - a, axis=1)
    n = np.maximum(2, np.ceil(L / step_m).astype(int) + 1)
    m = int(n.max())
    s = np.linspace(0.0, 1.0, m)
    pts = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
    d = scene.sdf(pts.reshape(-1, 3)).reshape(len(a), m)
    return np.all(d >= clearance_m, axis=1) & np.all(scene.in_rooms(pts.reshape(-1, 3)).reshape(len(a), m), axis=1)


def _door_nodes(scene, rng, clearance_m: float, z_range_m) -> np.ndarray:
    """Roadmap nodes [K,3] through each passable door: its middle and 0.6 m out on both sides."""
    out = []
    for d in scene.doors:
        z_hi = min(z_range_m[1], d.height_m - clearance_m - 0.05)
        if z_hi <= z_range_m[0] or d.width_m / 2 <= clearance_m:
            continue
        z = rng.uniform(z_range_m[0], z_hi)
        pts = np.array([d.center + k * 0.6 * d.normal for k in (-1.0, 0.0, 1.0)])
        pts[:, 2] = z
        if scene.in_rooms(pts).all() and scene.sdf(pts).min() >= clearance_m:
            out.append(pts)
    return np.concatenate(out) if out else np.zeros((0, 3))


def _roadmap(scene, rng, n_nodes: int, clearance_m: float, z_range_m, max_edge_m: float):
    """Free nodes [K,3] (random ones, then door nodes) and neighbour lists of free edges."""
    nodes = np.concatenate([scene.sample_free_points(n_nodes, rng, clearance_m, z_range_m), _door_nodes(scene, rng, clearance_m, z_range_m)])
    i, j = np.triu_indices(len(nodes), k=1)
    d = np.linalg.norm(nodes[i] - nodes[j], axis=1)
    keep = (d <= max_edge_m) & (d > 0.1)
    i, j = i[keep], j[keep]
    free = np.zeros(len(i), dtype=bool)
    for k in range(0, len(i), 2000):
        free[k : k + 2000] = _segments_free(scene, nodes[i[k : k + 2000]], nodes[j[k : k + 2000]], clearance_m)
    nbrs = [[] for _ in range(len(nodes))]
    for a, b in zip(i[free], j[free]):
        nbrs[a].append(b)
        nbrs[b].append(a)
    return nodes, nbrs


def _shortest_path(nodes, nbrs, start: int, goal: int):
    """Dijkstra over the roadmap: node indices start .. goal, or None when unreachable."""
    import heapq

    dist = {start: 0.0}
    prev = {}
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == goal:
            path = [u]
            while u in prev:
                u = prev[u]
                path.append(u)
            return path[::-1]
        if d > dist[u]:
            continue
        for v in nbrs[u]:
            nd = d + float(np.linalg.norm(nodes[v] - nodes[u]))
            if nd < dist.get(v, np.inf):
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    return None


def _shortcut(scene, pts: np.ndarray, clearance_m: float, max_len_m: float = 4.0) -> np.ndarray:
    """Greedy shortcutting of a free polyline [K,3]: from each kept point jump to the farthest
    later point reachable by a free straight segment (at most max_len_m long)."""
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        cand = np.arange(i + 1, len(pts))
        cand = cand[np.linalg.norm(pts[cand] - pts[i], axis=1) <= max_len_m]
        ok = _segments_free(scene, np.repeat(pts[i][None], len(cand), 0), pts[cand], clearance_m) if len(cand) else []
        j = int(cand[np.flatnonzero(ok)[-1]]) if np.any(ok) else i + 1
        out.append(pts[j])
        i = j
    return np.array(out)


def _tour(scene, nodes, nbrs, rng, length_m: float, clearance_m: float) -> np.ndarray:
    """Waypoints [K,3]: shortest roadmap routes between random goals, most of them in another
    room than the current one, shortcut where a straight segment is free."""
    room_of = np.full(len(nodes), -1)
    for r, (lo, hi) in enumerate(scene.rooms):
        room_of[np.all((nodes[:, :2] > lo) & (nodes[:, :2] < hi), axis=1)] = r
    degree = np.array([len(n) for n in nbrs])
    # the largest connected component
    comp = np.full(len(nodes), -1)
    for s0 in range(len(nodes)):
        if comp[s0] >= 0:
            continue
        stack, comp[s0] = [s0], s0
        while stack:
            u = stack.pop()
            for v in nbrs[u]:
                if comp[v] < 0:
                    comp[v] = s0
                    stack.append(v)
    big = np.bincount(comp).argmax()
    usable = np.flatnonzero((comp == big) & (degree > 0) & (room_of >= 0))
    if len(usable) < 2:
        raise RuntimeError("roadmap too small to fly")
    # goals away from walls, so that the vehicle does not stop (and turn) facing one
    roomy = usable[scene.sdf(nodes[usable]) >= clearance_m + 0.4]
    if len(roomy) >= 2:
        usable = roomy
    cur = int(rng.choice(usable))
    way, total = [nodes[cur]], 0.0
    heading = None
    for _ in range(200):
        if total >= length_m:
            break
        other = usable[room_of[usable] != room_of[cur]]
        same = usable[(room_of[usable] == room_of[cur]) & (np.linalg.norm(nodes[usable] - nodes[cur], axis=1) > 1.5)]
        pool = other if len(other) and (rng.random() < 0.6 or not len(same)) else same
        if not len(pool):
            pool = usable[usable != cur]
        w = np.ones(len(pool))
        if heading is not None:  # prefer goals ahead: fewer reversals
            to_goal = nodes[pool, :2] - nodes[cur, :2]
            w = np.exp(2.0 * (to_goal @ heading) / np.maximum(np.linalg.norm(to_goal, axis=1), 1e-9))
        goal = int(rng.choice(pool, p=w / w.sum()))
        route = _shortest_path(nodes, nbrs, cur, goal)
        if route is None:
            continue
        pts = _shortcut(scene, nodes[route], clearance_m)
        total += float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        last = pts[-1, :2] - pts[-2, :2] if len(pts) > 1 else None
        if last is not None and np.linalg.norm(last) > 0:
            heading = last / np.linalg.norm(last)
        way.extend(pts[1:])
        cur = goal
    return np.array(way)


def _speed_profile(curve: np.ndarray, step_m: float, speed_mps: float, lat_acc_mps2: float, lon_acc_mps2: float) -> np.ndarray:
    """Speed [K] along a curve sampled every step_m (arc length): limited by the curvature
    (turning angle per length) and the longitudinal acceleration, zero at both ends and at
    reversals (turns sharper than 100 deg over two samples)."""
    t = np.diff(curve, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    cos = np.clip(np.einsum("ij,ij->i", t[:-1], t[1:]), -1.0, 1.0)
    angle = np.concatenate([[0.0], np.arccos(cos), [0.0]])  # turning at each interior sample
    kappa = angle / step_m
    v = np.minimum(speed_mps, np.sqrt(lat_acc_mps2 / np.maximum(kappa, 1e-9)))
    v[angle > np.radians(100.0)] = 0.0
    v[0] = v[-1] = 0.0
    for k in range(1, len(v)):  # forward pass: v^2 <= v_prev^2 + 2 a ds
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2 * lon_acc_mps2 * step_m))
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * lon_acc_mps2 * step_m))
    return v


def _timing(curve, step_m, speed_mps, lat_acc_mps2, lon_acc_mps2) -> np.ndarray:
    """Time [K] at each curve sample under the speed profile (ds / mean speed per step)."""
    v = _speed_profile(curve, step_m, speed_mps, lat_acc_mps2, lon_acc_mps2)
    vm = np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
    return np.concatenate([[0.0], np.cumsum(step_m / vm)])


def _attitude(acc: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotations [K,3,3] FLU -> world with body z along thrust (acc + g) and heading yaw."""
    z = acc + np.array([0.0, 0.0, GRAVITY_MPS2])
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    xc = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    y = np.cross(z, xc)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=2)


def make_flight(
    scene,
    seed: int,
    duration_s: float = 20.0,
    speed_mps: float = 1.0,
    camera_rate_hz: float = 30.0,
    body_rate_hz: float = 100.0,
    clearance_m: float = 0.3,
    height_range_m: tuple[float, float] = (1.0, 2.0),
    yaw_rate_max_dps: float = 45.0,
    look_ahead_m: float = 1.5,
    yaw_sweep_deg: float = 25.0,
    yaw_sweep_period_s: float = 8.0,
    camera_pitch_deg: float = 10.0,
    camera_offset_m: tuple[float, float, float] = (0.08, 0.0, 0.03),
    camera_time_offset_s: float = 0.0,
    lateral_acc_mps2: float = 2.0,
    longitudinal_acc_mps2: float = 1.0,
    max_tries: int = 20,
) -> Flight:
    """A collision-free flight of duration_s through the scene's rooms, identical per seed.

    Cruise speed speed_mps (slower in turns; hover at both ends), the body always at least
    clearance_m from any solid and within height_range_m, heading towards the path look_ahead_m
    ahead plus a +-yaw_sweep_deg sweep, yaw rate at most yaw_rate_max_dps. Camera frames start
    camera_time_offset_s after the first body sample.
    """
    if not 0.0 < speed_mps <= 5.0:
        raise ValueError(f"speed_mps must be in (0, 5], got {speed_mps}")
    if duration_s <= 0 or camera_rate_hz <= 0 or body_rate_hz <= 0:
        raise ValueError("duration_s, camera_rate_hz and body_rate_hz must be positive")
    if not 0.0 <= camera_time_offset_s < 1.0 / camera_rate_hz:
        raise ValueError(f"camera_time_offset_s must be in [0, 1/camera_rate_hz), got {camera_time_offset_s}")
    rng = np.random.default_rng(seed)
    margin_m = 0.1  # roadmap edges keep this much extra so smoothing cannot cut into solids
    step_m, dt = 0.02, 1e-3
    nodes, nbrs = _roadmap(scene, rng, 250, clearance_m + margin_m, height_range_m, 2.5)
    need = speed_mps * duration_s * 1.3 + 2.0
    for _ in range(max_tries):
        way = _tour(scene, nodes, nbrs, rng, need, clearance_m + margin_m)
        poly = _resample_polyline(way, step_m)
        if len(poly) < 10:
            continue
        curve = _gauss_smooth(poly, 0.2 / step_m)
        curve[:, 2] = np.clip(curve[:, 2], *height_range_m)
        curve = _resample_polyline(curve, step_m)  # smoothing bunches samples up in turns
        if len(curve) < 10:
            continue
        if scene.sdf(curve).min() < clearance_m:
            continue
        t_curve = _timing(curve, step_m, speed_mps, lateral_acc_mps2, longitudinal_acc_mps2)
        if t_curve[-1] < duration_s:
            need *= 1.5
            continue
        # cut the curve so that, braking to hover at its end, it lasts at most duration_s
        n = int(np.searchsorted(t_curve, duration_s))
        while n > 10:
            t_curve = _timing(curve[:n], step_m, speed_mps, lateral_acc_mps2, longitudinal_acc_mps2)
            if t_curve[-1] <= duration_s:
                break
            n -= max(1, int((t_curve[-1] - duration_s) * speed_mps / step_m))
        curve = curve[: len(t_curve)]
        t = np.arange(0.0, duration_s + 0.05, dt)
        s_idx = np.interp(t, t_curve, np.arange(len(curve)))
        pos = np.stack([np.interp(s_idx, np.arange(len(curve)), curve[:, d]) for d in range(3)], axis=1)
        pos = _gauss_smooth(pos, 0.05 / dt)
        vel = np.gradient(pos, dt, axis=0)
        acc = _gauss_smooth(np.gradient(vel, dt, axis=0), 0.05 / dt)
        if scene.sdf(pos[::10]).min() < clearance_m:
            continue
        # heading towards the path look_ahead_m ahead (held near the end), plus a slow sweep
        ahead = np.minimum(np.round(s_idx + look_ahead_m / step_m).astype(int), len(curve) - 1)
        to_ahead = curve[ahead, :2] - pos[:, :2]
        heading = np.arctan2(to_ahead[:, 1], to_ahead[:, 0])
        moving = np.linalg.norm(to_ahead, axis=1) > 0.3
        if not moving.any():
            continue
        first = int(np.argmax(moving))
        heading[:first] = heading[first]
        for k in range(first + 1, len(t)):
            if not moving[k]:
                heading[k] = heading[k - 1]
        heading = np.unwrap(heading) + math.radians(yaw_sweep_deg) * np.sin(2 * math.pi * t / yaw_sweep_period_s)
        yaw = np.empty_like(heading)
        yaw[0] = heading[0]
        max_step = math.radians(yaw_rate_max_dps) * dt
        for k in range(1, len(t)):
            yaw[k] = yaw[k - 1] + np.clip(heading[k] - yaw[k - 1], -max_step, max_step)
        R_wb = _attitude(acc, yaw)
        T_body_cam = body_cam_transform(camera_pitch_deg, camera_offset_m)

        def sample(stamps):
            k = np.clip(np.round(stamps / dt).astype(int), 0, len(t) - 1)
            T = np.tile(np.eye(4), (len(stamps), 1, 1))
            T[:, :3, :3] = R_wb[k]
            T[:, :3, 3] = pos[k]
            return T

        body_stamps = np.arange(0.0, duration_s + 1e-9, 1.0 / body_rate_hz)
        cam_stamps = np.arange(camera_time_offset_s, duration_s + 1e-9, 1.0 / camera_rate_hz)
        # stamps are rounded to the 1 ms grid the trajectory is defined on
        body_stamps = np.round(body_stamps / dt) * dt
        cam_stamps = np.round(cam_stamps / dt) * dt
        T_wb = sample(body_stamps)
        T_wc = sample(cam_stamps) @ T_body_cam
        if scene.sdf(T_wc[:, :3, 3]).min() < 0.5 * clearance_m:
            continue
        return Flight(cam_stamps, T_wc, body_stamps, T_wb, T_body_cam)
    raise RuntimeError(f"no collision-free flight found in scene seed {scene.seed} ({scene.kind}) after {max_tries} tries; lower clearance_m or duration_s")
