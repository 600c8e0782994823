"""GroupNorm of uint8 activation codes, requantized to the next INT8 convolution's input (numba).

The INT8 decoder feeds each of its channel-last GroupNorms the uint8 codes q of its input
(x = s (q - zp)): GroupNorm is invariant to that affine map but for eps, which becomes eps / s^2
(`eps_codes`, tools/export/to_onnx._norm_on_codes). In onnxruntime such a norm is a chain of float32
passes over the volume (Cast, squares, means, scale, shift, Transpose, QuantizeLinear); the export
cuts the graph there (tools/export/norm_split.py) and each norm runs here as two passes over the
codes: exact integer statistics per channel, then per (crop, channel) the affine map
q_out = clip(rint((q a + b) / s_out) + zp_out, 0, 255). Volumes stay channel-last [B, D, H, W, C].
The statistics are exact (int64) where onnxruntime's chain sums squares in float32, so the codes
match the whole graph's but at rounding near-ties (on a Redwood batch of 7 fused latents: 1 code of
774k differed, by 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

CODES_INPUT = "codes_cl"     # input of every decoder part after the first: channel-last uint8 codes


@njit(cache=True, nogil=True)
def _norm_crops(codes, out, b0, b1, weight, bias, groups, eps_codes, scale_out, zero_point_out):
    """Crops b0..b1-1 of codes [B, R, C] uint8 -> out [B, R, C] uint8 (see module docstring)."""
    rows, c = codes.shape[1], codes.shape[2]
    cg = c // groups
    n = rows * cg
    inv_s = np.float32(1.0) / np.float32(scale_out)
    zp = np.float32(zero_point_out)
    s1 = np.zeros(c, np.int64)
    s2 = np.zeros(c, np.int64)
    a = np.empty(c, np.float32)
    sh = np.empty(c, np.float32)
    for b in range(b0, b1):
        s1[:] = 0
        s2[:] = 0
        for r in range(rows):
            for ch in range(c):
                v = np.int64(codes[b, r, ch])
                s1[ch] += v
                s2[ch] += v * v
        for g in range(groups):
            t1 = 0
            t2 = 0
            for ch in range(g * cg, (g + 1) * cg):
                t1 += s1[ch]
                t2 += s2[ch]
            mean = t1 / n
            inv = 1.0 / np.sqrt(t2 / n - mean * mean + eps_codes)
            for ch in range(g * cg, (g + 1) * cg):
                a[ch] = np.float32(weight[ch] * inv)
                sh[ch] = np.float32(bias[ch] - mean * weight[ch] * inv)
        for r in range(rows):
            for ch in range(c):
                y = np.rint((np.float32(codes[b, r, ch]) * a[ch] + sh[ch]) * inv_s) + zp
                out[b, r, ch] = np.uint8(min(max(y, np.float32(0.0)), np.float32(255.0)))


@dataclass(frozen=True)
class CodeNorm:
    """One cut GroupNorm: groups, per-channel weight/bias [C] (float64), eps in code units, and the
    uint8 quantization (scale, zero point) of the convolution input it feeds."""

    groups: int
    weight: np.ndarray
    bias: np.ndarray
    eps_codes: float
    scale_out: float
    zero_point_out: int

    @classmethod
    def from_spec(cls, spec: dict) -> "CodeNorm":
        """From a manifest entry {groups, weight, bias, eps_codes, scale_out, zero_point_out}."""
        w = np.asarray(spec["weight"], np.float64).reshape(-1)
        b = np.asarray(spec["bias"], np.float64).reshape(-1)
        groups = int(spec["groups"])
        if w.shape != b.shape or groups < 1 or w.shape[0] % groups:
            raise ValueError(f"code norm: weight {w.shape} and bias {b.shape} must be [C] with C a multiple "
                             f"of groups={groups}")
        scale, zp = float(spec["scale_out"]), int(spec["zero_point_out"])
        if not scale > 0 or not 0 <= zp <= 255 or not float(spec["eps_codes"]) > 0:
            raise ValueError(f"code norm: need scale_out > 0, zero_point_out in 0..255 and eps_codes > 0, got "
                             f"{scale}, {zp}, {spec['eps_codes']}")
        return cls(groups, w, b, float(spec["eps_codes"]), scale, zp)

    def __call__(self, codes: np.ndarray, run_workers: Callable | None = None) -> np.ndarray:
        """codes [B, D, H, W, C] uint8 -> normalised, requantized codes of the same shape; run_workers
        (work(i, workers) for each worker, see sparse_stage.RunWorkers) splits the crops."""
        if codes.dtype != np.uint8 or codes.ndim != 5 or codes.shape[4] != self.weight.shape[0]:
            raise ValueError(f"code norm: expected uint8 [B,D,H,W,{self.weight.shape[0]}], got {codes.dtype} "
                             f"{codes.shape}")
        flat = np.ascontiguousarray(codes).reshape(codes.shape[0], -1, codes.shape[4])
        out = np.empty_like(flat)
        n = flat.shape[0]

        def work(i, workers):
            _norm_crops(flat, out, n * i // workers, n * (i + 1) // workers, self.weight, self.bias, self.groups,
                        self.eps_codes, self.scale_out, self.zero_point_out)

        if run_workers is None or n < 2:
            work(0, 1)
        else:
            run_workers(work)
        return out.reshape(codes.shape)
