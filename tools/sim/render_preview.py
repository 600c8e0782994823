"""Pictures of a simulated scene: a top-down height map with its thin structure and a flight
path, and one simulated depth frame.

    .venv/bin/python tools/sim/render_preview.py --kind apartment --seed 0 --out docs

Writes OUT/sim_<kind><seed>_topdown.png and OUT/sim_<kind><seed>_depth.png (matplotlib, a dev
dependency; this is a tool, not runtime code).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def top_down_heights(scene, cut_m: float = 1.95, resolution_m: float = 0.01) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Height [rows, cols] (m) of the highest surface below a horizontal cut at cut_m (a floor
    plan: walls cut, doors open), by sphere tracing the scene SDF straight down; extent
    (x0, x1, y0, y1) for imshow."""
    lo, hi = scene.bounds_m
    xs = np.arange(lo[0], hi[0], resolution_m) + resolution_m / 2
    ys = np.arange(lo[1], hi[1], resolution_m) + resolution_m / 2
    X, Y = np.meshgrid(xs, ys)
    z = np.full(X.size, cut_m)
    active = np.arange(X.size)
    pts = np.stack([X.ravel(), Y.ravel(), z], axis=1)
    for _ in range(400):
        if active.size == 0:
            break
        d = scene.sdf(pts[active])
        hit = d < 1e-4
        z[active] -= np.maximum(d, 0.0)
        pts[active, 2] = z[active]
        active = active[~hit & (z[active] > lo[2])]
    return z.reshape(X.shape), (lo[0], hi[0], lo[1], hi[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="apartment")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs")
    ap.add_argument("--frame", type=int, default=-1, help="camera frame to render (default: the widest depth spread among views with few holes)")
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nbx_edge.sim import DepthCamera, make_flight, make_scene

    scene = make_scene(args.seed, args.kind)
    flight = make_flight(scene, args.seed, duration_s=20.0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"sim_{args.kind}{args.seed}"

    H, extent = top_down_heights(scene)
    fig, ax = plt.subplots(figsize=(8, 8 * (extent[3] - extent[2]) / (extent[1] - extent[0]) + 0.8), dpi=110)
    im = ax.imshow(H, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=scene.ceiling_height_m)
    for t in scene.thin_structures:
        if t.kind in ("pole", "cable", "lamp_cable", "lamp_pole"):
            ax.plot([t.a[0], t.b[0]], [t.a[1], t.b[1]], "r-" if t.kind == "cable" else "r.", ms=4, lw=1.5)
    p = flight.T_world_body[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], "w-", lw=1.0)
    cam = DepthCamera(seed=args.seed)
    if args.frame < 0:
        cand = range(0, len(flight.T_world_cam), 15)
        views = (cam.render_exact(scene, flight.T_world_cam[i]) for i in cand)
        spread = [np.ptp(np.percentile(d[d > 0], [5, 95])) if ((d > 0) & (d < cam.depth_max_m)).mean() > 0.97 else 0.0 for d in views]
        args.frame = list(cand)[int(np.argmax(spread))]
    c = flight.T_world_cam[args.frame]
    ax.plot(*c[:2, 3], "wo", ms=5)
    ax.arrow(c[0, 3], c[1, 3], 0.6 * c[0, 2], 0.6 * c[1, 2], color="w", width=0.02)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"{args.kind} seed {args.seed}: height below {1.95} m (m); poles, cables red; flight white", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.03, pad=0.02)
    fig.tight_layout()
    fig.savefig(out / f"{name}_topdown.png")
    plt.close(fig)

    depth = cam.render(scene, c)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
    shown = np.ma.masked_equal(depth, 0) / 1000.0
    cmap = plt.get_cmap("turbo").copy()
    cmap.set_bad("black")
    im = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=5.0)
    ax.set_axis_off()
    ax.set_title(f"simulated depth, frame {args.frame} (m, black = no return)")
    fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02)
    fig.tight_layout()
    fig.savefig(out / f"{name}_depth.png")
    plt.close(fig)
    print(out / f"{name}_topdown.png", out / f"{name}_depth.png")


if __name__ == "__main__":
    main()
