"""`nbx-edge bench`: integration and query speed on depth frames, as JSON.

Frames: a Redwood-style folder (--data; default ../shared/data/redwood_apartment_13k when present,
mapped with the golden alignment matrix A as T_net_map), else (or with --data sim) a simulated
flight (ENU). The CPU
configuration decodes every updated voxel each frame (the paper's "overall" figure). The first
frame is integrated once on a throw-away map (numba compilation, session warm-up) and not timed.

Figures: encode_fps = frames / (sampling + binning + allocation + encoder time); decode_voxels_per_s
= voxels decoded / (fusion + decoder time); overall_fps = frames / wall time of integrate();
is_free_us_p50/p99 over single is_free calls (1 m segments, radius 0.3 m, random in the mapped
box, from Python; nearly all are blocked), is_free_true_us_p50/p99 over known-free 0.5 m ones at
radius 0.1 m (every node checked); per-stage mean ms per frame. The machine load (os.getloadavg) is recorded,
as is an fp32 baseline on the same frames in the same run when int8 is benchmarked, and the
process CPU time per frame (overall_fps_upper_estimate_unloaded = cpu_count / CPU s per frame: an
upper-bound estimate of the unloaded figure, not a measurement).
"""

from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

import numpy as np

from nbx_edge.config import REDWOOD_T_NET_WORLD, EdgeConfig

REPORTED_REFERENCE = {"encode_fps": 5.8, "decode_voxels_per_s": 14.7, "overall_fps": 1.37,
                      "machine": "2-core Xeon with AVX-512 (architecture notes, section 6)"}
GOALS = {"overall_fps": 10.0, "encode_fps": 30.0, "decode_voxels_per_s": 150.0, "is_free_us_p99": 50.0}
DEFAULT_REDWOOD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "redwood_apartment_13k"
ENCODE_STAGES = ("sample", "bin", "allocate", "encode")  # Edge stages that encode_fps counts
DECODE_STAGES = ("fuse", "decode")                      # and decode_voxels_per_s
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile")


def machine() -> dict:
    """The CPU the figures come from (model and the vector ISA flags the ORT kernels pick by) and the
    runtime library versions: figures of different CPUs are not comparable."""
    import platform

    import numba
    import onnxruntime

    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return {"cpu": model, "isa": [f for f in ISA_FLAGS if f in flags],
            "onnxruntime": onnxruntime.__version__, "numba": numba.__version__, "numpy": np.__version__}


def world_config(folder: Path, world: str | None) -> dict:
    """EdgeConfig kwargs for a Redwood-style folder's world frame: "redwood" (the apartment frames,
    aligned by A), "enu" or "ned"; None: "enu" if the folder has an intrinsics.json (written by the
    simulator), else "redwood"."""
    if world is None:
        world = "enu" if (folder / "intrinsics.json").exists() else "redwood"
    if world == "redwood":
        return {"T_net_map": REDWOOD_T_NET_WORLD}
    if world in ("enu", "ned"):
        return {"map_frame": world}
    raise ValueError(f"world must be 'redwood', 'enu' or 'ned', got {world!r}")


def load_frames(data: str | None, n: int, world: str | None = None):
    """(description, config kwargs, intrinsics, [(depth, T_map_cam, stamp)])."""
    from nbx_edge.dataset import RedwoodFolder

    if data == "sim":
        path = None
    else:
        path = Path(data) if data else (DEFAULT_REDWOOD if DEFAULT_REDWOOD.is_dir() else None)
    if path is not None:
        folder = RedwoodFolder(path)
        frames = [(f.depth_mm, f.T_world_cam, f.stamp_s) for f in (folder[i] for i in range(min(n, len(folder))))]
        return f"folder:{path}", world_config(path, world), folder.intrinsics, frames
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    scene = make_scene(seed=0, kind="apartment")
    flight = make_flight(scene, seed=0, duration_s=max(2.0, n / 10.0), camera_rate_hz=10.0)
    cam = DepthCamera(seed=0)
    frames = [(f.depth_mm, f.T_world_cam, f.stamp_s) for f in simulate_frames(scene, flight, cam)][:n]
    return "simulated:apartment seed 0, 10 Hz flight", {"map_frame": "enu"}, cam.intrinsics, frames


def _integrate_run(cfg: EdgeConfig, nets, intr, frames) -> tuple:
    from nbx_edge import Edge

    warm = Edge(cfg, models=nets)
    warm.integrate(*frames[0][:2], intr)
    warm.flush()
    edge = Edge(cfg, models=nets)
    per_frame = []
    t_all = time.perf_counter()
    cpu0 = time.process_time()
    for depth, T, stamp in frames:
        t0 = time.perf_counter()
        r = edge.integrate(depth, T, intr, stamp=stamp)
        per_frame.append((time.perf_counter() - t0, r["voxels_encoded"], r["voxels_decoded"]))
    wall = time.perf_counter() - t_all
    edge.bench_cpu_s = time.process_time() - cpu0
    return edge, per_frame, wall


