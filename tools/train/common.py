"""What both training stages share: config, device / DDP setup, time budget, logs and plots (torch).

DDP: started by ``torchrun --nproc_per_node=K`` (env WORLD_SIZE > 1), one process per GPU with
NCCL (gloo on CPU). Every rank draws its own batches (seed + rank); rank 0 validates, logs and
writes checkpoints. A single process (plain ``python -m ...``) needs no env at all.
"""

from __future__ import annotations

import csv
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml


def load_config(path: str | Path) -> dict:
    """A stage's YAML config as a dict (clear error when missing or not a mapping)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config not found: {path}")
    cfg = yaml.safe_load(path.read_text())
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(cfg).__name__}")
    return cfg


@dataclass
class Runtime:
    """Where this process runs: device, rank, world size, autocast dtype."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    amp_dtype: torch.dtype | None = torch.bfloat16

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def autocast(self):
        if self.amp_dtype is None:
            return torch.autocast(self.device.type, enabled=False)
        return torch.autocast(self.device.type, dtype=self.amp_dtype)


AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "none": None}


def fast_bf16(dev: torch.device) -> bool:
    """Whether bf16 autocast runs natively on dev: a CUDA GPU with bf16, or a CPU whose oneDNN has bf16
    kernels (AVX-512 / AMX). Elsewhere torch emulates it: on a 2-core AVX2 EPYC a backbone step took
    55 s under bf16 against 1.3 s in fp32 (`python -m tools.train.profile_step`)."""
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def amp_dtype_for(amp: str, dev: torch.device) -> torch.dtype | None:
    """Autocast dtype of a config's `amp`: bf16 | fp16 | none, or auto (bf16 where `fast_bf16`, else none)."""
    if amp == "auto":
        return torch.bfloat16 if fast_bf16(dev) else None
    if amp not in AMP_DTYPES:
        raise ValueError(f"amp must be auto, {', '.join(AMP_DTYPES)}; got {amp!r}")
    return AMP_DTYPES[amp]


def get_runtime(threads: int | None = None, amp: str = "auto", device: str = "auto") -> Runtime:
    """Device / DDP setup from the environment torchrun sets (WORLD_SIZE, RANK, LOCAL_RANK); amp as
    `amp_dtype_for`."""
    if threads:
        torch.set_num_threads(int(threads))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(f"cuda:{local}" if device == "cuda" else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1:
        if not torch.distributed.is_available():
            raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return Runtime(dev, rank, world, amp_dtype_for(amp, dev))


def shutdown(rt: Runtime) -> None:
    if rt.distributed and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


class Budget:
    """Wall-clock budget (minutes, None = unlimited) and SIGTERM/SIGINT -> stop after this step."""

    def __init__(self, minutes: float | None, reserve_s: float = 0.0):
        self.t0 = time.monotonic()
        self.limit_s = None if minutes is None else max(0.0, minutes * 60.0 - reserve_s)
        self.stop_requested = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                signal.signal(sig, self._request)
            except ValueError:  # not the main thread
                pass

    def _request(self, *_):
        self.stop_requested = True

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def exhausted(self) -> bool:
        return self.stop_requested or (self.limit_s is not None and self.elapsed_s >= self.limit_s)


def agree_stop(rt: Runtime, stop: bool) -> bool:
    """All ranks stop together (any rank's budget or signal stops everyone)."""
    if not rt.distributed:
        return stop
    t = torch.tensor([1.0 if stop else 0.0], device=rt.device)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item() > 0)


class CsvLog:
    """Append-only CSV with a fixed header (resuming keeps appending to the same file)."""

    def __init__(self, path: Path, fields: list[str]):
        self.path = Path(path)
        self.fields = fields
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(fields)

    def write(self, **row) -> None:
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self.fields])

    def read(self) -> list[dict]:
        with self.path.open() as f:
            return list(csv.DictReader(f))


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def rng_state(rng: np.random.Generator) -> dict:
    return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}


def with_rng(state: dict, rng) -> dict:
    """The training state plus the sampling RNG's state, as saved in checkpoints."""
    return {**state, "rng": rng_state(rng)}


def set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state["numpy"]
    torch.set_rng_state(state["torch"])


def optimizer_to(optimizer: torch.optim.Optimizer, device: torch.device) -> None:
    """Move a loaded optimizer state onto the device of the parameters."""
    for st in optimizer.state.values():
        for k, v in st.items():
            if torch.is_tensor(v) and k != "step":
                st[k] = v.to(device)


def plot_curves(train_csv: Path, val_csv: Path, out_png: Path, train_key: str, val_keys: list[str],
                title: str) -> None:
    """Training loss (left) and validation metrics (right) against step, to PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    tr = CsvLog(train_csv, []).read() if Path(train_csv).exists() else []
    if tr:
        steps = np.array([float(r["step"]) for r in tr])
        loss = np.array([float(r[train_key]) for r in tr])
        a.plot(steps, loss, lw=0.5, alpha=0.4, label=train_key)
        k = max(1, len(loss) // 50)
        if len(loss) > k:
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            a.plot(steps[k - 1:], smooth, lw=1.5, label=f"{train_key} (mean of {k})")
        a.set_yscale("log")
    a.set_xlabel("step")
    a.set_title("training loss")
    if tr:
        a.legend()
    va = CsvLog(val_csv, []).read() if Path(val_csv).exists() else []
    if va:
        steps = [float(r["step"]) for r in va]
        for key in val_keys:
            if key in va[0]:
                b.plot(steps, [float(r[key]) for r in va], marker="o", ms=3, label=key)
    b.set_xlabel("step")
    b.set_title("validation")
    b.grid(alpha=0.3)
    if va:
        b.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def iou_counts(logits: torch.Tensor, occ: torch.Tensor, thresholds: list[float]) -> np.ndarray:
    """[T,3] (intersection, union, predicted occupied) counts at probability thresholds."""
    p = torch.sigmoid(logits.float())
    occ = occ > 0.5
    out = np.zeros((len(thresholds), 3))
    for i, t in enumerate(thresholds):
        pred = p >= t
        out[i] = [(pred & occ).sum().item(), (pred | occ).sum().item(), pred.sum().item()]
    return out
