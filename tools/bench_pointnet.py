"""The encoder's PointNet (its 5 block graphs and the poolings between: `Nets._pointnet`) on the pooling
plans of real frames, per chunk size and worker count, against one call per block (the path before the
chunked workers: a chunk larger than any frame) measured in the same run, rounds interleaved. Prints
JSON lines: wall and CPU ms per frame (medians). Usage:
    python -m tools.bench_pointnet [--data FOLDER|sim] [--frames 30] [--rounds 4] [--precision int8]
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import typer

app = typer.Typer(add_completion=False)


@app.command()
def main(data: str = typer.Option(None, help="Redwood-style folder or 'sim' (default: nbx_edge.bench's)"),
         frames: int = 30, rounds: int = 4, precision: str = "int8",
         chunks: str = typer.Option("512,1024,2048,4096", help="chunk rows to sweep, comma-separated")) -> None:
    from nbx_edge import Edge, EdgeConfig
    from nbx_edge import cell_pooling as cp
    from nbx_edge.bench import load_frames
    from nbx_edge.nets import Nets

    desc, kw, intr, fr = load_frames(data, frames)
    nets = {t: Nets.load(None, precision=precision, threads=t) for t in (1, 2)}
    plans = []
    capture = nets[2].encode

    def encode(points, crop_index, crop_lo, crop_hi, share_cells=True):
        plans.append(cp.pooling_plan(*nets[2]._encoder_inputs(points, crop_index, crop_lo, crop_hi)))
        return capture(points, crop_index, crop_lo, crop_hi, share_cells)

    nets[2].encode = encode
    edge = Edge(EdgeConfig(**kw), models=nets[2])
    for depth, T, _ in fr:
        edge.integrate(depth, T, intr)
    edge.flush()
    del nets[2].encode
    rows = [p.row_point.shape[0] for p in plans]
    sizes = [int(c) for c in chunks.split(",")] + [max(rows) + 1]          # the last: one call per block
    times = {}
    for _ in range(rounds):
        for t in (1, 2):
            for c in sizes:
                w, cpu = time.perf_counter(), time.process_time()
                for p in plans:
                    nets[t]._pointnet(p, c)
                times.setdefault((t, c), []).append(((time.perf_counter() - w) / len(plans) * 1e3,
                                                     (time.process_time() - cpu) / len(plans) * 1e3))
    print(json.dumps({"data": desc, "precision": precision, "encode_calls": len(plans),
                      "rows_per_call": float(np.mean(rows)), "load1": os.getloadavg()[0]}))
    for (t, c), v in times.items():
        v = np.array(v)
        print(json.dumps({"threads": t, "chunk_rows": c if c <= max(rows) else "one call",
                          "wall_ms_per_frame": round(float(np.median(v[:, 0])), 2),
                          "cpu_ms_per_frame": round(float(np.median(v[:, 1])), 2)}))


if __name__ == "__main__":
    app()
