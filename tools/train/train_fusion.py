"""Stage 2: train the fusion net on sequences of 8 scans, frozen backbone, L = L_fea + L_rec.

    python -m tools.train.train_fusion --config tools/train/configs/fusion.yaml --minutes 10 [--resume]

Per crop of a fusion shard: z_s = encoder(points of scan s) for the scans that update the voxel
(N_v of them, 1..8), prediction z_hat = fusion(sum_s z_s / N_v), target z* = encoder(all those
points accumulated). L_fea = mean |z* - z_hat| and L_rec = mean |g(p, z*) - g(p, z_hat)| over the
crop's query points p (both L1 with mean reduction, as the reference trainer). The fusion net
starts as the identity (centre tap = I, zero bias; exact because latents end in a ReLU and are
>= 0), i.e. as plain averaging, so training can only start from the paper's baseline.
Validation (held-out scenes): both losses and the occupancy IoU of z_hat, of plain averaging
and of z* against the scene's solid test, at the backbone's tau_occ.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tools.export import nets_torch as nets
from tools.train import common
from tools.train.data import MAX_SCANS, CropSet
from tools.train.make_data import get_data_config

TRAIN_FIELDS = ["step", "crops_seen", "wall_s", "loss", "l_fea", "l_rec", "lr", "scans_per_crop", "step_s"]


def identity_fusion() -> nets.FusionNet:
    """FusionNet that returns its input for non-negative latents (plain averaging)."""
    f = nets.FusionNet()
    with torch.no_grad():
        for conv in (f.conv3d0, f.conv3d1):
            conv.weight.zero_()
            conv.bias.zero_()
            conv.weight[:, :, 1, 1, 1] = torch.eye(128)
    return f


def sequence_latents(encoder: nets.Encoder, batch: dict, unobserved_weight: float = 1.0
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mean of per-scan latents [B,...], target latents of the accumulated scans [B,...], N_v [B]).

    unobserved_weight < 1: the runtime's evidence-weighted mean (EdgeConfig.latent_unobserved_weight,
    the same nbx_edge.neural_map.latent_cell_weights per scan); 1.0: the plain mean."""
    B = batch["crop_lo"].shape[0]
    pairs, pair_index = torch.unique(batch["scan_index"], return_inverse=True)
    pair_crop = torch.div(pairs, MAX_SCANS, rounding_mode="floor")
    P = len(pairs)
    lo = torch.cat([batch["crop_lo"][pair_crop], batch["crop_lo"]])
    hi = torch.cat([batch["crop_hi"][pair_crop], batch["crop_hi"]])
    pts = torch.cat([batch["points"], batch["points"]])
    idx = torch.cat([pair_index, P + batch["crop_index"]])
    z = encoder(pts, idx, lo, hi).float()
    z_scan, z_acc = z[:P], z[P:]
    count = torch.bincount(pair_crop, minlength=B).float()
    if unobserved_weight >= 1.0:
        z_sum = torch.zeros_like(z_acc).index_add_(0, pair_crop, z_scan)
        return z_sum / count.clamp(min=1)[:, None, None, None, None], z_acc, count
    from nbx_edge.neural_map import latent_cell_weights

    w = torch.from_numpy(latent_cell_weights(
        batch["points"].detach().cpu().float().numpy(), pair_index.cpu().numpy(), lo[:P].cpu().float().numpy(),
        hi[:P].cpu().float().numpy(), P, np.float32(unobserved_weight))).to(z_scan.device)
    z_sum = torch.zeros_like(z_acc).index_add_(0, pair_crop, z_scan * w[:, None])
    w_sum = torch.zeros((B, *w.shape[1:]), dtype=w.dtype, device=w.device).index_add_(0, pair_crop, w)
    return z_sum / w_sum.clamp(min=1e-6)[:, None], z_acc, count


