"""NeuralBlox nets in torch, bit-compatible with the official checkpoints (offline only).

Conventions (../shared/golden/README.md, ../shared/docs/architecture.md §4):
- world = network frame (y-up, metres); positional encoding on world coords modulo 2 cm;
- inside a crop: pn = (p - lo) / (hi - lo) over the input volume, encoder cell
  int(pn * 24) flattened as ix + 24 * (iy + 24 * iz); feature volumes are [C, z, y, x];
- decoder samples trilinearly at pn * 23 (align_corners=True, border padding).

State-dict layout of the backbone checkpoint: `encoder.*` (PointNet + U-Net encoders, and also the
U-Net decoder path `encoder.unet3d.decoders.*` / `encoder.unet3d.final_conv.*`), `decoder.*` (MLP).
`Decoder` here owns the U-Net decoder path, so its keys are remapped on load/save.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

UNIT_SIZE_M = 0.02      # positional-encoding lattice (global, world coordinates)
N_FREQ = 10             # sin/cos at 2^l * pi, l = 0..9 -> 60 features
GRID = 24               # encoder cells per axis
N_CELLS = GRID ** 3
POOL_STRIDE = N_CELLS + 1   # per-crop stride of the pooling index: the reference's cell 24^3 (a point
                            # with pn_x == 1 in the last z/y row) is its own pooling cell, dropped from the grid
C_DIM = 32
HIDDEN = 32
LATENT_SHAPE = (128, 6, 6, 6)
N_BLOCKS = 5
FREQS = [float(2.0 ** l * math.pi) for l in range(N_FREQ)]


def positional_encoding(p_world: torch.Tensor) -> torch.Tensor:
    """[..., 3] world points (network frame, metres) -> [..., 60] sin/cos features (float32).

    Column 6l + a is sin(2^l pi q_a), 6l + 3 + a is cos, with q = 2 * (p mod 2 cm) / 2 cm - 1.
    """
    p = torch.remainder(p_world.float(), UNIT_SIZE_M) / UNIT_SIZE_M
    p = 2.0 * p - 1.0
    out = []
    for freq in FREQS:
        out.append(torch.sin(freq * p))
        out.append(torch.cos(freq * p))
    return torch.cat(out, dim=-1)


def normalize_coord(p: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """pn = (p - lo) / (hi - lo) per axis (float32), broadcasting lo/hi against p."""
    return (p - lo) / (hi - lo)


def cell_index(pn: torch.Tensor) -> torch.Tensor:
    """[N,3] normalised coords -> [N] long cell index ix + 24 (iy + 24 iz), like the reference
    (truncation, no per-axis clamp; only values > 24^3 are clamped to 24^3)."""
    x = (pn * GRID).long()
    index = x[:, 0] + GRID * (x[:, 1] + GRID * x[:, 2])
    return index.clamp(max=N_CELLS)


class ResnetBlockFC(nn.Module):
    """x_s + fc_1(relu(fc_0(relu(x)))), shortcut linear (no bias) when size_in != size_out."""

    def __init__(self, size_in: int, size_out: int | None = None, size_h: int | None = None):
        super().__init__()
        size_out = size_in if size_out is None else size_out
        size_h = min(size_in, size_out) if size_h is None else size_h
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        x_s = x if self.shortcut is None else self.shortcut(x)
        return x_s + dx


class SingleConv(nn.Module):
    """Layer order 'gcr': GroupNorm(8, in) -> Conv3d 3^3 pad 1, no bias -> ReLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.groupnorm = nn.GroupNorm(8 if c_in >= 8 else 1, c_in, eps=1e-5)
        self.conv = nn.Conv3d(c_in, c_out, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv(self.groupnorm(x)))


