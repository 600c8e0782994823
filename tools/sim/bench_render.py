"""Depth-render timing of the simulated camera, printed as JSON.

    .venv/bin/python tools/sim/bench_render.py [--frames 30] [--kind room] [--seed 0]

Renders frames along a simulated flight (after a warm-up that compiles the numba kernels) and
reports per-frame times: exact ray casting (render_exact), full sensor model (render), both also
with parallel=False (one thread), and, as the same-run baseline, ray casting without tile
culling (one tile for the whole image). Wall times use all numba threads unless serial; "cpu_1thread" repeats with one numba thread and reports process
CPU time, which other jobs on a busy machine inflate much less than wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def _times_ms(fn, poses, clock=time.perf_counter):
    out = []
    for T in poses:
        t0 = clock()
        fn(T)
        out.append((clock() - t0) * 1e3)
    return np.array(out)


def _stats(ms):
    return {"median_ms": round(float(np.median(ms)), 2), "mean_ms": round(float(ms.mean()), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2), "min_ms": round(float(ms.min()), 2)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--kind", default="room")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tile-px", type=int, default=16)
    args = ap.parse_args()

    import numba

    from nbx_edge.sim import DepthCamera, make_flight, make_scene

    scene = make_scene(args.seed, args.kind)
    flight = make_flight(scene, args.seed, duration_s=max(2.0, args.frames / 30.0 * 2))
    idx = np.linspace(0, len(flight.T_world_cam) - 1, args.frames).astype(int)
    poses = flight.T_world_cam[idx]
    cam = DepthCamera(tile_px=args.tile_px, seed=0)
    serial = DepthCamera(tile_px=args.tile_px, parallel=False, seed=0)
    flat = DepthCamera(tile_px=max(cam.intrinsics.width, cam.intrinsics.height), seed=0)
    for c in (cam, serial, flat):  # warm-up: compile / load the cached kernels
        c.render(scene, poses[0])
    exact = _times_ms(lambda T: cam.render_exact(scene, T), poses)
    full = _times_ms(lambda T: cam.render(scene, T), poses)
    exact_serial = _times_ms(lambda T: serial.render_exact(scene, T), poses)
    full_serial = _times_ms(lambda T: serial.render(scene, T), poses)
    base = _times_ms(lambda T: flat.render_exact(scene, T), poses)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    cpu_exact = _times_ms(lambda T: cam.render_exact(scene, T), poses, time.process_time)
    cpu_full = _times_ms(lambda T: cam.render(scene, T), poses, time.process_time)
    cpu_base = _times_ms(lambda T: flat.render_exact(scene, T), poses, time.process_time)
    numba.set_num_threads(threads)
    valid = float(np.mean([(cam.render(scene, T) > 0).mean() for T in poses[:5]]))
    K = cam.intrinsics
    print(
        json.dumps(
            {
                "bench": "sim_render",
                "scene": {"kind": args.kind, "seed": args.seed, "primitives": len(scene)},
                "image": f"{K.width}x{K.height}",
                "frames": args.frames,
                "tile_px": args.tile_px,
                "render_exact": _stats(exact),
                "render": _stats(full),
                "serial_render_exact": _stats(exact_serial),
                "serial_render": _stats(full_serial),
                "baseline_no_tiles_render_exact": _stats(base),
                "speedup_vs_baseline": round(float(np.median(base) / np.median(exact)), 2),
                "cpu_1thread": {"render_exact": _stats(cpu_exact), "render": _stats(cpu_full), "baseline_no_tiles_render_exact": _stats(cpu_base)},
                "valid_pixel_fraction": round(valid, 3),
                "numba_threads": threads,
                "cpu_count": os.cpu_count(),
                "load_avg_1min": round(os.getloadavg()[0], 2),
                "machine": platform.processor() or platform.machine(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
