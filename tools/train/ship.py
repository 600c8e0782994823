"""Export trained checkpoints into a model folder (default ``models/default``) for the runtime.

    python -m tools.train.ship --backbone runs/backbone/best.pt --fusion runs/fusion/best.pt

Runs ``tools.export.to_onnx.export_models`` (fp32 + INT8 + manifest with the validated tau_occ),
calibrating INT8 on crops of held-out simulated frames (5% input, network frame), then copies the
checkpoints under ``<out>/checkpoints/`` so a later session can resume from them: the backbone with
its Adam state (official layout plus ``optimizer`` and ``train_state``), the fusion net without
(it trains in minutes). ``training.json`` gathers both stages' training state and validation.
Without a fusion checkpoint the identity fusion (plain averaging) is shipped, and said so.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from tools.export import nets_torch as nets
from tools.train.crops import backproject, subsample

FRAME_KEYS = ("step", "crops_seen", "wall_s", "sessions", "best_iou", "best_step", "tau_occ", "best_l_rec",
              "last_val", "backbone", "label_dilate_m", "finetuned_from")


def sim_calibration_frames(n_frames: int, scene_seed: int = 990000, sample: float = 0.05):
    """(description, [FrameCrops]) from a held-out simulated flight (not a training scene)."""
    from nbx_edge import sim
    from nbx_edge.frames import network_from_map, transform_points
    from tools.export.calib import crops_of_frame

    scene = sim.make_scene(scene_seed, kind="apartment")
    flight = sim.make_flight(scene, scene_seed, duration_s=20.0)
    cam = sim.DepthCamera(seed=scene_seed)
    rng = np.random.default_rng(scene_seed)
    T_net_world = network_from_map("enu")
    frames = []
    for i in np.linspace(0, len(flight.T_world_cam) - 1, n_frames).round().astype(int):
        T = flight.T_world_cam[i]
        pts = backproject(cam.render(scene, T, rng), cam.intrinsics).astype(np.float64)
        pts = transform_points(T_net_world @ T, subsample(pts, sample, rng))
        fc = crops_of_frame(pts)
        if fc is not None:
            frames.append(fc)
    return f"simulated apartment, scene seed {scene_seed}, {n_frames} frames, {sample:.0%} input", frames


def _summary(ckpt: dict) -> dict:
    st = ckpt.get("train_state", {})
    return {k: st[k] for k in FRAME_KEYS if k in st}


def ship(backbone: Path, fusion: Path | None, out: Path, tau_occ: float | None = None,
         calib_frames: int = 12, eval_frames: int = 4, with_optimizer: bool = True) -> dict:
    bb = torch.load(backbone, map_location="cpu", weights_only=False)
    tau = tau_occ if tau_occ is not None else bb.get("train_state", {}).get("tau_occ")
    if tau is None:
        raise ValueError(f"{backbone}: no validated tau_occ in its train_state; pass --tau-occ")
    out = Path(out)
    ck = out / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    if fusion is None:
        from tools.train.train_fusion import identity_fusion

        fusion = ck / "fusion.pt"
        nets.save_fusion(fusion, identity_fusion(), train_state={"step": 0, "note": "identity (plain averaging)"})
        fu = torch.load(fusion, map_location="cpu", weights_only=False)
    else:
        fu = torch.load(fusion, map_location="cpu", weights_only=False)
    desc, frames = sim_calibration_frames(calib_frames + eval_frames)
    from tools.export.to_onnx import export_models

    manifest = export_models(nets.load_backbone(backbone), nets.load_fusion(fusion), out, tau_occ=float(tau),
                             calib_frames=calib_frames, eval_frames=eval_frames, frames=(desc, frames))
    bb_out = {k: v for k, v in bb.items() if with_optimizer or k != "optimizer"}
    torch.save(bb_out, ck / "backbone.pt")
    if Path(fusion).resolve() != (ck / "fusion.pt").resolve():
        torch.save({k: v for k, v in fu.items() if k != "optimizer"}, ck / "fusion.pt")
    for stage, src in (("backbone", Path(backbone)), ("fusion", Path(fusion))):
        png = src.parent / "curves.png"
        if png.is_file():
            shutil.copyfile(png, out / f"{stage}_curves.png")
    training = {"backbone": {"checkpoint": str(backbone), **_summary(bb)},
                "fusion": {"checkpoint": str(fusion), **_summary(fu)},
                "tau_occ": float(tau), "int8": manifest.get("int8", {})}
    (out / "training.json").write_text(json.dumps(training, indent=2, default=float) + "\n")
    return training


if __name__ == "__main__":
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def main(backbone: Path = typer.Option(Path("runs/backbone/best.pt"), help="trained backbone checkpoint"),
             fusion: Path = typer.Option(None, help="trained fusion checkpoint (default: identity fusion)"),
             out: Path = typer.Option(Path("models/default"), help="model folder to write"),
             tau_occ: float = typer.Option(None, help="override the validated tau_occ"),
             no_optimizer: bool = typer.Option(False, help="ship the backbone without its Adam state")):
        """Export trained checkpoints to ONNX (fp32 + INT8) with manifest and resumable checkpoints."""
        t = ship(backbone, fusion, out, tau_occ, with_optimizer=not no_optimizer)
        print(json.dumps({k: t[k] for k in ("tau_occ",)} | {"backbone_step": t["backbone"].get("step"),
                                                            "fusion_step": t["fusion"].get("step")}))

    app()