class DoubleConv(nn.Module):
    def __init__(self, c_in: int, c_mid: int, c_out: int):
        super().__init__()
        self.SingleConv1 = SingleConv(c_in, c_mid)
        self.SingleConv2 = SingleConv(c_mid, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.SingleConv2(self.SingleConv1(x))


class _UNetStage(nn.Module):
    """Holds `basic_module` under the official key name."""

    def __init__(self, c_in: int, c_mid: int, c_out: int):
        super().__init__()
        self.basic_module = DoubleConv(c_in, c_mid, c_out)


class _UNetEncoders(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoders = nn.ModuleList([_UNetStage(32, 32, 32), _UNetStage(32, 32, 64),
                                       _UNetStage(64, 64, 128)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, enc in enumerate(self.encoders):
            if i > 0:
                x = F.max_pool3d(x, 2)
            x = enc.basic_module(x)
        return x


class _UNetDecoders(nn.Module):
    def __init__(self):
        super().__init__()
        self.decoders = nn.ModuleList([_UNetStage(128, 64, 64), _UNetStage(64, 32, 32)])
        self.final_conv = nn.Conv3d(32, 32, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for dec in self.decoders:
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = dec.basic_module(x)
        return self.final_conv(x)


class Encoder(nn.Module):
    """PointNet (local max pooling per cell) -> scatter-mean into 24^3 -> U-Net encoder path.

    Keys as in the official checkpoint under `encoder.` (`fc_pos`, `blocks`, `fc_c`, `unet3d.encoders`).
    """

    def __init__(self):
        super().__init__()
        self.fc_pos = nn.Linear(60, 2 * HIDDEN)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * HIDDEN, HIDDEN) for _ in range(N_BLOCKS)])
        self.fc_c = nn.Linear(HIDDEN, C_DIM)
        self.unet3d = _UNetEncoders()

    @staticmethod
    def point_cells(points: torch.Tensor, crop_index: torch.Tensor, crop_lo: torch.Tensor,
                    crop_hi: torch.Tensor) -> torch.Tensor:
        """[N] per-crop cell index (0..24^3) of each point, exactly as the reference."""
        pn = normalize_coord(points, crop_lo[crop_index], crop_hi[crop_index])
        return cell_index(pn)

    def point_features(self, pe: torch.Tensor, pool_index: torch.Tensor, n_pool: int) -> torch.Tensor:
        """PointNet: [N,60] pos-enc, [N] pooling cell (0..n_pool-1) -> [N,32] point features."""
        net = self.blocks[0](self.fc_pos(pe))
        idx = pool_index[:, None].expand(-1, net.shape[1])
        for block in self.blocks[1:]:
            pooled = net.new_zeros(n_pool, net.shape[1]).scatter_reduce(
                0, idx, net, reduce="amax", include_self=False)
            net = block(torch.cat([net, pooled.gather(0, idx)], dim=1))
        return self.fc_c(net)

    def feature_grid(self, feat: torch.Tensor, pool_index: torch.Tensor, n_crops: int) -> torch.Tensor:
        """Scatter-mean [N,32] point features into [B,32,24,24,24] ([C,z,y,x]); empty cells 0."""
        n_pool = n_crops * POOL_STRIDE
        idx = pool_index[:, None].expand(-1, feat.shape[1])
        total = feat.new_zeros(n_pool, feat.shape[1]).scatter_add(0, idx, feat)
        count = feat.new_zeros(n_pool).scatter_add(0, pool_index, torch.ones_like(pool_index, dtype=feat.dtype))
        grid = total / count.clamp(min=1)[:, None]
        grid = grid.view(n_crops, POOL_STRIDE, feat.shape[1])[:, :N_CELLS]
        return grid.reshape(n_crops, GRID, GRID, GRID, feat.shape[1]).permute(0, 4, 1, 2, 3).contiguous()

    def forward(self, points: torch.Tensor, crop_index: torch.Tensor, crop_lo: torch.Tensor,
                crop_hi: torch.Tensor) -> torch.Tensor:
        """points [N,3] world (network frame), crop_index [N] long, crop_lo/hi [B,3] input volumes
        -> latents [B,128,6,6,6]."""
        n_crops = crop_lo.shape[0]
        cells = self.point_cells(points, crop_index, crop_lo, crop_hi)
        pool_index = crop_index * POOL_STRIDE + cells
        feat = self.point_features(positional_encoding(points), pool_index, n_crops * POOL_STRIDE)
        return self.unet3d(self.feature_grid(feat, pool_index, n_crops))


class Decoder(nn.Module):
    """U-Net decoder path (official keys `encoder.unet3d.decoders/final_conv`) + point MLP (`decoder.*`)."""

    def __init__(self):
        super().__init__()
        self.fc_p = nn.Linear(60, HIDDEN)
        self.fc_c = nn.ModuleList([nn.Linear(C_DIM, HIDDEN) for _ in range(N_BLOCKS)])
        self.blocks = nn.ModuleList([ResnetBlockFC(HIDDEN) for _ in range(N_BLOCKS)])
        self.fc_out = nn.Linear(HIDDEN, 1)
        self.unet3d = _UNetDecoders()

    def feature_volume(self, latents: torch.Tensor) -> torch.Tensor:
        """[B,128,6,6,6] -> [B,32,24,24,24] ([C,z,y,x])."""
        return self.unet3d(latents)

    @staticmethod
    def sample_features(volume: torch.Tensor, pn: torch.Tensor) -> torch.Tensor:
        """Trilinear sampling of [B,32,24,24,24] at normalised coords [B,M,3] -> [B,M,32]."""
        vgrid = (2.0 * pn - 1.0)[:, :, None, None].float()
        c = F.grid_sample(volume, vgrid, padding_mode="border", align_corners=True, mode="bilinear")
        return c.squeeze(-1).squeeze(-1).transpose(1, 2)

    def mlp(self, pe: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """[...,60] pos-enc and [...,32] sampled features -> [...] logits."""
        net = self.fc_p(pe)
        for fc_c, block in zip(self.fc_c, self.blocks):
            net = block(net + fc_c(feat))
        return self.fc_out(F.relu(net)).squeeze(-1)

    def forward(self, latents: torch.Tensor, crop_lo: torch.Tensor, crop_hi: torch.Tensor,
                queries: torch.Tensor) -> torch.Tensor:
        """latents [B,128,6,6,6], crop_lo/hi [B,3] input volumes, queries [B,M,3] world -> logits [B,M]."""
        pn = normalize_coord(queries, crop_lo[:, None, :], crop_hi[:, None, :])
        feat = self.sample_features(self.feature_volume(latents), pn)
        return self.mlp(positional_encoding(queries), feat)


class FusionNet(nn.Module):
    """conv3d1(relu(conv3d0(latent_mean))), 128 -> 128, 3^3 pad 1, with bias (Conv3D_one_input)."""

    def __init__(self):
        super().__init__()
        self.conv3d0 = nn.Conv3d(128, 128, 3, padding=1)
        self.conv3d1 = nn.Conv3d(128, 128, 3, padding=1)

    def forward(self, latent_mean: torch.Tensor) -> torch.Tensor:
        return self.conv3d1(F.relu(self.conv3d0(latent_mean)))


# ---------------------------------------------------------------- checkpoints (official layout)

_DEC_UNET = "unet3d."


def backbone_state_dict(encoder: Encoder, decoder: Decoder) -> dict[str, torch.Tensor]:
    """Official `'model'` state_dict of the backbone from our two modules."""
    sd = {f"encoder.{k}": v for k, v in encoder.state_dict().items()}
    for k, v in decoder.state_dict().items():
        sd[f"encoder.{k}" if k.startswith(_DEC_UNET) else f"decoder.{k}"] = v
    return sd


def _split_backbone(sd: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    enc, dec = {}, {}
    for k, v in sd.items():
        if k.startswith("encoder.unet3d.decoders.") or k.startswith("encoder.unet3d.final_conv."):
            dec[k[len("encoder."):]] = v
        elif k.startswith("encoder."):
            enc[k[len("encoder."):]] = v
        else:
            dec[k[len("decoder."):]] = v
    return enc, dec


def _load_model_entry(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        keys = list(ckpt)[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: not an official-layout checkpoint (no 'model' entry; found {keys})")
    return ckpt["model"]


def _check_keys(what: str, own: dict, sd: dict, path: Path) -> None:
    """Strict key and shape match of a checkpoint's 'model' entry against `own` (official names)."""
    missing = sorted(own.keys() - sd.keys())
    unexpected = sorted(sd.keys() - own.keys())
    bad_shape = sorted(f"{k}: {tuple(sd[k].shape)} != {tuple(own[k].shape)}"
                       for k in own.keys() & sd.keys() if tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or unexpected or bad_shape:
        raise ValueError(f"{path}: state_dict does not match the {what}: missing {missing}, "
                         f"unexpected {unexpected}, wrong shape {bad_shape}")


def load_backbone(path: str | Path) -> tuple[Encoder, Decoder]:
    """Official backbone checkpoint (`{'model': state_dict, ...}`) -> (Encoder, Decoder) in eval mode."""
    sd = _load_model_entry(path)
    encoder, decoder = Encoder(), Decoder()
    _check_keys("backbone (Encoder + Decoder)", backbone_state_dict(encoder, decoder), sd, Path(path))
    enc_sd, dec_sd = _split_backbone({k: v.float() for k, v in sd.items()})
    encoder.load_state_dict(enc_sd, strict=True)
    decoder.load_state_dict(dec_sd, strict=True)
    return encoder.eval(), decoder.eval()


def load_fusion(path: str | Path) -> FusionNet:
    """Official fusion checkpoint -> FusionNet in eval mode."""
    sd = _load_model_entry(path)
    fusion = FusionNet()
    _check_keys("FusionNet", fusion.state_dict(), sd, Path(path))
    fusion.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    return fusion.eval()


def _save(path: str | Path, sd: dict, extra: dict) -> None:
    out = {"model": {k: v.detach().cpu().contiguous() for k, v in sd.items()},
           "epoch_it": 0, "it": 0, "loss_val_best": 0.0}
    out.update(extra)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, path)


def save_backbone(path: str | Path, encoder: Encoder, decoder: Decoder, **extra) -> None:
    """Write `{'model': official state_dict, 'epoch_it', 'it', 'loss_val_best', **extra}`."""
    _save(path, backbone_state_dict(encoder, decoder), extra)


def save_fusion(path: str | Path, fusion: FusionNet, **extra) -> None:
    _save(path, fusion.state_dict(), extra)


def _perturb(module: nn.Module, seed: int, scale: float) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p += scale * torch.randn(p.shape, generator=g)


def random_backbone(seed: int = 0) -> tuple[Encoder, Decoder]:
    """Seeded default init + 0.05 N(0,1) on every parameter (the golden recipe's spirit), eval mode."""
    torch.manual_seed(seed)
    encoder, decoder = Encoder(), Decoder()
    _perturb(encoder, seed + 1, 0.05)
    _perturb(decoder, seed + 2, 0.05)
    return encoder.eval(), decoder.eval()


def random_fusion(seed: int = 0) -> FusionNet:
    torch.manual_seed(seed)
    fusion = FusionNet()
    _perturb(fusion, seed + 3, 0.05)
    return fusion.eval()
