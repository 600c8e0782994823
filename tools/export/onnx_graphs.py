"""The exported graphs: torch wrappers around nets_torch that trace to plain ONNX (opset 18).

| file | inputs | outputs |
| --- | --- | --- |
| encoder_block0.onnx | points [P,3] f32 world | net [P,32] (fc_pos on the pos-enc, ResNet block 0) |
| encoder_block{1..3}.onnx | x [R,64] = [net, max of net over the row's cell] | net [R,32] |
| encoder_block4.onnx | x [R,64] | features [R,32] (block 4, fc_c) |
| encoder.onnx | grid [B,32,24,24,24] (scatter-mean of the features, [C,z,y,x]) | latents [B,128,6,6,6] |
| fusion.onnx | latent_mean [B,128,6,6,6] | latents [B,128,6,6,6] |
| decoder.onnx | latents [B,128,6,6,6] | volume [B,32,24,24,24] ([C,z,y,x]) |
| decoder_mlp.onnx | points [K,3] f32 world, features [K,32] (trilinear samples of the volume) | logits [K] |

The encoder's PointNet is split at its per-cell poolings: the runtime (nbx_edge.cell_pooling) does
the binning, the max pooling between the blocks and the scatter-mean into the grid with numba, on
rows ordered by cell, sharing the cells that overlapping crops have in common (no scatter ops: ORT's
ScatterND reductions race between intra-op threads, its ScatterElements is slow).
Restructurings against the plain trace (same
maths, checked against the golden vectors): the pos-enc is applied as sin/cos halves of fc_pos/fc_p
(no 60-column concat), GroupNorm is two-pass with staged means (ORT's long float32 reductions are off
by 1e-3), and each decoder stage's nearest-upsample + GN + conv runs as a sub-pixel conv at the low
resolution (SubPixelUpConv).
The decoder is split at the feature volume so that the runtime samples it its own way (a separable
linear map for the 25^3 grid of a voxel, trilinear gathers for arbitrary points).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from nbx_edge.nets import POINTNET_GRAPHS
from tools.export import nets_torch as nt


def _pe_args(p: torch.Tensor) -> torch.Tensor:
    """[K,3] world points -> [K,30] float32 arguments 2^l pi q_a (column 3l + a) of the pos-enc, with
    remainder written as fmod + sign fix: that exports to the exact ONNX Mod(fmod=1), while the
    exporter's remainder (a - b floor(a/b)) is off by an ulp of p, which the 2^9 pi band turns into
    ~0.02 rad."""
    r = torch.fmod(p, nt.UNIT_SIZE_M)
    r = torch.where(r < 0, r + nt.UNIT_SIZE_M, r) / nt.UNIT_SIZE_M
    q = 2.0 * r - 1.0
    freqs = torch.tensor(nt.FREQS, dtype=torch.float32).reshape(1, -1, 1)
    return (q[:, None, :] * freqs).reshape(-1, 3 * nt.N_FREQ)


def pe_linear(fc: nn.Linear, p: torch.Tensor) -> torch.Tensor:
    """fc(positional_encoding(p)) without materialising the 60 columns: the sin and cos halves of
    fc's weight (columns 6l + a and 6l + 3 + a) are applied to sin/cos of the [K,30] arguments."""
    w = fc.weight.reshape(fc.weight.shape[0], nt.N_FREQ, 2, 3)
    w_sin = w[:, :, 0, :].reshape(fc.weight.shape[0], -1)
    w_cos = w[:, :, 1, :].reshape(fc.weight.shape[0], -1)
    args = _pe_args(p)
    return torch.sin(args) @ w_sin.t() + torch.cos(args) @ w_cos.t() + fc.bias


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


class PointNetInGraph(nn.Module):
    """points [P,3] world -> net [P,32]: block 0 on fc_pos of the pos-enc (no pooling yet)."""

    def __init__(self, encoder: nt.Encoder):
        super().__init__()
        self.enc = encoder

    def forward(self, points):
        return self.enc.blocks[0](pe_linear(self.enc.fc_pos, points))


class PointNetBlockGraph(nn.Module):
    """x [R,64] = [net, its cell's max of net] -> ResNet block `index` [R,32]; the last block also
    applies fc_c (-> point features [R,32])."""

    def __init__(self, encoder: nt.Encoder, index: int):
        super().__init__()
        self.block = encoder.blocks[index]
        self.fc_c = encoder.fc_c if index == len(encoder.blocks) - 1 else None

    def forward(self, x):
        net = self.block(x)
        return net if self.fc_c is None else self.fc_c(net)


class EncoderGridGraph(nn.Module):
    """Scatter-mean feature grids [B,32,24,24,24] ([C,z,y,x]) -> latents [B,128,6,6,6] (U-Net
    encoder path)."""

    def __init__(self, encoder: nt.Encoder):
        super().__init__()
        self.unet3d = _exportable(encoder.unet3d)

    def forward(self, grid):
        return self.unet3d(grid)


