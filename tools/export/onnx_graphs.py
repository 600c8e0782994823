"""The exported graphs: torch wrappers around nets_torch that trace to plain ONNX (opset 18).

| file | inputs | outputs |
| --- | --- | --- |
| encoder.onnx | points [N,3] f32 world, crop_index [N] i64, crop_lo [B,3], crop_hi [B,3] | latents [B,128,6,6,6] |
| fusion.onnx | latent_mean [B,128,6,6,6] | latents [B,128,6,6,6] |
| decoder.onnx | latents [B,128,6,6,6] | volume [B,32,24,24,24] ([C,z,y,x]) |
| decoder_mlp.onnx | points [K,3] f32 world, features [K,32] (trilinear samples of the volume) | logits [K] |

The decoder is split at the feature volume so that the runtime samples it its own way (a separable
linear map for the 25^3 grid of a voxel, trilinear gathers for arbitrary points).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from tools.export import nets_torch as nt


def positional_encoding_onnx(p: torch.Tensor) -> torch.Tensor:
    """nets_torch.positional_encoding with remainder written as fmod + sign fix, which exports to the
    exact ONNX Mod(fmod=1) (the exporter's remainder, a - b floor(a/b), is off by an ulp of p, and the
    2^9 pi band amplifies that to ~0.02 rad)."""
    r = torch.fmod(p, nt.UNIT_SIZE_M)
    r = torch.where(r < 0, r + nt.UNIT_SIZE_M, r) / nt.UNIT_SIZE_M
    q = 2.0 * r - 1.0
    out = []
    for freq in nt.FREQS:
        out.append(torch.sin(freq * q))
        out.append(torch.cos(freq * q))
    return torch.cat(out, dim=-1)


class TwoPassGroupNorm(nn.Module):
    """GroupNorm [B,C,D,H,W] as explicit two-pass mean/variance, each mean taken axis by axis. ORT's
    InstanceNormalization and its one-shot ReduceMean over ~55k values (naive float32 sums) are off by
    ~1e-3 on the sparse 24^3 feature grids; staged means of <= 96 values match torch to ~1e-6."""

    def __init__(self, gn: nn.GroupNorm):
        super().__init__()
        self.num_groups, self.eps = gn.num_groups, gn.eps
        self.weight, self.bias = gn.weight, gn.bias

    @staticmethod
    def _mean(g):
        return g.mean(dim=-1, keepdim=True).mean(dim=-2, keepdim=True).mean(dim=-3, keepdim=True)

    def forward(self, x):
        b, c, d, h, w = x.shape
        g = x.reshape(b, self.num_groups, (c // self.num_groups) * d, h, w)
        dev = g - self._mean(g)
        var = self._mean(dev * dev)
        y = (dev / torch.sqrt(var + self.eps)).reshape(b, c, d, h, w)
        return y * self.weight.reshape(1, -1, 1, 1, 1) + self.bias.reshape(1, -1, 1, 1, 1)


def _exportable(module: nn.Module) -> nn.Module:
    """A copy of `module` with every GroupNorm replaced by TwoPassGroupNorm."""
    module = copy.deepcopy(module)
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.GroupNorm):
                setattr(parent, name, TwoPassGroupNorm(child))
    return module


class EncoderGraph(nn.Module):
    def __init__(self, encoder: nt.Encoder):
        super().__init__()
        self.enc = _exportable(encoder)

    def forward(self, points, crop_index, crop_lo, crop_hi):
        n_crops = crop_lo.shape[0]
        pn = (points - crop_lo[crop_index]) / (crop_hi[crop_index] - crop_lo[crop_index])
        x = (pn * nt.GRID).long()
        cells = torch.clamp(x[:, 0] + nt.GRID * (x[:, 1] + nt.GRID * x[:, 2]), max=nt.N_CELLS)
        pool_index = crop_index * nt.POOL_STRIDE + cells
        n_pool = n_crops * nt.POOL_STRIDE
        e = self.enc
        net = e.blocks[0](e.fc_pos(positional_encoding_onnx(points)))
        idx = pool_index[:, None].expand(-1, nt.HIDDEN)
        for block in e.blocks[1:]:
            pooled = torch.full((n_pool, nt.HIDDEN), float("-inf")).scatter_reduce(0, idx, net, reduce="amax")
            net = block(torch.cat([net, pooled[pool_index]], dim=1))
        feat = e.fc_c(net)
        total = torch.zeros(n_pool, nt.C_DIM).scatter_add(0, idx, feat)
        count = torch.zeros(n_pool).scatter_add(0, pool_index, torch.ones_like(points[:, 0]))
        grid = total / torch.clamp(count, min=1.0)[:, None]
        grid = grid.reshape(n_crops, nt.POOL_STRIDE, nt.C_DIM)[:, : nt.N_CELLS]
        grid = grid.reshape(n_crops, nt.GRID, nt.GRID, nt.GRID, nt.C_DIM).permute(0, 4, 1, 2, 3)
        return e.unet3d(grid)


class DecoderVolumeGraph(nn.Module):
    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        self.dec = _exportable(decoder)

    def forward(self, latents):
        return self.dec.feature_volume(latents)


class DecoderMLPGraph(nn.Module):
    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        self.dec = decoder

    def forward(self, points, features):
        return self.dec.mlp(positional_encoding_onnx(points), features)


GRAPHS = ("encoder", "fusion", "decoder", "decoder_mlp")


def graph_specs(encoder: nt.Encoder, decoder: nt.Decoder, fusion: nt.FusionNet):
    """name -> (module, example inputs, input names, output names, dynamic axes)."""
    g = torch.Generator().manual_seed(0)
    n, b, k = 64, 2, 100
    lo = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    pts = lo.repeat_interleave(n // b, 0) + 1.2 * torch.rand(n, 3, generator=g)
    lat = torch.randn(b, *nt.LATENT_SHAPE, generator=g)
    return {
        "encoder": (EncoderGraph(encoder), (pts, torch.arange(n) // (n // b), lo, lo + 1.2),
                    ["points", "crop_index", "crop_lo", "crop_hi"], ["latents"],
                    {"points": {0: "n"}, "crop_index": {0: "n"}, "crop_lo": {0: "b"}, "crop_hi": {0: "b"},
                     "latents": {0: "b"}}),
        "fusion": (fusion, (lat,), ["latent_mean"], ["latents"], {"latent_mean": {0: "b"}, "latents": {0: "b"}}),
        "decoder": (DecoderVolumeGraph(decoder), (lat,), ["latents"], ["volume"],
                    {"latents": {0: "b"}, "volume": {0: "b"}}),
        "decoder_mlp": (DecoderMLPGraph(decoder), (torch.rand(k, 3, generator=g), torch.randn(k, 32, generator=g)),
                        ["points", "features"], ["logits"],
                        {"points": {0: "k"}, "features": {0: "k"}, "logits": {0: "k"}}),
    }