def _figures(edge, per_frame, wall) -> dict:
    s = edge.stats()
    ms = s["stage_ms_total"]
    nf = len(per_frame)
    enc_s = sum(ms.get(k, 0.0) for k in ENCODE_STAGES) / 1e3
    dec_s = sum(ms.get(k, 0.0) for k in DECODE_STAGES) / 1e3
    n_enc = sum(p[1] for p in per_frame)
    n_dec = sum(p[2] for p in per_frame)
    return {
        "frames": nf,
        "voxels_encoded_per_frame": n_enc / nf,
        "voxels_decoded_per_frame": n_dec / nf,
        "encode_fps": nf / enc_s if enc_s else None,
        "decode_voxels_per_s": n_dec / dec_s if dec_s else None,
        "overall_fps": nf / wall,
        "frame_ms_p50": float(np.percentile([p[0] for p in per_frame], 50) * 1e3),
        "frame_ms_max": float(max(p[0] for p in per_frame) * 1e3),
        "stage_ms_per_frame": {k: v / nf for k, v in sorted(ms.items())},
        # CPU seconds this process used per frame (all threads): on a shared machine the wall-clock
        # figures above include waiting for other jobs' processes, this does not
        "process_cpu_s_per_frame": edge.bench_cpu_s / nf,
        "overall_fps_upper_estimate_unloaded": (os.cpu_count() or 1) * nf / edge.bench_cpu_s if edge.bench_cpu_s else None,
    }


def _query_figures(edge, n: int = 2000, seed: int = 0) -> dict:
    m = edge.map
    from nbx_edge import geometry as geo

    ijk = geo.unpack_keys(m.slot_keys[: m.n_slots])
    lo_net = edge._origin + ijk.min(0) * edge.config.voxel_size_m
    hi_net = edge._origin + (ijk.max(0) + 1) * edge.config.voxel_size_m
    rng = np.random.default_rng(seed)
    a_net = rng.uniform(lo_net, hi_net, (n, 3))
    d = rng.normal(size=(n, 3))
    b_net = a_net + d / np.linalg.norm(d, axis=1, keepdims=True)  # 1 m segments
    T = edge.config.map_from_network
    segs = np.stack([a_net @ T[:3, :3].T + T[:3, 3], b_net @ T[:3, :3].T + T[:3, 3]], 1)
    for s in segs[:50]:
        edge.is_free(s, radius=0.3)
    lat = np.empty(n)
    answers = np.empty(n, bool)
    for i, s in enumerate(segs):
        t0 = time.perf_counter_ns()
        answers[i] = edge.is_free(s, radius=0.3)
        lat[i] = (time.perf_counter_ns() - t0) / 1e3
    t0 = time.perf_counter()
    batch = edge.is_free_batch(segs, radius=0.3)
    t_batch = time.perf_counter() - t0
    pts = rng.uniform(lo_net, hi_net, (100000, 3)) @ T[:3, :3].T + T[:3, 3]
    t0 = time.perf_counter()
    _, st = edge.occupancy(pts)
    t_occ = time.perf_counter() - t0
    free_lat = _free_segment_latencies(edge, pts[st == 1], rng, n)
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    t0 = time.perf_counter()
    edge.ray_ranges(segs[0, 0], dirs, max_range_m=10.0)
    t_rays = time.perf_counter() - t0
    return {
        "is_free_us_p50": float(np.percentile(lat, 50)), "is_free_us_p99": float(np.percentile(lat, 99)),
        "is_free_us_max": float(lat.max()), "is_free_true_fraction": float(answers.mean()),
        "is_free_batch_us_per_segment": t_batch / n * 1e6, "scalar_equals_batch": bool(np.array_equal(batch, answers)),
        "occupancy_ns_per_point": t_occ / len(pts) * 1e9,
        "occupancy_state_fractions": {name: float(np.mean(st == code)) for code, name in
                                      ((0, "unknown"), (1, "free"), (2, "occupied"))},
        "ray_ranges_72_rays_10m_ms": t_rays * 1e3,
        # random segments in the mapped box are nearly all blocked (an early exit); these answer True
        "is_free_true_segments": int(free_lat.size),
        "is_free_true_us_p50": float(np.percentile(free_lat, 50)) if free_lat.size else None,
        "is_free_true_us_p99": float(np.percentile(free_lat, 99)) if free_lat.size else None,
    }


