"""Soak run: integrate N simulated depth frames into one Edge, recording RSS and per-frame latency.

A simulated apartment flight (``nbx_edge.sim``, rendered once at a reduced resolution) is
replayed lap after lap; every lap is shifted ``--lap-shift-m`` metres east (ENU), so the vehicle
keeps reaching new ground, as on a long flight, and the map would grow without a bound.

``OUT/soak.csv`` gets one row per frame, written and flushed as it goes (a crash or a kill -9
leaves every frame done so far): frame index, seconds since the start, integrate wall time (ms;
its encode and fuse+decode parts), process RSS (MiB), voxels allocated / encoded.
``OUT/summary.json`` (also printed as one JSON line) holds the frames run, the RSS slope (MiB per
1000 frames, least squares over the second half of the run: after warm-up), RSS first / last / max,
latency p50 / p99 over the first and last 10% of frames, the mean seconds per frame and what
20,000 frames would take at that rate. ``--plot`` also draws ``OUT/soak.png`` (RSS and latency
against frame index).

    nice -n 15 .venv/bin/python tools/soak.py --frames 20000 --max-voxels 400 --plot --out out/soak
    nice -n 15 .venv/bin/python tools/soak.py --frames 2000 --out out/soak-unbounded   # no bound
    .venv/bin/python tools/soak.py --summarize out/soak --plot     # from the CSV of a killed run

Runs until --frames or --duration-s (whichever first), Ctrl-C or SIGTERM; summary.json is written
on the way out (also after an exception: "error" names it), and ``--summarize`` rebuilds it
(and the plot) from the CSV alone, e.g. after a kill -9 or a power loss.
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

COLUMNS = ["frame", "elapsed_s", "integrate_ms", "encode_ms", "decode_ms", "rss_mib", "voxels_allocated",
           "voxels_encoded"]
TARGET_FRAMES = 20000  # issue 6: the soak length the summary estimates a duration for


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


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of a soak.csv as float arrays (a last row cut short by a kill is skipped)."""
    with open(path, newline="") as f:
        r = csv.reader(f)
        head = next(r)
        rows = [row for row in r if len(row) == len(head) and all(row)]
    a = np.array(rows, np.float64).reshape(-1, len(head))
    return {name: a[:, i] for i, name in enumerate(head)}


