"""Soak run: integrate N simulated depth frames into one Edge, recording RSS and per-frame latency.

A simulated apartment flight (``nbx_edge.sim``, rendered once at a reduced resolution) is
replayed lap after lap; every lap is shifted ``--lap-shift-m`` metres east (ENU), so the vehicle
keeps reaching new ground, as on a long flight, and the map would grow without a bound. Each row
of ``OUT/soak.csv`` is one frame: index, integrate wall time (ms), process RSS (MiB), voxels
allocated / encoded. ``OUT/summary.json`` (also printed) holds the frames actually run, the RSS
slope (MiB per 1000 frames, least squares over the second half of the run: after warm-up), RSS
first/last/max, and latency p50/p99 over the first and last 10% of frames.

    nice -n 15 .venv/bin/python tools/soak.py --frames 20000 --out out/soak --max-voxels 400
    nice -n 15 .venv/bin/python tools/soak.py --frames 2000 --out out/soak-unbounded   # no bound

Runs until --frames or --duration-s (whichever first) or Ctrl-C; the CSV is flushed as it goes,
so a stopped run still has its figures (``summary.json`` is written on the way out).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def rss_mib() -> float:
    """Resident set size of this process (MiB), from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def lap_frames(seed: int, scale: int, duration_s: float, rate_hz: float):
    """(intrinsics, [(depth_mm, T_world_cam)]) of one flight lap, rendered at 640/scale x 480/scale."""
    from nbx_edge.intrinsics import PRIMESENSE, Intrinsics
    from nbx_edge.sim import DepthCamera, make_flight, make_scene

    p = PRIMESENSE
    intr = Intrinsics(p.width // scale, p.height // scale, p.fx / scale, p.fy / scale,
                      (p.cx + 0.5) / scale - 0.5, (p.cy + 0.5) / scale - 0.5)
    scene = make_scene(seed=seed, kind="apartment")
    flight = make_flight(scene, seed=seed, duration_s=duration_s, camera_rate_hz=rate_hz)
    cam = DepthCamera(intr, parallel=False, seed=seed)
    return intr, [(cam.render(scene, T), T.copy()) for T in flight.T_world_cam]


def summarize(rows: list[tuple], extra: dict) -> dict:
    a = np.array([(r[1], r[2]) for r in rows], np.float64) if rows else np.zeros((0, 2))
    n = len(rows)
    out = {"frames": n, **extra}
    if n == 0:
        return out
    lat, rss = a[:, 0], a[:, 1]
    k = max(1, n // 10)
    half = np.arange(n // 2, n)
    slope = float(np.polyfit(half, rss[half], 1)[0] * 1000) if len(half) >= 2 else 0.0
    out.update({
        "rss_mib_first": float(rss[0]), "rss_mib_last": float(rss[-1]), "rss_mib_max": float(rss.max()),
        "rss_slope_mib_per_1000_frames_second_half": slope,
        "latency_ms_p50_first10pct": float(np.percentile(lat[:k], 50)),
        "latency_ms_p99_first10pct": float(np.percentile(lat[:k], 99)),
        "latency_ms_p50_last10pct": float(np.percentile(lat[-k:], 50)),
        "latency_ms_p99_last10pct": float(np.percentile(lat[-k:], 99)),
        "voxels_allocated_max": int(max(r[3] for r in rows)), "voxels_allocated_last": int(rows[-1][3]),
    })
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--duration-s", type=float, default=0.0, help="stop after this wall time (0: no limit)")
    p.add_argument("--out", default="out/soak")
    p.add_argument("--models", default=None, help="model folder (default: the bundled models/default)")
    p.add_argument("--max-voxels", type=int, default=0, help="EdgeConfig.max_voxels (0: unbounded)")
    p.add_argument("--map-radius-m", type=float, default=0.0, help="EdgeConfig.map_radius_m (0: unbounded)")
    p.add_argument("--scale", type=int, default=4, help="render at 640/scale x 480/scale")
    p.add_argument("--lap-s", type=float, default=20.0, help="flight duration per lap (s)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="camera rate of the flight")
    p.add_argument("--lap-shift-m", type=float, default=20.0, help="each lap is shifted this far east")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    args = p.parse_args(argv)

    from nbx_edge import Edge, EdgeConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bounds = {}
    if args.max_voxels:
        bounds["max_voxels"] = args.max_voxels
    if args.map_radius_m:
        bounds["map_radius_m"] = args.map_radius_m
    cfg = EdgeConfig(map_frame="enu", model_dir=args.models, inference_threads=args.threads, **bounds)
    edge = Edge(cfg)
    intr, lap = lap_frames(args.seed, args.scale, args.lap_s, args.rate_hz)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    rows: list[tuple] = []
    t_start = time.monotonic()
    with open(out / "soak.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "integrate_ms", "rss_mib", "voxels_allocated", "voxels_encoded"])
        for i in range(args.frames):
            if stop["now"] or (args.duration_s and time.monotonic() - t_start > args.duration_s):
                break
            depth, T = lap[i % len(lap)]
            T = T.copy()
            T[0, 3] += args.lap_shift_m * (i // len(lap))
            t0 = time.perf_counter()
            edge.integrate(depth, T, intr)
            ms = 1e3 * (time.perf_counter() - t0)
            st = edge.map.state_counts()
            rows.append((i, ms, rss_mib(), st["voxels_allocated"], st["voxels_encoded"]))
            w.writerow([i, f"{ms:.2f}", f"{rows[-1][2]:.1f}", rows[-1][3], rows[-1][4]])
            if i % 50 == 0:
                f.flush()
    s = edge.stats()
    summary = summarize(rows, {
        "frames_requested": args.frames, "wall_s": time.monotonic() - t_start,
        "lap_frames": len(lap), "image": f"{intr.width}x{intr.height}", "bounds": bounds,
        "voxels_evicted_total": s.get("voxels_evicted_total", 0), "map_bytes_last": s["map_bytes"],
        "command": " ".join(sys.argv)})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