def _free_segment_latencies(edge, free_points, rng, n: int) -> np.ndarray:
    """Single is_free latencies (us) of up to n 0.5 m segments (radius 0.1 m) that are known free: every
    node is checked, the slowest answer. Candidates start at known-free points [K,3] (map frame); free
    space is known only where rays passed (node evidence), so longer, wider ones are rarely free."""
    if not len(free_points):
        return np.zeros(0)
    a = free_points[rng.integers(0, len(free_points), 100 * n)]
    d = rng.normal(size=a.shape)
    segs = np.stack([a, a + 0.5 * d / np.linalg.norm(d, axis=1, keepdims=True)], 1)
    segs = segs[edge.is_free_batch(segs, radius=0.1)][:n]
    lat = np.empty(len(segs))
    for i, s in enumerate(segs):
        t0 = time.perf_counter_ns()
        edge.is_free(s, radius=0.1)
        lat[i] = (time.perf_counter_ns() - t0) / 1e3
    return lat


def run_bench(data=None, frames: int = 100, models=None, precision: str = "int8", json_only: bool = False,
              baseline_frames: int = 10, world: str | None = None) -> dict:
    """Run the benchmark and print its JSON (plus a short table unless json_only)."""
    from nbx_edge.edge import get_nets

    load_start = os.getloadavg()
    desc, cfg_kw, intr, fr = load_frames(data, frames, world)
    if not fr:
        raise SystemExit("no frames to benchmark")
    cfg = EdgeConfig(model_precision=precision, model_dir=str(models) if models else None, **cfg_kw)
    nets = get_nets(cfg)
    edge, per_frame, wall = _integrate_run(cfg, nets, intr, fr)
    out = {"data": desc, "precision": precision, "config": {k: cfg.to_dict()[k] for k in (
        "voxel_size_m", "input_size_m", "queries_per_axis", "sampling_ratio", "voxel_update_threshold",
        "latent_unobserved_weight", "depth_max_m", "measured_nodes_occupied", "evidence_hit_logodds",
        "evidence_miss_margin_m", "accumulate_below_threshold")}}
    out.update(_figures(edge, per_frame, wall))
    out.update(_query_figures(edge))
    s = edge.stats()
    out["bytes_per_voxel"] = s["bytes_per_encoded_voxel"]
    out["bytes_per_entry"] = edge.map.entry_bytes()  # slot / latent (dense) / node evidence entry
    out["map_bytes"] = s["map_bytes"]
    out["voxels"] = {k: s[k] for k in ("voxels_allocated", "voxels_encoded", "voxels_with_evidence", "voxels_free",
                                       "voxels_unknown")}
    if cfg.measured_nodes_occupied and baseline_frames > 0:
        # the node evidence's cost per frame: the same first frames without it, in this run
        cfg_off = EdgeConfig(**{**cfg.to_dict(), "measured_nodes_occupied": False})
        _, pf_off, _ = _integrate_run(cfg_off, nets, intr, fr[:baseline_frames])
        on = [p[0] for p in per_frame[:baseline_frames]]
        out["evidence_cost_same_run"] = {
            "frames": len(pf_off), "evidence_stage_ms_per_frame": out["stage_ms_per_frame"].get("evidence"),
            "frame_ms_mean_with": 1e3 * float(np.mean(on)),
            "frame_ms_mean_without": 1e3 * float(np.mean([p[0] for p in pf_off]))}
    if precision != "fp32" and baseline_frames > 0:
        cfg32 = EdgeConfig(model_precision="fp32", model_dir=cfg.model_dir, **cfg_kw)
        e32, pf32, w32 = _integrate_run(cfg32, get_nets(cfg32), intr, fr[:baseline_frames])
        f32 = _figures(e32, pf32, w32)
        out["baseline_fp32_same_run"] = {k: f32[k] for k in ("frames", "encode_fps", "decode_voxels_per_s",
                                                             "overall_fps", "stage_ms_per_frame")}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["loadavg_start"] = [round(x, 2) for x in load_start]
    out["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    out["cpu_count"] = os.cpu_count()
    out["machine"] = machine()
    out["reference_pytorch"] = REPORTED_REFERENCE
    out["goals"] = GOALS
    text = json.dumps(out, indent=2)
    print(text)
    if not json_only:
        _print_table(out)
    return out


def _print_table(out: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"nbx-edge bench ({out['data']}, {out['precision']})")
    for c in ("figure", "measured", "reference", "goal"):
        t.add_column(c)
    for k in ("encode_fps", "decode_voxels_per_s", "overall_fps", "is_free_us_p99"):
        v = out.get(k)
        t.add_row(k, f"{v:.2f}" if v is not None else "-", str(REPORTED_REFERENCE.get(k, "-")), str(GOALS[k]))
    Console(stderr=True).print(t)
