"""Stage 1: train the backbone (encoder + decoder) on simulated crops, BCE on occupancy logits.

    python -m tools.train.train_backbone --config tools/train/configs/backbone.yaml --minutes 60
    python -m tools.train.train_backbone --config tools/train/configs/backbone.yaml --minutes 60 --resume
    torchrun --nproc_per_node=4 -m tools.train.train_backbone --config tools/train/configs/backbone.yaml

Crops come from shards written by ``tools.train.make_data`` (``data.root/<split>``); the set is
re-read every ``refresh_every`` steps, so a generator running beside the trainer extends it.
Writes into ``out_dir``: ``last.pt`` / ``best.pt`` (official checkpoint layout plus the Adam state
and the training state, so ``--resume`` continues exactly), ``train.csv``, ``val.csv`` and
``curves.png``. Validation: held-out scenes, single scans at 5% input, IoU on the uniform queries
at several thresholds; the best threshold is the tau_occ to ship.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tools.export import nets_torch as nets
from tools.train import common
from tools.train.data import CropSet
from tools.train.make_data import get_data_config

TRAIN_FIELDS = ["step", "crops_seen", "wall_s", "loss", "lr", "points_per_crop", "step_s"]  # loss: mean since the last row


class Backbone(nn.Module):
    """Encoder + decoder as one module (one DDP wrapper): batch -> logits [B,M]."""

    def __init__(self, encoder: nets.Encoder, decoder: nets.Decoder):
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder

    def forward(self, points, crop_index, crop_lo, crop_hi, queries):
        latents = self.encoder(points, crop_index, crop_lo, crop_hi)
        return self.decoder(latents, crop_lo, crop_hi, queries)


def get_backbone(seed: int) -> Backbone:
    """Freshly initialised backbone (torch default init, seeded)."""
    torch.manual_seed(seed)
    return Backbone(nets.Encoder(), nets.Decoder())


def bce_loss(logits: torch.Tensor, occ: torch.Tensor) -> torch.Tensor:
    return F.binary_cross_entropy_with_logits(logits.float(), occ)


def _forward(model, batch):
    return model(batch["points"], batch["crop_index"], batch["crop_lo"], batch["crop_hi"], batch["queries"])


def train_step(model, optimizer, batch, rt: common.Runtime, grad_clip: float | None) -> float:
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with rt.autocast():
        logits = _forward(model, batch)
    loss = bce_loss(logits, batch["occ"])
    loss.backward()
    if grad_clip:
        nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return float(loss.item())


@torch.no_grad()
def validate(model: Backbone, valset: CropSet, rt: common.Runtime, thresholds: list[float],
             batch_size: int = 16, max_crops: int | None = None) -> dict:
    """BCE on all queries and IoU on the uniform queries at each threshold (pooled and per crop)."""
    model.eval()
    n = len(valset) if max_crops is None else min(len(valset), max_crops)
    n_uniform = valset.cfg.n_uniform
    counts = np.zeros((len(thresholds), 3))
    per_crop = []
    bce_sum = 0.0
    for a in range(0, n, batch_size):
        batch = valset.batch(range(a, min(n, a + batch_size)), rng=None, device=rt.device)
        with rt.autocast():
            logits = _forward(model, batch).float()
        bce_sum += float(F.binary_cross_entropy_with_logits(logits, batch["occ"], reduction="sum"))
        lu, ou = logits[:, :n_uniform], batch["occ"][:, :n_uniform]
        counts += common.iou_counts(lu, ou, thresholds)
        for b in range(len(lu)):
            per_crop.append(common.iou_counts(lu[b], ou[b], thresholds))
    out = {"val_crops": n, "val_bce": bce_sum / max(1, n * valset.cfg.n_queries)}
    per_crop = np.stack(per_crop) if per_crop else np.zeros((0, len(thresholds), 3))
    for i, t in enumerate(thresholds):
        has = per_crop[:, i, 1] > 0   # crops with an occupied label or prediction at this threshold
        out[f"iou@{t:g}"] = counts[i, 0] / max(1.0, counts[i, 1])
        out[f"miou@{t:g}"] = float(np.mean(per_crop[has, i, 0] / per_crop[has, i, 1])) if has.any() else 0.0
    best = max(thresholds, key=lambda t: out[f"iou@{t:g}"])
    out["tau_occ"] = best
    out["iou_best"] = out[f"iou@{best:g}"]
    out["occ_fraction"] = float(valset.batch(range(min(n, 64)))["occ"][:, :n_uniform].mean()) if n else 0.0
    return out


def _lr_at(step: int, lr: float, warmup: int, milestones=()) -> float:
    """Linear warm-up to `lr`, then the lr of the last milestone [step, lr] reached (step-wise decay)."""
    for at, value in sorted((int(a), float(v)) for a, v in milestones):
        if step >= at:
            lr = value
    return lr * min(1.0, (step + 1) / max(1, warmup))


def _resume_path(cfg: dict, out_dir: Path, explicit: str | None) -> Path:
    if explicit:
        return Path(explicit)
    last = out_dir / "last.pt"
    if last.exists():
        return last
    shipped = Path(cfg.get("ship", {}).get("checkpoint", ""))
    if shipped.is_file():
        return shipped
    raise FileNotFoundError(f"--resume: neither {last} nor the shipped checkpoint {shipped} exists")


def save(path: Path, model: Backbone, optimizer, state: dict) -> None:
    nets.save_backbone(path, model.encoder, model.decoder, optimizer=optimizer.state_dict(),
                       it=state["step"], loss_val_best=state.get("best_iou", 0.0), train_state=state)


def train(cfg: dict, minutes: float | None = None, resume: bool = False, resume_from: str | None = None,
          max_steps: int | None = None, out_dir: str | None = None, progress: bool = True) -> dict:
    """Run stage 1 until max_steps or the time budget; returns the final training state."""
    tc = cfg["train"]
    data = get_data_config(cfg)
    rt = common.get_runtime(cfg.get("threads"), cfg.get("amp", "auto"), cfg.get("device", "auto"))
    if progress and rt.is_main:
        print(f"device {rt.device}, autocast {rt.amp_dtype or 'off (fp32)'}")
    out = Path(out_dir or cfg.get("out_dir", "runs/backbone"))
    max_steps = max_steps if max_steps is not None else tc.get("max_steps")
    seed = int(cfg.get("seed", 0))
    rng = np.random.default_rng([seed, rt.rank])

    model = get_backbone(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=float(tc["lr"]))
    state = {"step": 0, "crops_seen": 0, "wall_s": 0.0, "best_iou": 0.0, "tau_occ": None, "sessions": 0}
    if resume:
        path = _resume_path(cfg, out, resume_from)
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        enc, dec = nets.load_backbone(path)
        model = Backbone(enc, dec)
        optimizer = torch.optim.Adam(model.parameters(), lr=float(tc["lr"]))
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        state.update(ckpt.get("train_state", {"step": int(ckpt.get("it", 0))}))
        if rt.is_main and "rng" in state:
            common.set_rng_state(rng, state["rng"])
        print(f"resumed from {path} at step {state['step']}")
        labels = float(state.get("label_dilate_m", 0.0))
        if labels != data.crops.label_dilate_m:   # a fine-tune on other labels: its validations are not comparable
            print(f"labels change (label_dilate_m {labels:g} -> {data.crops.label_dilate_m:g}): best validation reset")
            state.update(best_iou=0.0, best_step=None, tau_occ=None, finetuned_from={"checkpoint": str(path), "step": state["step"],
                                                                     "label_dilate_m": labels})
    state["label_dilate_m"] = data.crops.label_dilate_m
    state["sessions"] = state.get("sessions", 0) + 1
    model.to(rt.device)
    common.optimizer_to(optimizer, rt.device)
    ddp = model
    if rt.distributed:
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[rt.device.index] if rt.device.type == "cuda" else None)

    trainset = CropSet(data.split_dir(tc.get("train_split", "train")), data.crops, tc.get("max_crops_in_memory"))
    if len(trainset) == 0:
        raise RuntimeError(f"no training crops in {trainset.folder}: run tools.train.make_data first")
    valset = CropSet(data.split_dir(tc.get("val_split", "val")), data.crops) if rt.is_main else None
    thresholds = [float(t) for t in tc.get("thresholds", [0.1, 0.2, 0.3, 0.4, 0.5])]
    log = common.CsvLog(out / "train.csv", TRAIN_FIELDS) if rt.is_main else None
    vlog = None
    budget = common.Budget(minutes, reserve_s=float(tc.get("reserve_s", 30.0)))
    wall0 = state["wall_s"]
    bs = int(tc["batch_size"])

    def run_val():
        if not (rt.is_main and valset is not None and len(valset)):
            return None
        nonlocal vlog
        res = validate(model, valset, rt, thresholds, int(tc.get("val_batch_size", 16)), tc.get("val_max_crops"))
        if vlog is None:
            vlog = common.CsvLog(out / "val.csv", ["step", "crops_seen", "wall_s"] + list(res))
        vlog.write(step=state["step"], crops_seen=state["crops_seen"], wall_s=state["wall_s"], **res)
        state["last_val"], state["last_val_step"] = res, state["step"]   # before best.pt: its own validation
        if res["iou_best"] > state["best_iou"]:
            state["best_iou"], state["tau_occ"] = res["iou_best"], res["tau_occ"]
            state["best_step"] = state["step"]
            save(out / "best.pt", model, optimizer, common.with_rng(state, rng))
        common.plot_curves(out / "train.csv", out / "val.csv", out / "curves.png", "loss",
                           ["iou_best", "iou@0.5", "miou@0.5", "val_bce"], "backbone (stage 1)")
        return res

    from tqdm import tqdm

    bar = tqdm(total=max_steps, initial=state["step"], disable=not (progress and rt.is_main),
               desc="backbone", unit="step", mininterval=5.0)
    import time

    window = []   # losses since the last log row (the row holds their mean)
    while True:
        stop = budget.exhausted() or (max_steps is not None and state["step"] >= max_steps)
        if common.agree_stop(rt, stop):
            break
        step = state["step"]
        for g in optimizer.param_groups:
            g["lr"] = _lr_at(step, float(tc["lr"]), int(tc.get("warmup_steps", 0)), tc.get("lr_milestones") or ())
        ids = rng.integers(0, len(trainset), size=bs)
        batch = trainset.batch(ids, rng, rt.device)
        t0 = time.perf_counter()
        loss = train_step(ddp, optimizer, batch, rt, tc.get("grad_clip"))
        if not math.isfinite(loss):
            raise FloatingPointError(f"loss is {loss} at step {step}")
        dt = time.perf_counter() - t0
        state["step"] += 1
        state["crops_seen"] += bs * rt.world_size
        state["wall_s"] = wall0 + budget.elapsed_s
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", crops=len(trainset))
        window.append(loss)
        if log is not None and (state["step"] % int(tc.get("log_every", 10)) == 0 or state["step"] == 1):
            log.write(step=state["step"], crops_seen=state["crops_seen"], wall_s=state["wall_s"],
                      loss=float(np.mean(window)), lr=optimizer.param_groups[0]["lr"],
                      points_per_crop=len(batch["points"]) / bs, step_s=dt)
            window.clear()
        if state["step"] % int(tc.get("val_every", 250)) == 0:
            run_val()
        if rt.is_main and state["step"] % int(tc.get("ckpt_every", 250)) == 0:
            save(out / "last.pt", model, optimizer, common.with_rng(state, rng))
        if state["step"] % int(tc.get("refresh_every", 500)) == 0:
            trainset.refresh()
    bar.close()
    state["wall_s"] = wall0 + budget.elapsed_s
    if rt.is_main:
        if state.get("last_val_step") != state["step"]:
            run_val()
        save(out / "last.pt", model, optimizer, common.with_rng(state, rng))
        print(f"backbone: step {state['step']}, {state['crops_seen']} crops, {state['wall_s'] / 60:.1f} min total, "
              f"best val IoU {state['best_iou']:.4f} at tau {state['tau_occ']} -> {out}")
    common.shutdown(rt)
    return state


if __name__ == "__main__":
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def main(config: Path = typer.Option(..., help="stage config (YAML)"),
             minutes: float = typer.Option(None, help="wall-clock budget; stops cleanly with a checkpoint"),
             resume: bool = typer.Option(False, help="continue from out_dir/last.pt (else the shipped checkpoint)"),
             resume_from: str = typer.Option(None, "--from", help="checkpoint to resume from"),
             steps: int = typer.Option(None, help="stop at this global step"),
             out_dir: str = typer.Option(None, help="override the config's out_dir")):
        """Train the backbone (stage 1)."""
        train(common.load_config(config), minutes, resume, resume_from, steps, out_dir)

    app()