def fusion_losses(fusion, decoder, z_mean, z_acc, batch, rt: common.Runtime) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(L_fea, L_rec, z_hat); the target logits carry no gradient."""
    with rt.autocast():
        z_hat = fusion(z_mean).float()
        with torch.no_grad():
            target = decoder(z_acc, batch["crop_lo"], batch["crop_hi"], batch["queries"]).float()
        pred = decoder(z_hat, batch["crop_lo"], batch["crop_hi"], batch["queries"]).float()
    return F.l1_loss(z_hat, z_acc), F.l1_loss(pred, target), z_hat


@torch.no_grad()
def validate(fusion, encoder, decoder, valset: CropSet, rt: common.Runtime, tau_occ: float,
             batch_size: int = 8, max_crops: int | None = None, unobserved_weight: float = 1.0) -> dict:
    fusion.eval()
    n = len(valset) if max_crops is None else min(len(valset), max_crops)
    nu = valset.cfg.n_uniform
    sums = {k: 0.0 for k in ("l_fea", "l_rec", "l_fea_mean", "l_rec_mean")}
    counts = {k: np.zeros(3) for k in ("fused", "mean", "accumulated")}
    for a in range(0, n, batch_size):
        batch = valset.batch(range(a, min(n, a + batch_size)), rng=None, device=rt.device)
        with rt.autocast():
            z_mean, z_acc, _ = sequence_latents(encoder, batch, unobserved_weight)
        l_fea, l_rec, z_hat = fusion_losses(fusion, decoder, z_mean, z_acc, batch, rt)
        l_fea_m, l_rec_m, _ = fusion_losses(nn.Identity(), decoder, z_mean, z_acc, batch, rt)
        w = len(batch["crop_lo"])
        for k, v in zip(sums, (l_fea, l_rec, l_fea_m, l_rec_m)):
            sums[k] += float(v) * w
        q = batch["queries"][:, :nu]
        for name, z in (("fused", z_hat), ("mean", z_mean), ("accumulated", z_acc)):
            with rt.autocast():
                logits = decoder(z, batch["crop_lo"], batch["crop_hi"], q).float()
            counts[name] += common.iou_counts(logits, batch["occ"][:, :nu], [tau_occ])[0]
    out = {k: v / max(1, n) for k, v in sums.items()}
    out["val_crops"] = n
    for name, c in counts.items():
        out[f"iou_{name}"] = c[0] / max(1.0, c[1])
    return out


def _backbone_path(cfg: dict) -> Path:
    for p in cfg.get("backbone_checkpoints", []):
        if Path(p).is_file():
            return Path(p)
    raise FileNotFoundError(f"no backbone checkpoint among {cfg.get('backbone_checkpoints')}: train stage 1 first")


def save(path: Path, fusion, optimizer, state: dict, with_optimizer: bool = True) -> None:
    extra = {"optimizer": optimizer.state_dict()} if with_optimizer else {}
    nets.save_fusion(path, fusion, it=state["step"], loss_val_best=state.get("best_l_rec", 0.0),
                     train_state=state, **extra)


def train(cfg: dict, minutes: float | None = None, resume: bool = False, resume_from: str | None = None,
          max_steps: int | None = None, out_dir: str | None = None, progress: bool = True) -> dict:
    """Run stage 2 until max_steps or the time budget; returns the final training state."""
    tc = cfg["train"]
    data = get_data_config(cfg)
    rt = common.get_runtime(cfg.get("threads"), cfg.get("amp", "auto"), cfg.get("device", "auto"))
    if progress and rt.is_main:
        print(f"device {rt.device}, autocast {rt.amp_dtype or 'off (fp32)'}")
    out = Path(out_dir or cfg.get("out_dir", "runs/fusion"))
    max_steps = max_steps if max_steps is not None else tc.get("max_steps")
    seed = int(cfg.get("seed", 0))
    rng = np.random.default_rng([seed, rt.rank])
    torch.manual_seed(seed)

    bb_path = _backbone_path(cfg)
    encoder, decoder = nets.load_backbone(bb_path)
    bb_state = torch.load(bb_path, map_location="cpu", weights_only=False).get("train_state", {})
    tau_occ = float(cfg.get("tau_occ") or bb_state.get("tau_occ") or 0.5)
    for p in list(encoder.parameters()) + list(decoder.parameters()):
        p.requires_grad_(False)
    encoder.to(rt.device).eval()
    decoder.to(rt.device).eval()

    fusion = identity_fusion()
    optimizer = torch.optim.Adam(fusion.parameters(), lr=float(tc["lr"]))
    state = {"step": 0, "crops_seen": 0, "wall_s": 0.0, "best_l_rec": math.inf, "sessions": 0}
    if resume:
        path = Path(resume_from) if resume_from else out / "last.pt"
        if not path.is_file():
            shipped = Path(cfg.get("ship", {}).get("checkpoint", ""))
            if not shipped.is_file():
                raise FileNotFoundError(f"--resume: neither {path} nor the shipped checkpoint {shipped} exists")
            path = shipped
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        fusion = nets.load_fusion(path)
        optimizer = torch.optim.Adam(fusion.parameters(), lr=float(tc["lr"]))
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        state.update(ckpt.get("train_state", {"step": int(ckpt.get("it", 0))}))
        if "rng" in state and rt.is_main:
            common.set_rng_state(rng, state["rng"])
        print(f"resumed fusion from {path} at step {state['step']}")
    state["sessions"] = state.get("sessions", 0) + 1
    state["backbone"] = str(bb_path)
    state["tau_occ"] = tau_occ
    fusion.to(rt.device)
    common.optimizer_to(optimizer, rt.device)
    ddp = fusion
    if rt.distributed:
        ddp = nn.parallel.DistributedDataParallel(fusion, device_ids=[rt.device.index] if rt.device.type == "cuda" else None)

    trainset = CropSet(data.split_dir(tc.get("train_split", "fusion_train")), data.crops, tc.get("max_crops_in_memory"))
    if len(trainset) == 0:
        raise RuntimeError(f"no fusion crops in {trainset.folder}: run tools.train.make_data first")
    valset = CropSet(data.split_dir(tc.get("val_split", "fusion_val")), data.crops) if rt.is_main else None
    log = common.CsvLog(out / "train.csv", TRAIN_FIELDS) if rt.is_main else None
    vlog = None
    budget = common.Budget(minutes, reserve_s=float(tc.get("reserve_s", 30.0)))
    wall0 = state["wall_s"]
    bs = int(tc["batch_size"])

    def run_val():
        nonlocal vlog
        if not (rt.is_main and valset is not None and len(valset)):
            return None
        res = validate(fusion, encoder, decoder, valset, rt, tau_occ, int(tc.get("val_batch_size", 8)),
                       tc.get("val_max_crops"), float(tc.get("latent_unobserved_weight", 1.0)))
        if vlog is None:
            vlog = common.CsvLog(out / "val.csv", ["step", "crops_seen", "wall_s"] + list(res))
        vlog.write(step=state["step"], crops_seen=state["crops_seen"], wall_s=state["wall_s"], **res)
        state["last_val"], state["last_val_step"] = res, state["step"]   # before best.pt: its own validation
        if res["l_rec"] < state["best_l_rec"]:
            state["best_l_rec"], state["best_step"] = res["l_rec"], state["step"]
            save(out / "best.pt", fusion, optimizer, common.with_rng(state, rng))
        common.plot_curves(out / "train.csv", out / "val.csv", out / "curves.png", "loss",
                           ["l_rec", "l_rec_mean", "l_fea", "l_fea_mean"], "fusion (stage 2)")
        return res

    if rt.is_main and state["step"] == 0:
        run_val()   # step 0 = plain averaging, the baseline
    from tqdm import tqdm

    bar = tqdm(total=max_steps, initial=state["step"], disable=not (progress and rt.is_main),
               desc="fusion", unit="step", mininterval=5.0)
    window = []   # losses since the last log row (the row holds their mean)
    while True:
        stop = budget.exhausted() or (max_steps is not None and state["step"] >= max_steps)
        if common.agree_stop(rt, stop):
            break
        ids = rng.integers(0, len(trainset), size=bs)
        batch = trainset.batch(ids, rng, rt.device)
        t0 = time.perf_counter()
        with torch.no_grad(), rt.autocast():
            z_mean, z_acc, count = sequence_latents(encoder, batch, float(tc.get("latent_unobserved_weight", 1.0)))
        ddp.train()
        optimizer.zero_grad(set_to_none=True)
        l_fea, l_rec, _ = fusion_losses(ddp, decoder, z_mean, z_acc, batch, rt)
        loss = l_fea + l_rec
        loss.backward()
        if tc.get("grad_clip"):
            nn.utils.clip_grad_norm_(fusion.parameters(), float(tc["grad_clip"]))
        optimizer.step()
        lv = float(loss.item())
        if not math.isfinite(lv):
            raise FloatingPointError(f"fusion loss is {lv} at step {state['step']}")
        state["step"] += 1
        state["crops_seen"] += bs * rt.world_size
        state["wall_s"] = wall0 + budget.elapsed_s
        bar.update(1)
        bar.set_postfix(loss=f"{lv:.4f}")
        window.append((lv, float(l_fea.detach()), float(l_rec.detach())))
        if log is not None and (state["step"] % int(tc.get("log_every", 10)) == 0 or state["step"] == 1):
            m = np.mean(window, axis=0)
            log.write(step=state["step"], crops_seen=state["crops_seen"], wall_s=state["wall_s"], loss=float(m[0]),
                      l_fea=float(m[1]), l_rec=float(m[2]), lr=optimizer.param_groups[0]["lr"],
                      scans_per_crop=float(count.mean()), step_s=time.perf_counter() - t0)
            window.clear()
        if state["step"] % int(tc.get("val_every", 100)) == 0:
            run_val()
        if rt.is_main and state["step"] % int(tc.get("ckpt_every", 100)) == 0:
            save(out / "last.pt", fusion, optimizer, common.with_rng(state, rng))
        if state["step"] % int(tc.get("refresh_every", 200)) == 0:
            trainset.refresh()
    bar.close()
    state["wall_s"] = wall0 + budget.elapsed_s
    if rt.is_main:
        if state.get("last_val_step") != state["step"]:
            run_val()
        save(out / "last.pt", fusion, optimizer, common.with_rng(state, rng))
        print(f"fusion: step {state['step']}, {state['crops_seen']} crops, {state['wall_s'] / 60:.1f} min total, "
              f"best val L_rec {state['best_l_rec']:.4f} -> {out}")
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
        """Train the fusion net (stage 2)."""
        train(common.load_config(config), minutes, resume, resume_from, steps, out_dir)

    app()
