"""The exported graphs: torch wrappers around nets_torch that trace to plain ONNX (opset 18).

| file | inputs | outputs |
| --- | --- | --- |
| encoder_block0.onnx | points [P,3] f32 world | net [P,32] (fc_pos on the pos-enc, ResNet block 0) |
| encoder_block{1..3}.onnx | x [R,64] = [net, max of net over the row's cell] | net [R,32] |
| encoder_block4.onnx | x [R,64] | features [R,32] (block 4, fc_c) |
| encoder_conv24_{1,2}.onnx | table [T,33] (GroupNorm-normalised rows [z, 1] of the 24^3 stage, nbx_edge.sparse_stage) | taps [27,T,32] (each row times each tap's weight, gamma/beta folded in; tap-major) |
| encoder.onnx | pooled [B,32,12,12,12] (the 24^3 stage + maxpool, [C,z,y,x]) | latents [B,128,6,6,6] (12^3 and 6^3 stages) |
| fusion.onnx | latent_mean [B,128,6,6,6] | latents [B,128,6,6,6] |
| decoder.onnx | latents [B,128,6,6,6] | volume [B,24,24,24,32] (channel-last: [z,y,x,C]) |
| decoder_pos.onnx | points [K,3] f32 world | axis_terms [K,3,32]: fc_p's sin/cos columns of axis a on PE(p_a) |
| decoder_mlp.onnx | position [K,32] (sum of the 3 axis terms), features [K,33] (trilinear samples of the volume, then a constant 1) | logits [K] |

The encoder's U-Net runs its 24^3 stage (GN -> conv -> ReLU twice, maxpool) on the occupied cells
and their dilations only (nbx_edge.sparse_stage: numba rulebook, statistics, tap sums; the GEMMs
here), exactly, and the 12^3 and 6^3 stages densely.
The encoder's PointNet is split at its per-cell poolings: the runtime (nbx_edge.cell_pooling) does
the binning, the max pooling between the blocks and the scatter-mean onto the occupied cells with numba, on
rows ordered by cell, sharing the cells that overlapping crops have in common (no scatter ops: ORT's
ScatterND reductions race between intra-op threads, its ScatterElements is slow).
Restructurings against the plain trace (same
maths, checked against the golden vectors): the pos-enc is applied as sin/cos halves of fc_pos/fc_p
(no 60-column concat), GroupNorm is two-pass with staged means in the fp32 graphs (ORT's long float32
reductions are off by 1e-3; the INT8 graphs are quantized from cheaper one-shot forms), and the
decoder runs channel-last, each stage's nearest-upsample + GN + conv as one sub-pixel conv at the low
resolution (SubPixelUpConv). The INT8 fusion is quantized from identity + residual convolutions
(FusionResidualGraph), so that INT8 keeps a trained near-identity net's small weights.
The decoder is split at the feature volume so that the runtime samples it its own way, and its MLP
at the position term: fc_p(PE(p)) is a sum of one term per axis (PE is per axis, fc_p linear), so
for a voxel's n^3 query grid the runtime evaluates decoder_pos on the 3 n axis values only. The MLP's additions are GEMMs' C inputs, its
biases folded into weight rows of constant-1 columns (DecoderMLPGraph).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from nbx_edge.nets import CONV24_GRAPHS, POINTNET_GRAPHS
from tools.export import nets_torch as nt


def _pe_args(p: torch.Tensor) -> torch.Tensor:
    """[K,3] world points -> [K,30] float32 arguments 2^l pi q_a (column 3l + a) of the pos-enc, with
    remainder written as fmod + sign fix: that exports to the exact ONNX Mod(fmod=1), while the
    exporter's remainder (a - b floor(a/b)) is off by an ulp of p, which the 2^9 pi band turns into
    ~0.02 rad."""
    r = torch.fmod(p, nt.UNIT_SIZE_M)
    r = torch.where(r < 0, r + nt.UNIT_SIZE_M, r) / nt.UNIT_SIZE_M
    q = 2.0 * r - 1.0
    # column 3l + a = q_a 2^l pi as a product with a [3, 30] matrix of one nonzero per column: exact
    # (q_a f + 0 + 0), and onnxruntime runs that MatMul ~8x faster than the broadcast [K,3,1] x [F] Mul
    spread = torch.zeros(3, 3 * nt.N_FREQ, dtype=torch.float32)
    for l, f in enumerate(nt.FREQS):
        for a in range(3):
            spread[a, 3 * l + a] = f
    return q @ spread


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


class FastGroupNorm(nn.Module):
    """GroupNorm [B,C,D,H,W] as y = x * a + b from one-shot E[x], E[x^2] per group: ~1e-5 off torch
    (ORT's one-shot float32 sums), fine for the graphs that get INT8-quantized, fewer passes over the
    volume than TwoPassGroupNorm."""

    def __init__(self, gn: nn.GroupNorm):
        super().__init__()
        self.num_groups, self.eps = gn.num_groups, gn.eps
        self.weight = nn.Parameter(gn.weight.detach().reshape(1, gn.num_groups, -1).clone(), requires_grad=False)
        self.bias = nn.Parameter(gn.bias.detach().reshape(1, gn.num_groups, -1).clone(), requires_grad=False)

    def forward(self, x):
        b, c, d, h, w = x.shape
        g = x.reshape(b, self.num_groups, -1)
        mean = g.mean(dim=-1, keepdim=True)
        var = (g * g).mean(dim=-1, keepdim=True) - mean * mean
        scale = self.weight / torch.sqrt(var + self.eps)                     # [B, G, C/G]
        shift = self.bias - mean * scale
        return x * scale.reshape(b, c, 1, 1, 1) + shift.reshape(b, c, 1, 1, 1)


def _exportable(module: nn.Module, exact_norm: bool = True) -> nn.Module:
    """A copy of `module` with every GroupNorm replaced by TwoPassGroupNorm (exact_norm) or FastGroupNorm."""
    module = copy.deepcopy(module)
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.GroupNorm):
                setattr(parent, name, TwoPassGroupNorm(child) if exact_norm else FastGroupNorm(child))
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


class SparseConv24Graph(nn.Module):
    """The GEMM of one GroupNorm -> Conv3d 3^3 (pad 1, no bias) of the encoder's 24^3 stage, run on
    the value table of nbx_edge.sparse_stage: table [T, 33] (rows [z, 1], z = GroupNorm's
    (x - m) / s; the zero row for out of bounds) -> taps [27, T, 32], taps[k] = table @ W'_k,
    W'_k = [W_k diag(gamma) ; (W_k beta)^T] [33, 32] (gamma, beta folded in, float64 then float32;
    tap k = 9 kz + 3 ky + kx). The runtime sums each output cell's 27 taps and applies the ReLU."""

    def __init__(self, single_conv: nt.SingleConv):
        super().__init__()
        gn, w = single_conv.groupnorm, single_conv.conv.weight.detach().double()   # [Co, Ci, 3, 3, 3]
        wg = w * gn.weight.detach().double().reshape(1, -1, 1, 1, 1)
        wb = torch.einsum("oizyx,i->ozyx", w, gn.bias.detach().double())
        w_ext = torch.cat([wg, wb[:, None]], 1)                                    # [Co, Ci + 1, 3, 3, 3]
        self.weight = nn.Parameter(w_ext.permute(2, 3, 4, 1, 0).reshape(27, w.shape[1] + 1, -1).float().contiguous(),
                                   requires_grad=False)                          # [27, Ci + 1, Co]

    def forward(self, table):
        return torch.matmul(table, self.weight)                                   # [27, T, Co]