def summarize(cols: dict[str, np.ndarray], extra: dict | None = None) -> dict:
    """Figures of a run from its per-frame columns (see the module docstring)."""
    out = {"frames": int(len(cols["frame"])), **(extra or {})}
    n = out["frames"]
    if n == 0:
        return out
    lat, rss = cols["integrate_ms"], cols["rss_mib"]
    k = max(1, n // 10)
    half = np.arange(n // 2, n)
    slope = float(np.polyfit(half, rss[half], 1)[0] * 1000) if len(half) >= 2 else 0.0
    s_per_frame = float(cols["elapsed_s"][-1] / n)
    out.update({
        "rss_mib_first": float(rss[0]), "rss_mib_last": float(rss[-1]), "rss_mib_max": float(rss.max()),
        "rss_slope_mib_per_1000_frames_second_half": slope,
        "latency_ms_p50_first10pct": float(np.percentile(lat[:k], 50)),
        "latency_ms_p99_first10pct": float(np.percentile(lat[:k], 99)),
        "latency_ms_p50_last10pct": float(np.percentile(lat[-k:], 50)),
        "latency_ms_p99_last10pct": float(np.percentile(lat[-k:], 99)),
        "latency_ms_mean": float(lat.mean()),
        "encode_ms_mean": float(cols["encode_ms"].mean()), "decode_ms_mean": float(cols["decode_ms"].mean()),
        "voxels_allocated_max": int(cols["voxels_allocated"].max()),
        "voxels_allocated_last": int(cols["voxels_allocated"][-1]),
        "seconds_per_frame": s_per_frame,
        f"hours_for_{TARGET_FRAMES}_frames": s_per_frame * TARGET_FRAMES / 3600,
    })
    return out


def plot(cols: dict[str, np.ndarray], path: Path, title: str = "") -> None:
    """RSS (MiB) and integrate latency (ms, per frame and a rolling p50 / p99) against frame index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = cols["frame"]
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a.plot(f, cols["rss_mib"], lw=1)
    a.set_ylabel("RSS (MiB)")
    a.grid(alpha=0.3)
    b.plot(f, cols["integrate_ms"], ".", ms=1.5, alpha=0.3, label="per frame")
    w = max(1, len(f) // 50)
    if len(f) >= 2 * w and w > 1:
        lat = np.lib.stride_tricks.sliding_window_view(cols["integrate_ms"], w)
        fc = f[w - 1:]
        b.plot(fc, np.percentile(lat, 50, axis=1), lw=1.2, label=f"p50 over {w} frames")
        b.plot(fc, np.percentile(lat, 99, axis=1), lw=1.2, label=f"p99 over {w} frames")
    b.set_yscale("log")
    b.set_ylabel("integrate (ms)")
    b.set_xlabel("frame")
    b.grid(alpha=0.3, which="both")
    b.legend(loc="upper right", fontsize=8)
    if title:
        a.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def finish(out: Path, extra: dict, want_plot: bool) -> dict:
    """summary.json (and soak.png) from OUT/soak.csv; returns the summary."""
    cols = read_csv(out / "soak.csv")
    summary = summarize(cols, extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if want_plot and summary["frames"]:
        plot(cols, out / "soak.png", extra.get("command", ""))
    return summary


def run(args) -> dict:
    from nbx_edge import Edge, EdgeConfig

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bounds = {}
    if args.max_voxels:
        bounds["max_voxels"] = args.max_voxels
    if args.decode_max_voxels_per_frame:
        bounds["decode_max_voxels_per_frame"] = args.decode_max_voxels_per_frame
    if args.map_radius_m:
        bounds["map_radius_m"] = args.map_radius_m
    cfg = EdgeConfig(map_frame="enu", model_dir=args.models, inference_threads=args.threads, **bounds)
    edge = Edge(cfg)
    intr, lap = lap_frames(args.seed, args.scale, args.lap_s, args.rate_hz)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    extra = {"frames_requested": args.frames, "lap_frames": len(lap), "image": f"{intr.width}x{intr.height}",
             "bounds": bounds, "threads": args.threads, "command": " ".join(sys.argv)}
    error = None
    t_start = time.monotonic()
    with open(out / "soak.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        f.flush()
        try:
            stage = edge.stats()["stage_ms_total"]
            for i in range(args.frames):
                if stop["now"] or (args.duration_s and time.monotonic() - t_start > args.duration_s):
                    break
                depth, T = lap[i % len(lap)]
                T = T.copy()
                T[0, 3] += args.lap_shift_m * (i // len(lap))
                t0 = time.perf_counter()
                edge.integrate(depth, T, intr)
                ms = 1e3 * (time.perf_counter() - t0)
                s = edge.stats()
                now = s["stage_ms_total"]
                enc = now["encode"] - stage["encode"]
                dec = now["fuse"] + now["decode"] - stage["fuse"] - stage["decode"]
                stage = now
                w.writerow([i, f"{time.monotonic() - t_start:.3f}", f"{ms:.2f}", f"{enc:.2f}", f"{dec:.2f}",
                            f"{rss_mib():.1f}", s["voxels_allocated"], s["voxels_encoded"]])
                f.flush()  # a kill leaves every finished frame on disk
        except Exception as e:  # noqa: BLE001 - recorded in the summary, then re-raised
            error = e
    s = edge.stats()
    extra.update({"wall_s": time.monotonic() - t_start, "voxels_evicted_total": s.get("voxels_evicted_total", 0),
                  "map_bytes_last": s["map_bytes"]})
    if error is not None:
        extra["error"] = f"{type(error).__name__}: {error}"
    summary = finish(out, extra, args.plot)
    print(json.dumps(summary))
    if error is not None:
        raise error
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=TARGET_FRAMES)
    p.add_argument("--duration-s", type=float, default=0.0, help="stop after this wall time (0: no limit)")
    p.add_argument("--out", default="out/soak")
    p.add_argument("--models", default=None, help="model folder (default: the bundled models/default)")
    p.add_argument("--max-voxels", type=int, default=0, help="EdgeConfig.max_voxels (0: unbounded)")
    p.add_argument("--map-radius-m", type=float, default=0.0, help="EdgeConfig.map_radius_m (0: unbounded)")
    p.add_argument("--decode-max-voxels-per-frame", type=int, default=0,
                   help="EdgeConfig.decode_max_voxels_per_frame (0: every dirty voxel each frame)")
    p.add_argument("--scale", type=int, default=4, help="render at 640/scale x 480/scale")
    p.add_argument("--lap-s", type=float, default=20.0, help="flight duration per lap (s)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="camera rate of the flight")
    p.add_argument("--lap-shift-m", type=float, default=20.0, help="each lap is shifted this far east")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    p.add_argument("--plot", action="store_true", help="also draw OUT/soak.png (matplotlib)")
    p.add_argument("--summarize", metavar="OUT", default=None,
                   help="only rebuild OUT/summary.json (and, with --plot, the PNG) from OUT/soak.csv")
    args = p.parse_args(argv)
    if args.summarize:
        out = Path(args.summarize)
        if not (out / "soak.csv").is_file():
            p.error(f"{out / 'soak.csv'} not found")
        print(json.dumps(finish(out, {"command": " ".join(sys.argv), "summarized_from_csv": True}, args.plot)))
        return 0
    run(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
