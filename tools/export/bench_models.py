"""Per-crop encode / decode milliseconds: torch fp32 vs ORT fp32 vs ORT INT8, same run, JSON on stdout.

    python tools/export/bench_models.py [--models DIR] [--backbone CKPT --fusion CKPT] [--repeats 5]
                                        [--threads 2] [--sweep]

encode = encoder on all crops of one real frame (batched, as the runtime does); decode = fusion +
decoder + 25^3 grid queries of the same crops. Figures are per crop: median over repeats / crops.
Without --models, a seeded random checkpoint is exported to a temporary folder (compute does not
depend on the weights' values).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from nbx_edge import nets as rt          # noqa: E402
from tools.export import calib as cb     # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    fn()                                  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def bench_frame(fc, torch_nets, ort_nets: dict, repeats: int) -> dict:
    import torch

    encoder, decoder, fusion = torch_nets
    b = len(fc.crop_lo)
    q = rt.grid_queries(fc.voxel_lo).reshape(b, -1, 3)
    t_in = [torch.from_numpy(a) for a in (fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)]
    tq = torch.from_numpy(q)
    with torch.no_grad():
        lat_t = encoder(*t_in)

    def torch_encode():
        with torch.no_grad():
            encoder(*t_in)

    def torch_decode():
        with torch.no_grad():
            decoder(fusion(lat_t), t_in[2], t_in[3], tq)

    res = {"torch_fp32": {"encode_ms": _median_ms(torch_encode, repeats) / b,
                          "decode_ms": _median_ms(torch_decode, repeats) / b}}
    for name, nets in ort_nets.items():
        lat = nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
        res[name] = {
            "encode_ms": _median_ms(lambda: nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi), repeats) / b,
            "decode_ms": _median_ms(lambda: nets.decode_grid(nets.fuse(lat), fc.crop_lo, fc.crop_hi, fc.voxel_lo),
                                    repeats) / b}
    return res


def sweep_session_options(fc, models: Path, repeats: int) -> list[dict]:
    """ORT INT8 encode/decode per crop under threads x spinning x graph optimisation level."""
    rows = []
    for threads in (1, 2):
        for spinning in (False, True):
            for optimization in ("basic", "all"):
                nets = rt.Nets.load(models, "int8", threads=threads, spinning=spinning, optimization=optimization)
                b = len(fc.crop_lo)
                lat = nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
                rows.append({"threads": threads, "spinning": spinning, "optimization": optimization,
                             "encode_ms": _median_ms(lambda: nets.encode(fc.points, fc.crop_index, fc.crop_lo,
                                                                         fc.crop_hi), repeats) / b,
                             "decode_ms": _median_ms(lambda: nets.decode_grid(nets.fuse(lat), fc.crop_lo,
                                                                              fc.crop_hi, fc.voxel_lo), repeats) / b})
    return rows


def main(models: Path | None = None, backbone: Path | None = None, fusion: Path | None = None,
         repeats: int = 5, threads: int = 2, frame_id: int = 0, sweep: bool = False) -> dict:
    import torch

    from tools.export import nets_torch as nt
    from tools.export.to_onnx import export_models

    torch.set_num_threads(threads)
    if backbone is not None:
        encoder, decoder = nt.load_backbone(backbone)
        fusion_net = nt.load_fusion(fusion)
    else:
        (encoder, decoder), fusion_net = nt.random_backbone(0), nt.random_fusion(0)
    tmp = None
    if models is None:
        tmp = tempfile.TemporaryDirectory()
        models = Path(tmp.name)
        export_models((encoder, decoder), fusion_net, models, calib_frames=4, eval_frames=1, progress=False)
    if cb.REDWOOD_DIR.is_dir():
        _, pts = next(cb.redwood_frames(cb.REDWOOD_DIR, [frame_id]))
        source = f"redwood frame {frame_id}"
    else:
        _, pts = next(cb.synthetic_frames(1, seed=frame_id, n_points=13000))
        source = "synthetic frame"
    fc = cb.crops_of_frame(pts)
    ort_nets = {"ort_fp32": rt.Nets.load(models, "fp32", threads=threads),
                "ort_int8": rt.Nets.load(models, "int8", threads=threads)}
    res = bench_frame(fc, (encoder, decoder, fusion_net), ort_nets, repeats)
    t8, tt = res["ort_int8"], res["torch_fp32"]
    out = {"frame": source, "crops": len(fc.crop_lo), "points_per_crop": len(fc.points) / len(fc.crop_lo),
           "threads": threads, "repeats": repeats, "cpu": platform.processor() or platform.machine(),
           "cpu_count": os.cpu_count(), **res,
           "speedup_int8_vs_torch_encode_plus_decode":
               (tt["encode_ms"] + tt["decode_ms"]) / (t8["encode_ms"] + t8["decode_ms"]),
           "speedup_fp32_vs_torch_encode_plus_decode":
               (tt["encode_ms"] + tt["decode_ms"]) / (res["ort_fp32"]["encode_ms"] + res["ort_fp32"]["decode_ms"])}
    if sweep:
        out["ort_int8_session_options"] = sweep_session_options(fc, models, repeats)
    if tmp is not None:
        tmp.cleanup()
    return out


def _cli():
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def run(models: Path = typer.Option(None, help="exported model folder (default: export a random one)"),
            backbone: Path = typer.Option(None, help="backbone checkpoint for the torch baseline"),
            fusion: Path = typer.Option(None, help="fusion checkpoint for the torch baseline"),
            repeats: int = typer.Option(5), threads: int = typer.Option(2), frame_id: int = typer.Option(0),
            sweep: bool = typer.Option(False, help="also sweep ORT session options (INT8)")):
        """Benchmark the nets; prints JSON."""
        if (backbone is None) != (fusion is None):
            raise typer.BadParameter("give both --backbone and --fusion, or neither")
        print(json.dumps(main(models, backbone, fusion, repeats, threads, frame_id, sweep), indent=2))

    app()


if __name__ == "__main__":
    _cli()
