"""The encoder U-Net's 24^3 stage on the occupied cells only, exactly: [GroupNorm(8) -> Conv3d 3^3
(zero pad 1, no bias) -> ReLU] x2, then MaxPool 2 -> the dense [B,32,12,12,12] input of the
`encoder` graph (volumes [C, z, y, x], cell = x + 24 (y + 24 z)).

Algebra. Off the occupied set A the input grid is 0. GroupNorm is per crop and group:
z = (x - m_g) / sqrt(v_g + eps), y = gamma z + beta, statistics over ALL 24^3 cells, so
conv(y)(o) = sum over the in-bounds taps k of W_k (gamma z(o+k) + beta) = sum_k W'_k [z, 1](o+k),
with W'_k = [W_k gamma | W_k beta] and [z, 1] := 0 out of bounds (the zero padding).
- Background: z is constant (-m / s) off A, so conv1's output is the same for every cell outside
  the dilation D1 of A with the same per-axis class (whether i-1, i+1 are in bounds: {0}, {1..22},
  {23}; 27 classes). conv2 sees those 27 background values, so its background has 5 classes per
  axis ({0}, {1}, {2..21}, {22}, {23}): 125. Each class value comes from a virtual row: a
  representative cell of the class with every in-bounds tap on a background row.
- Active output cells: D1 = 3^3 dilation of A (conv1), D2 = dilation of D1 (conv2).
- GN2's statistics = rows of D1 + (number of background cells of each class) x class value; all
  statistics two-pass in float64 with exact counts.
- MaxPool reads each child's active row or its class's background row.

Where the work runs: the GEMM in onnxruntime (`encoder_conv24_{1,2}`: table [T, 33] = rows [z, 1]
-> taps [27, T, 32], taps[k] = table @ W'_k, the products of every table row with every tap),
numba the rest: rulebook, statistics, the tap sum out(o) = relu(sum_k taps[k, row(o+k)]) and the
maxpool. Tap-major taps: consecutive output cells read consecutive rows of each tap's plane (27
sequential streams; rows of [T, 27*32] are 3.5 KB apart, one page each); folders exported before
(taps [T, 27*32]) are read through a [27, T, 32] view, the same floats. (Multiplying the T table
rows instead of an im2col of the R > T output rows: 1.9-3.6x fewer MACs and no [R, 864] gather;
about 5x faster here.)

Rows of a conv's output: the crops' active cells (crop-major, cells ascending), then per crop its
virtual background rows (27 for conv1, 125 for conv2). Tables: conv1 [K occupied | B background
| zero], conv2 [R1 active | 27 B background | zero]. Tap k = 9 (dz+1) + 3 (dy+1) + (dx+1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

from nbx_edge.cell_pooling import GRID, N_CELLS

POOLED = GRID // 2
TAPS = 27
N_CLASS1 = 27            # conv1 background classes (3 per axis)
N_CLASS2 = 125           # conv2 background classes (5 per axis)
GROUPS = 8
EPS = 1e-5

TableGemm = Callable[[np.ndarray], np.ndarray]              # table [T, 33] -> taps [27, T, 32]
# run_workers(work): work(i, workers) for every worker i in parallel, returning when all have
RunWorkers = Callable[[Callable[[int, int], None]], None]


@njit(cache=True)
def _class3(i):
    """Border class of an index on one axis: 0 (i == 0), 1 (1..22), 2 (23)."""
    return 0 if i == 0 else (2 if i == GRID - 1 else 1)


@njit(cache=True)
def _class5(i):
    """conv2 background class on one axis: 0, 1, 2 (2..21), 3 (22), 4 (23)."""
    if i <= 1:
        return i
    return 2 if i < GRID - 2 else i - (GRID - 5)


@njit(cache=True)
def _class27(z, y, x):
    return (_class3(z) * 3 + _class3(y)) * 3 + _class3(x)


@njit(cache=True)
def _dilate(row_map, n_crops):
    """row_map [B*24^3] (row or -1) -> (map of the 3^3 dilation [B*24^3] numbered crop-major in
    raster order, its cells [R] (b * 24^3 + cell))."""
    mark = np.zeros(row_map.shape[0], np.uint8)
    for j in range(row_map.shape[0]):
        if row_map[j] < 0:
            continue
        b, cell = j // N_CELLS, j % N_CELLS
        z, y, x = cell // (GRID * GRID), (cell // GRID) % GRID, cell % GRID
        for dz in range(-1, 2):
            zz = z + dz
            if zz < 0 or zz >= GRID:
                continue
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= GRID:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if 0 <= xx < GRID:
                        mark[b * N_CELLS + (zz * GRID + yy) * GRID + xx] = 1
    n = 0
    for j in range(mark.shape[0]):
        n += mark[j]
    out = np.full(row_map.shape[0], -1, np.int32)
    cells = np.empty(n, np.int64)
    r = 0
    for j in range(mark.shape[0]):
        if mark[j]:
            out[j] = r
            cells[r] = j
            r += 1
    return out, cells


@njit(cache=True)
def _taps(idx, row, b, z, y, x, in_map, bg_base, bg_per_class, zero_row, virtual):
    """idx[row] = the 27 table rows read by output cell (b; z, y, x): out of bounds -> zero_row; an
    active input cell (in_map >= 0, unless `virtual`) -> its row; else the background row bg_base
    (+ class27 of the input cell when bg_per_class)."""
    k = 0
    for dz in range(-1, 2):
        zz = z + dz
        for dy in range(-1, 2):
            yy = y + dy
            for dx in range(-1, 2):
                xx = x + dx
                if zz < 0 or zz >= GRID or yy < 0 or yy >= GRID or xx < 0 or xx >= GRID:
                    idx[row, k] = zero_row
                else:
                    r = -1 if virtual else in_map[b * N_CELLS + (zz * GRID + yy) * GRID + xx]
                    if r >= 0:
                        idx[row, k] = r
                    elif bg_per_class:
                        idx[row, k] = bg_base + _class27(zz, yy, xx)
                    else:
                        idx[row, k] = bg_base
                k += 1


@njit(cache=True)
def _rulebook(keys, n_crops):
    """keys [K] (b * 24^3 + cell, distinct) -> tap rows of both convs, active cells, the D2 map and
    the background counts of conv1's classes (see RuleBook)."""
    nk = keys.shape[0]
    m0 = np.full(n_crops * N_CELLS, -1, np.int32)
    for i in range(nk):
        m0[keys[i]] = i
    m1, cells1 = _dilate(m0, n_crops)
    m2, cells2 = _dilate(m1, n_crops)
    r1, r2 = cells1.shape[0], cells2.shape[0]
    rep3 = np.array([0, 1, GRID - 1])
    rep5 = np.array([0, 1, 2, GRID - 2, GRID - 1])
    idx1 = np.empty((r1 + n_crops * N_CLASS1, TAPS), np.int32)     # table1 = [K | B | zero]
    idx2 = np.empty((r2 + n_crops * N_CLASS2, TAPS), np.int32)     # table2 = [R1 | 27 B | zero]
    zero1, zero2 = nk + n_crops, r1 + n_crops * N_CLASS1
    per_axis = np.array([1.0, GRID - 2.0, 1.0])
    n_bg1 = np.empty((n_crops, N_CLASS1), np.float64)
    for b in range(n_crops):
        for c in range(N_CLASS1):
            n_bg1[b, c] = per_axis[c // 9] * per_axis[(c // 3) % 3] * per_axis[c % 3]
    for r in range(r1):
        b, cell = cells1[r] // N_CELLS, cells1[r] % N_CELLS
        z, y, x = cell // (GRID * GRID), (cell // GRID) % GRID, cell % GRID
        _taps(idx1, r, b, z, y, x, m0, nk + b, False, zero1, False)
        n_bg1[b, _class27(z, y, x)] -= 1.0
    for r in range(r2):
        b, cell = cells2[r] // N_CELLS, cells2[r] % N_CELLS
        _taps(idx2, r, b, cell // (GRID * GRID), (cell // GRID) % GRID, cell % GRID, m1,
              r1 + b * N_CLASS1, True, zero2, False)
    for b in range(n_crops):
        for c in range(N_CLASS1):
            _taps(idx1, r1 + b * N_CLASS1 + c, b, rep3[c // 9], rep3[(c // 3) % 3], rep3[c % 3], m0,
                  nk + b, False, zero1, True)
        for c in range(N_CLASS2):
            _taps(idx2, r2 + b * N_CLASS2 + c, b, rep5[c // 25], rep5[(c // 5) % 5], rep5[c % 5], m1,
                  r1 + b * N_CLASS1, True, zero2, True)
    return idx1, cells1, idx2, cells2, m2, n_bg1


@dataclass
class RuleBook:
    """Tap rows of one batch. idx1 [R1 + 27B, 27]: per conv1 output row (D1 cells, then the 27
    background classes per crop) the table1 [K | B | zero] row of each tap; idx2 [R2 + 125B, 27]:
    the same for conv2 over table2 [R1 | 27B | zero]; cells1 [R1], cells2 [R2]: b * 24^3 + cell of
    the active rows; map2 [B * 24^3]: D2 row of a cell or -1; n_bg1 [B, 27]: background cells of
    each conv1 class."""
    idx1: np.ndarray
    cells1: np.ndarray
    idx2: np.ndarray
    cells2: np.ndarray
    map2: np.ndarray
    n_bg1: np.ndarray
    n_crops: int


def rulebook(keys: np.ndarray, n_crops: int) -> RuleBook:
    """keys [K] int64 b * 24^3 + cell of the occupied cells (distinct) -> RuleBook."""
    keys = np.ascontiguousarray(keys, np.int64)
    if keys.ndim != 1 or (keys.size and (keys.min() < 0 or keys.max() >= n_crops * N_CELLS)):
        raise ValueError(f"keys: expected a 1-D array in 0..{n_crops * N_CELLS - 1}, got shape {keys.shape}"
                         + (f", range {keys.min()}..{keys.max()}" if keys.size else ""))
    if np.unique(keys).size != keys.size:
        raise ValueError("keys: occupied cells must be distinct")
    return RuleBook(*_rulebook(keys, int(n_crops)), int(n_crops))


@njit(cache=True)
def _norm_table(h, row_crop, n_active, n_bg, groups, eps):
    """GroupNorm's z = (h - m) / sqrt(v + eps) of each row of h [Ra + B*V, C] (Ra active rows of crop
    row_crop[r], then V background rows per crop standing for n_bg[b, v] cells each) with the
    statistics over all cells, float64 two-pass -> table [Ra + B*V + 1, C + 1] float32: rows
    [z, 1], last row 0 (out of bounds)."""
    n_crops, nv = n_bg.shape
    c = h.shape[1]
    cg = c // groups
    n = float(N_CELLS * cg)
    # loops over (group, channel in group) instead of ch // cg: the same additions in the same order,
    # without an integer division per element
    mean = np.zeros((n_crops, groups), np.float64)
    for r in range(n_active):
        b = row_crop[r]
        for g in range(groups):
            for j in range(g * cg, (g + 1) * cg):
                mean[b, g] += h[r, j]
    for b in range(n_crops):
        for v in range(nv):
            r = n_active + b * nv + v
            w = n_bg[b, v]
            for g in range(groups):
                for j in range(g * cg, (g + 1) * cg):
                    mean[b, g] += w * h[r, j]
    mean /= n
    var = np.zeros((n_crops, groups), np.float64)
    for r in range(n_active):
        b = row_crop[r]
        for g in range(groups):
            for j in range(g * cg, (g + 1) * cg):
                d = h[r, j] - mean[b, g]
                var[b, g] += d * d
    for b in range(n_crops):
        for v in range(nv):
            r = n_active + b * nv + v
            w = n_bg[b, v]
            for g in range(groups):
                for j in range(g * cg, (g + 1) * cg):
                    d = h[r, j] - mean[b, g]
                    var[b, g] += w * d * d
    inv = 1.0 / np.sqrt(var / n + eps)
    out = np.empty((h.shape[0] + 1, c + 1), np.float32)
    for r in range(h.shape[0]):
        b = row_crop[r] if r < n_active else (r - n_active) // nv
        for g in range(groups):
            m, s = mean[b, g], inv[b, g]
            for j in range(g * cg, (g + 1) * cg):
                out[r, j] = (h[r, j] - m) * s
        out[r, c] = 1.0
    for ch in range(c + 1):
        out[h.shape[0], ch] = 0.0
    return out


@njit(cache=True, nogil=True)
def _tap_sum_rows(taps, idx, out, r0, r1):
    """out[r] = relu(sum_k taps[k, idx[r, k]]) for rows r0..r1-1 (taps [27, T, C], out [R, C])."""
    c = taps.shape[2]
    acc = np.empty(c, np.float32)
    for r in range(r0, r1):
        for ch in range(c):
            acc[ch] = 0.0
        for k in range(idx.shape[1]):
            src = idx[r, k]
            for ch in range(c):
                acc[ch] += taps[k, src, ch]
        for ch in range(c):
            out[r, ch] = max(acc[ch], np.float32(0.0))


def _tap_sum(taps, idx, run_workers: RunWorkers | None = None) -> np.ndarray:
    """[R, C] tap sums of taps [27, T, C] (`_tap_sum_rows`), in contiguous row blocks over run_workers'
    workers (independent rows: the same floats as one call)."""
    out = np.empty((idx.shape[0], taps.shape[2]), np.float32)
    n = idx.shape[0]

    def work(i, workers):
        _tap_sum_rows(taps, idx, out, n * i // workers, n * (i + 1) // workers)

    _run(work, run_workers)
    return out


def _run(work, run_workers: RunWorkers | None) -> None:
    """work(i, workers) over run_workers' workers, or work(0, 1) here when None."""
    if run_workers is None:
        work(0, 1)
    else:
        run_workers(work)


def _tap_major(taps: np.ndarray) -> np.ndarray:
    """A table GEMM's output as [27, T, C]: as is, or a view of a legacy [T, 27*C]."""
    if taps.ndim == 2:
        return taps.reshape(taps.shape[0], TAPS, -1).transpose(1, 0, 2)
    return taps


@njit(cache=True, nogil=True)
def _maxpool_crops(h2, map2, n_active, out, b0, b1):
    """MaxPool 2^3 of the conv2 output (active rows via map2, else the cell's class125 row after
    the n_active rows) of crops b0..b1-1 -> out [B, C, 12, 12, 12]."""
    c = h2.shape[1]
    rows = np.empty(8, np.int64)
    for b in range(b0, b1):
        for zo in range(POOLED):
            for yo in range(POOLED):
                for xo in range(POOLED):
                    k = 0
                    for dz in range(2):
                        z = 2 * zo + dz
                        for dy in range(2):
                            y = 2 * yo + dy
                            for dx in range(2):
                                x = 2 * xo + dx
                                r = map2[b * N_CELLS + (z * GRID + y) * GRID + x]
                                if r < 0:
                                    r = n_active + b * N_CLASS2 + (_class5(z) * 5 + _class5(y)) * 5 + _class5(x)
                                rows[k] = r
                                k += 1
                    for ch in range(c):
                        m = h2[rows[0], ch]
                        for k in range(1, 8):
                            v = h2[rows[k], ch]
                            if v > m:
                                m = v
                        out[b, ch, zo, yo, xo] = m


def _maxpool(h2, map2, n_active, n_crops, run_workers: RunWorkers | None = None) -> np.ndarray:
    """[B, C, 12, 12, 12] maxpool (`_maxpool_crops`), the crops split over run_workers' workers."""
    out = np.empty((n_crops, h2.shape[1], POOLED, POOLED, POOLED), np.float32)

    def work(i, workers):
        _maxpool_crops(h2, map2, n_active, out, n_crops * i // workers, n_crops * (i + 1) // workers)

    _run(work, run_workers)
    return out


def input_table(keys: np.ndarray, x: np.ndarray, n_crops: int, eps: float = EPS) -> np.ndarray:
    """GN1's table1 [K + B + 1, 33]: [z, 1] of the occupied cells, each crop's background, then 0."""
    h = np.concatenate([np.ascontiguousarray(x, np.float32), np.zeros((n_crops, x.shape[1]), np.float32)])
    crop = keys // N_CELLS
    n_bg = (N_CELLS - np.bincount(crop, minlength=n_crops)).astype(np.float64)[:, None]
    return _norm_table(h, crop, keys.shape[0], n_bg, GROUPS, eps)


def pooled_stage(keys: np.ndarray, x: np.ndarray, n_crops: int, gemm1: TableGemm, gemm2: TableGemm,
                 run_workers: RunWorkers | None = None) -> np.ndarray:
    """keys [K] int64 (b * 24^3 + cell, distinct), x [K, 32] their grid values (every other cell 0)
    -> maxpool(stage24(grid)) [B, 32, 12, 12, 12]. gemm1/gemm2 run `encoder_conv24_{1,2}`;
    run_workers (None: serial) splits the tap sums and the maxpool."""
    keys = np.ascontiguousarray(keys, np.int64)
    x = np.ascontiguousarray(x, np.float32)
    if x.ndim != 2 or x.shape[0] != keys.shape[0]:
        raise ValueError(f"x: expected [{keys.shape[0]}, C] (one row per key), got {x.shape}")
    book = rulebook(keys, n_crops)
    h1 = _tap_sum(_tap_major(gemm1(input_table(keys, x, n_crops))), book.idx1, run_workers)
    r1 = book.cells1.shape[0]
    t2 = _norm_table(h1, book.cells1 // N_CELLS, r1, book.n_bg1, GROUPS, EPS)
    h2 = _tap_sum(_tap_major(gemm2(t2)), book.idx2, run_workers)
    return _maxpool(h2, book.map2, book.cells2.shape[0], n_crops, run_workers)


def active_cells(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense grids [B, C, 24, 24, 24] -> (keys [K] of the cells with any nonzero channel, x [K, C])."""
    b, c = grid.shape[:2]
    flat = np.ascontiguousarray(grid, np.float32).reshape(b, c, N_CELLS)
    keys = np.flatnonzero((flat != 0).any(axis=1))
    return keys.astype(np.int64), np.ascontiguousarray(flat.transpose(0, 2, 1).reshape(b * N_CELLS, c)[keys])