class SubPixelUpConv(nn.Module):
    """nearest-upsample x2 -> GroupNorm -> Conv3d 3^3 (pad 1) -> ReLU, computed at the low resolution:
    GroupNorm commutes with the upsampling (same statistics), and the 3^3 conv of an upsampled volume
    is, for each of the 8 output parities, a 2^3 conv of the low-res volume with summed taps (per axis
    parity 0: (w0, w1 + w2) on (i-1, i); parity 1: (w0 + w1, w2) on (i, i+1)), i.e. a 2^3 conv of the
    input padded by one voxel before (parity 0) or after (parity 1). 8 small convs and one interleave:
    3.4x fewer MACs than the upsampled conv, no Resize. In the ONNX graph the asymmetric padding is the
    Conv's own `pads` (set by `subpixel_pads` after tracing), so no Pad or Slice copies."""

    PARITIES = [(pz, py, px) for pz in (0, 1) for py in (0, 1) for px in (0, 1)]

    def __init__(self, gn: nn.Module, conv: nn.Conv3d):
        super().__init__()
        self.gn = gn
        w = conv.weight.detach()
        taps = torch.tensor([[[1, 0, 0], [0, 1, 1]], [[1, 1, 0], [0, 0, 1]]], dtype=w.dtype)  # [parity, tap, k]
        wp = torch.einsum("adk,bel,cfm,oiklm->abcoidef", taps, taps, taps, w)   # [pz,py,px,Co,Ci,2,2,2]
        self.subpixel = nn.ParameterList([nn.Parameter(wp[pz, py, px].contiguous(), requires_grad=False)
                                          for pz, py, px in self.PARITIES])
        self.c_out = w.shape[0]

    def forward(self, x):
        g = self.gn(x)
        if torch.onnx.is_in_onnx_export():      # symmetric pad 1 here; subpixel_pads makes it asymmetric
            outs = [torch.nn.functional.conv3d(g, w, padding=1) for w in self.subpixel]
        else:
            outs = [torch.nn.functional.conv3d(torch.nn.functional.pad(g, (1 - px, px, 1 - py, py, 1 - pz, pz)), w)
                    for (pz, py, px), w in zip(self.PARITIES, self.subpixel)]
        y = torch.relu(torch.stack(outs, dim=1))                     # [B, 8, Co, n, n, n]
        b, n = y.shape[0], y.shape[-1]
        y = y.reshape(b, 2, 2, 2, self.c_out, n, n, n)
        return y.permute(0, 4, 5, 1, 6, 2, 7, 3).reshape(b, self.c_out, 2 * n, 2 * n, 2 * n)


def subpixel_pads(graph) -> int:
    """Give each traced SubPixelUpConv Conv (weight initializer `...subpixel.K`) the asymmetric pads of
    its parity K: [1-pz, 1-py, 1-px, pz, py, px] (begin z,y,x then end z,y,x). Returns the count."""
    from onnx import helper

    count = 0
    for node in graph.node:
        if node.op_type != "Conv" or ".subpixel." not in node.input[1]:
            continue
        pz, py, px = SubPixelUpConv.PARITIES[int(node.input[1].rsplit(".", 1)[1])]
        for a in list(node.attribute):
            if a.name == "pads":
                node.attribute.remove(a)
        node.attribute.append(helper.make_attribute("pads", [1 - pz, 1 - py, 1 - px, pz, py, px]))
        count += 1
    return count


class DecoderVolumeGraph(nn.Module):
    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        self.dec = _exportable(decoder)
        self.up = nn.ModuleList([SubPixelUpConv(d.basic_module.SingleConv1.groupnorm, d.basic_module.SingleConv1.conv)
                                 for d in self.dec.unet3d.decoders])

    def forward(self, latents):
        x = latents
        for up, d in zip(self.up, self.dec.unet3d.decoders):
            x = d.basic_module.SingleConv2(up(x))
        return self.dec.unet3d.final_conv(x)


class DecoderMLPGraph(nn.Module):
    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        self.dec = decoder

    def forward(self, points, features):
        d = self.dec
        net = pe_linear(d.fc_p, points)
        for fc_c, block in zip(d.fc_c, d.blocks):
            net = block(net + fc_c(features))
        return d.fc_out(torch.relu(net)).squeeze(-1)


def graph_specs(encoder: nt.Encoder, decoder: nt.Decoder, fusion: nt.FusionNet):
    """name -> (module, example inputs, input names, output names, dynamic axes)."""
    g = torch.Generator().manual_seed(0)
    n, b, k = 64, 2, 100
    lat = torch.randn(b, *nt.LATENT_SHAPE, generator=g)
    assert len(POINTNET_GRAPHS) == nt.N_BLOCKS
    specs = {POINTNET_GRAPHS[0]: (PointNetInGraph(encoder), (torch.rand(n, 3, generator=g),), ["points"], ["net"],
                                  {"points": {0: "n"}, "net": {0: "n"}})}
    for i, name in enumerate(POINTNET_GRAPHS[1:], start=1):
        out = "features" if name == POINTNET_GRAPHS[-1] else "net"
        specs[name] = (PointNetBlockGraph(encoder, i), (torch.randn(n, 2 * nt.HIDDEN, generator=g),), ["x"], [out],
                       {"x": {0: "r"}, out: {0: "r"}})
    return {
        **specs,
        "encoder": (EncoderGridGraph(encoder), (torch.randn(b, nt.C_DIM, nt.GRID, nt.GRID, nt.GRID, generator=g),),
                    ["grid"], ["latents"], {"grid": {0: "b"}, "latents": {0: "b"}}),
        "fusion": (fusion, (lat,), ["latent_mean"], ["latents"], {"latent_mean": {0: "b"}, "latents": {0: "b"}}),
        "decoder": (DecoderVolumeGraph(decoder), (lat,), ["latents"], ["volume"],
                    {"latents": {0: "b"}, "volume": {0: "b"}}),
        "decoder_mlp": (DecoderMLPGraph(decoder), (torch.rand(k, 3, generator=g), torch.randn(k, 32, generator=g)),
                        ["points", "features"], ["logits"],
                        {"points": {0: "k"}, "features": {0: "k"}, "logits": {0: "k"}}),
    }