class EncoderLowResGraph(nn.Module):
    """Pooled 24^3-stage output [B,32,12,12,12] (nbx_edge.sparse_stage) -> latents [B,128,6,6,6]:
    the U-Net encoder path's 12^3 stage, maxpool, 6^3 stage."""

    def __init__(self, encoder: nt.Encoder, exact_norm: bool = True):
        super().__init__()
        unet = _exportable(encoder.unet3d, exact_norm)
        self.stage12 = unet.encoders[1].basic_module
        self.stage6 = unet.encoders[2].basic_module

    def forward(self, pooled):
        return self.stage6(torch.nn.functional.max_pool3d(self.stage12(pooled), 2))


class ChannelLastGroupNorm(nn.Module):
    """GroupNorm of a channel-last volume [B,D,H,W,C] as y = x * a + b with per-channel a, b from the
    group statistics. exact: two-pass mean/variance, each mean staged axis by axis (<= 24 values per
    stage: ORT's long float32 reductions are off by ~1e-3); else E[x], E[x^2] per channel over the
    leading axes (ORT's fast path), then per group, and the affine on [B, D, H*W*C] rows with a, b
    tiled along them (per-channel broadcasting of a channel-last tensor is ORT's slow path): for the
    graphs that get INT8-quantized, where ~1e-5 is far below the quantisation step."""

    def __init__(self, gn: nn.GroupNorm, exact: bool = True):
        super().__init__()
        self.num_groups, self.eps, self.exact = gn.num_groups, gn.eps, exact
        self.weight = nn.Parameter(gn.weight.detach().reshape(gn.num_groups, -1).clone(), requires_grad=False)
        self.bias = nn.Parameter(gn.bias.detach().reshape(gn.num_groups, -1).clone(), requires_grad=False)
        # an initializer of its own (`<module>.eps_sq`): to_onnx._norm_on_codes rescales it when the
        # INT8 graph feeds this norm the uint8 codes instead of their dequantized values
        self.register_buffer("eps_sq", torch.tensor(gn.eps, dtype=torch.float32))

    @staticmethod
    def _mean(g):
        return g.mean(dim=5, keepdim=True).mean(dim=3, keepdim=True).mean(dim=2, keepdim=True).mean(dim=1, keepdim=True)

    def forward(self, x):
        b, d, h, w, c = x.shape
        if self.exact:
            g = x.reshape(b, d, h, w, self.num_groups, c // self.num_groups)
            dev = g - self._mean(g)
            y = dev * (self.weight / torch.sqrt(self._mean(dev * dev) + self.eps)) + self.bias
            return y.reshape(b, d, h, w, c)
        rows = x.reshape(b, d, h * w * c)                        # the only consumer of x (see _late_dequantize)

        def group_mean(t):                                       # [B,D,HWC] -> [B,G,1]
            return t.mean(dim=1).reshape(b, h * w, c).mean(dim=1).reshape(b, self.num_groups, -1).mean(dim=2, keepdim=True)

        mean = group_mean(rows)
        scale = self.weight / torch.sqrt(group_mean(rows * rows) - mean * mean + self.eps_sq)        # [B,G,Cg]
        shift = self.bias - mean * scale
        y = rows * scale.reshape(b, 1, c).repeat(1, 1, h * w) + shift.reshape(b, 1, c).repeat(1, 1, h * w)
        return y.reshape(b, d, h, w, c)


def _conv_cl(x, weight, bias=None, padding=0, relu=False):
    """Conv3d (+ ReLU) of a channel-last volume [B,D,H,W,C] -> channel-last (the permutes cancel
    against the NHWC layout onnxruntime gives its INT8 convolutions; the ReLU right after the Conv
    fuses into it)."""
    y = torch.nn.functional.conv3d(x.permute(0, 4, 1, 2, 3), weight, bias, padding=padding)
    return (torch.relu(y) if relu else y).permute(0, 2, 3, 4, 1)


class SubPixelUpConv(nn.Module):
    """nearest-upsample x2 -> GroupNorm -> Conv3d 3^3 (pad 1) -> ReLU of a channel-last [B,n,n,n,Ci],
    computed at the low resolution: GroupNorm commutes with the upsampling (same statistics), and the
    3^3 conv of an upsampled volume is, for each of the 8 output parities p, a 2^3 conv of the low-res
    volume with summed taps (per axis parity 0: (w0, w1 + w2) on (i-1, i); parity 1: (w0 + w1, w2) on
    (i, i+1)). All 8 run as ONE 2^3 conv with 8 Co outputs on the input padded by one voxel on both
    sides: its output j in 0..n holds parity p of fine voxel 2 (j - p) + p, so with the parity blocks
    in reversed order (r = 1 - p) the fine volume is the interleave [j, r] -> 2 j + r (fine index
    + 1) without its first and last slice. 3.4x fewer MACs than the upsampled conv (x (n+1)^3/n^3),
    no Resize; the interleave moves contiguous Co-channel rows."""

    def __init__(self, gn: nn.GroupNorm, conv: nn.Conv3d, exact_norm: bool = True):
        super().__init__()
        self.gn = ChannelLastGroupNorm(gn, exact_norm)
        w = conv.weight.detach()
        taps = torch.tensor([[[1, 0, 0], [0, 1, 1]], [[1, 1, 0], [0, 0, 1]]], dtype=w.dtype)  # [parity, tap, k]
        wp = torch.einsum("adk,bel,cfm,oiklm->abcoidef", taps, taps, taps, w)   # [pz,py,px,Co,Ci,2,2,2]
        self.weight = nn.Parameter(wp.flip(0, 1, 2).reshape(-1, *wp.shape[4:]).contiguous(), requires_grad=False)
        self.c_out = w.shape[0]

    def forward(self, x):
        y = _conv_cl(self.gn(x), self.weight, padding=1, relu=True)          # [B, n+1, n+1, n+1, 8 Co]
        b, m = y.shape[0], y.shape[1]
        y = y.reshape(b, m, m, m, 2, 2, 2, self.c_out).permute(0, 1, 4, 2, 5, 3, 6, 7)
        y = y.reshape(b, 2 * m, 2 * m, 2 * m, self.c_out)
        return y[:, 1:-1, 1:-1, 1:-1]


class DecoderVolumeGraph(nn.Module):
    """latents [B,128,6,6,6] -> channel-last feature volume [B,24,24,24,32] ([z,y,x,C]): the U-Net
    decoder path run channel-last end to end (sub-pixel up-convs, ChannelLastGroupNorm)."""

    def __init__(self, decoder: nt.Decoder, exact_norm: bool = True):
        super().__init__()
        stages = decoder.unet3d.decoders
        self.up = nn.ModuleList([SubPixelUpConv(d.basic_module.SingleConv1.groupnorm, d.basic_module.SingleConv1.conv,
                                                exact_norm) for d in stages])
        self.gn = nn.ModuleList([ChannelLastGroupNorm(d.basic_module.SingleConv2.groupnorm, exact_norm) for d in stages])
        self.conv = nn.ParameterList([nn.Parameter(d.basic_module.SingleConv2.conv.weight.detach(), requires_grad=False)
                                      for d in stages])
        self.final = decoder.unet3d.final_conv

    def forward(self, latents):
        x = latents.permute(0, 2, 3, 4, 1)
        for up, gn, w in zip(self.up, self.gn, self.conv):
            x = _conv_cl(gn(up(x)), w, padding=1, relu=True)
        return _conv_cl(x, self.final.weight, self.final.bias)


class DecoderPosGraph(nn.Module):
    """points [K,3] -> axis_terms [K,3,O]: axis_terms[:, a] = sin(args_a) @ W_sin_a + cos(args_a) @ W_cos_a,
    args_a = 2^l pi q_a (l = 0..9), W_*_a fc_p's columns 6l + a (sin) / 6l + 3 + a (cos); no bias. Run
    as two [K,30] x [30,3 O] GEMMs with block-diagonal weights (the zeros add exact zeros)."""

    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        w = decoder.fc_p.weight.detach().reshape(-1, nt.N_FREQ, 2, 3)          # [O, l, sin/cos, a]
        o = w.shape[0]
        eye = torch.eye(3, dtype=w.dtype)
        # row 3l + a of _pe_args, column a' O + o: W[o, l, ., a] if a == a'
        blocks = [torch.einsum("olb,bc->lbco", w[:, :, k, :], eye).reshape(3 * nt.N_FREQ, 3 * o) for k in (0, 1)]
        self.w_sin = nn.Parameter(blocks[0].contiguous(), requires_grad=False)
        self.w_cos = nn.Parameter(blocks[1].contiguous(), requires_grad=False)
        self.o = o

    def forward(self, points):
        args = _pe_args(points)
        return (torch.sin(args) @ self.w_sin + torch.cos(args) @ self.w_cos).reshape(-1, 3, self.o)


class DecoderMLPGraph(nn.Module):
    """position [K,32] (fc_p(PE(p)) - fc_p.bias, from decoder_pos), features [K,33] (the trilinear
    samples and a constant-1 column) -> logits [K].

    Every addition is a GEMM's C input (Gemm y = A B + C): net + fc_c(features) with fc_c's bias as
    the weight row of the 1 column, and block + residual as fc_1 with C = the block input. The biases
    move where they are added to the same sum: fc_p's into fc_c[0]'s row, each block's fc_1 bias
    into the next fc_c's row (the block output only feeds that sum); the last block's fc_1 bias is
    the weight row of a constant-1 unit of its fc_0 (weight 0, bias 1, ReLU(1) = 1)."""

    def __init__(self, decoder: nt.Decoder):
        super().__init__()
        d = decoder
        n = len(d.blocks)
        rows = [d.fc_p.bias] + [d.blocks[i - 1].fc_1.bias for i in range(1, n)]
        with torch.no_grad():
            # [33, 32] per block: fc_c's weight (transposed) and its bias + the bias folded into it
            self.w_c = nn.ParameterList([nn.Parameter(torch.cat([fc.weight.t(), (fc.bias + r)[None]]), requires_grad=False)
                                         for fc, r in zip(d.fc_c, rows)])
            self.w_0 = nn.ParameterList([nn.Parameter(b.fc_0.weight.t().clone(), requires_grad=False) for b in d.blocks])
            self.b_0 = nn.ParameterList([nn.Parameter(b.fc_0.bias.clone(), requires_grad=False) for b in d.blocks])
            self.w_1 = nn.ParameterList([nn.Parameter(b.fc_1.weight.t().clone(), requires_grad=False) for b in d.blocks])
            last = d.blocks[-1]
            h = last.fc_0.weight.shape[0]
            self.w_0[-1] = nn.Parameter(torch.cat([last.fc_0.weight.t(), last.fc_0.weight.new_zeros(h, 1)], 1),
                                        requires_grad=False)
            self.b_0[-1] = nn.Parameter(torch.cat([last.fc_0.bias, last.fc_0.bias.new_ones(1)]), requires_grad=False)
            self.w_1[-1] = nn.Parameter(torch.cat([last.fc_1.weight.t(), last.fc_1.bias[None]]), requires_grad=False)
        assert all(b.shortcut is None for b in d.blocks)
        self.fc_out = d.fc_out

    def forward(self, position, features):
        net = position
        for w_c, w_0, b_0, w_1 in zip(self.w_c, self.w_0, self.b_0, self.w_1):
            u = torch.addmm(net, features, w_c)
            net = torch.addmm(u, torch.relu(torch.addmm(b_0, torch.relu(u), w_0)), w_1)
        return self.fc_out(torch.relu(net)).squeeze(-1)


class FusionResidualGraph(nn.Module):
    """The fusion net as identity + residual, the form its INT8 graph is quantized from:
    conv(x; W) = x + conv(x; W - D), D the centre-tap identity (exact for any W: 128 -> 128, pad 1).

    A trained fusion net stays close to its identity start (centre tap = I), so per-channel INT8 of W
    keeps the 1s and rounds the learned off-centre weights to 0: the quantized net was the identity
    (Redwood: the same recall as no fusion at all). Quantizing W - D keeps them, and the identity path
    (the Add) stays exact fp32."""

    def __init__(self, fusion: nt.FusionNet):
        super().__init__()
        self.conv0, self.conv1 = (_minus_centre_identity(c) for c in (fusion.conv3d0, fusion.conv3d1))

    def forward(self, latent_mean):
        h = torch.relu(latent_mean + self.conv0(latent_mean))
        return h + self.conv1(h)


def _minus_centre_identity(conv: nn.Conv3d) -> nn.Conv3d:
    assert conv.in_channels == conv.out_channels and conv.kernel_size == (3, 3, 3) and conv.padding == (1, 1, 1) \
        and conv.stride == (1, 1, 1) and conv.dilation == (1, 1, 1) and conv.groups == 1
    out = nn.Conv3d(conv.in_channels, conv.out_channels, 3, padding=1)
    with torch.no_grad():
        out.weight.copy_(conv.weight)
        out.weight[:, :, 1, 1, 1] -= torch.eye(conv.in_channels, dtype=conv.weight.dtype)
        out.bias.copy_(conv.bias)
    return out


def graph_specs(encoder: nt.Encoder, decoder: nt.Decoder, fusion: nt.FusionNet, exact_norm: bool = True):
    """name -> (module, example inputs, input names, output names, dynamic axes). exact_norm=False: the
    cheaper GroupNorm forms and the residual fusion, for the fp32 graphs that are INT8-quantized (not
    shipped as fp32)."""
    g = torch.Generator().manual_seed(0)
    n, b, k = 64, 2, 100
    lat = torch.randn(b, *nt.LATENT_SHAPE, generator=g)
    assert len(POINTNET_GRAPHS) == nt.N_BLOCKS
    stage24 = encoder.unet3d.encoders[0].basic_module
    specs = {POINTNET_GRAPHS[0]: (PointNetInGraph(encoder), (torch.rand(n, 3, generator=g),), ["points"], ["net"],
                                  {"points": {0: "n"}, "net": {0: "n"}})}
    for i, name in enumerate(POINTNET_GRAPHS[1:], start=1):
        out = "features" if name == POINTNET_GRAPHS[-1] else "net"
        specs[name] = (PointNetBlockGraph(encoder, i), (torch.randn(n, 2 * nt.HIDDEN, generator=g),), ["x"], [out],
                       {"x": {0: "r"}, out: {0: "r"}})
    return {
        **specs,
        **{name: (SparseConv24Graph(getattr(stage24, f"SingleConv{i}")), (torch.randn(k, nt.C_DIM + 1, generator=g),),
                  ["table"], ["taps"], {"table": {0: "t"}, "taps": {1: "t"}})
           for i, name in enumerate(CONV24_GRAPHS, start=1)},
        "encoder": (EncoderLowResGraph(encoder, exact_norm),
                    (torch.randn(b, nt.C_DIM, nt.GRID // 2, nt.GRID // 2, nt.GRID // 2, generator=g).relu(),),
                    ["pooled"], ["latents"], {"pooled": {0: "b"}, "latents": {0: "b"}}),
        "fusion": (fusion if exact_norm else FusionResidualGraph(fusion), (lat,), ["latent_mean"], ["latents"],
                   {"latent_mean": {0: "b"}, "latents": {0: "b"}}),
        "decoder": (DecoderVolumeGraph(decoder, exact_norm), (lat,), ["latents"], ["volume"],
                    {"latents": {0: "b"}, "volume": {0: "b"}}),
        "decoder_pos": (DecoderPosGraph(decoder), (torch.rand(k, 3, generator=g),), ["points"], ["axis_terms"],
                        {"points": {0: "k"}, "axis_terms": {0: "k"}}),
        "decoder_mlp": (DecoderMLPGraph(decoder), (torch.randn(k, 32, generator=g),
                                                   torch.cat([torch.randn(k, 32, generator=g), torch.ones(k, 1)], 1)),
                        ["position", "features"], ["logits"],
                        {"position": {0: "k"}, "features": {0: "k"}, "logits": {0: "k"}}),
    }
