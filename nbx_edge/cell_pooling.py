"""The encoder's per-cell pooling, done by numba between the PointNet's ONNX graphs (no scatters).

Binning as the reference: pn = (p - lo) / (hi - lo) in float32, cell = ix + 24 (iy + 24 iz) with
ix = int(pn_x * 24) (no per-axis clamp, so pn_x == 1 wraps into the next row), > 24^3 clamped to
24^3 (the overflow cell: pooled, feeds no grid cell). A pooling slot is an occupied (crop, cell).

Sharing: the PointNet's output for a point depends only on its coordinates (world pos-enc) and on
the point multiset of its slot, so slots holding the same multiset (the same world cell seen by
overlapping crops) give identical features: they are merged into one segment and each point is run
once per segment, not once per crop. Points are identified by their float32 bit patterns; slots
are compared point by point, so float rounding that bins a boundary point differently per crop
only prevents a merge, never makes a wrong one.

A plan (`pooling_plan`) orders the PointNet's rows by segment: segment s owns rows
seg_start[s]:seg_start[s+1]; row r is unique point row_point[r]. Segment max / mean are then plain
deterministic loops (ORT's ScatterND reductions race between intra-op threads; its ScatterElements took
60 of the 216 ms of the single-graph encoder on 8 crops).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

GRID = 24
N_CELLS = GRID ** 3


@dataclass
class PoolingPlan:
    """points [P,3] unique points; row_point [R] (row -> unique point), seg_start [S+1] (segment s =
    rows seg_start[s]:seg_start[s+1]); grid_cell [K] (b * 24^3 + cell) fed by segment grid_seg [K];
    n_crops B."""
    points: np.ndarray
    row_point: np.ndarray
    seg_start: np.ndarray
    grid_cell: np.ndarray
    grid_seg: np.ndarray
    n_crops: int


def point_cells(points: np.ndarray, crop_index: np.ndarray, crop_lo: np.ndarray, crop_hi: np.ndarray) -> np.ndarray:
    """[N] reference cell (0..24^3) of each point in its crop (float32 arithmetic as the reference)."""
    lo = crop_lo[crop_index]
    pn = (points - lo) / (crop_hi[crop_index] - lo)
    x = (pn * np.float32(GRID)).astype(np.int64)
    return np.minimum(x[:, 0] + GRID * (x[:, 1] + GRID * x[:, 2]), N_CELLS)


@njit(cache=True)
def _unique_points(bits):
    """bits [N,3] uint32 (float32 bit patterns) -> (uid [N], first row of each unique point [P])."""
    n = bits.shape[0]
    cap = 16
    while cap < 2 * n:
        cap *= 2
    mask = np.uint64(cap - 1)
    table = np.full(cap, -1, np.int64)
    uid = np.empty(n, np.int64)
    first = np.empty(n, np.int64)
    p = 0
    for i in range(n):
        h = (np.uint64(bits[i, 0]) * np.uint64(0x9E3779B97F4A7C15)
             ^ np.uint64(bits[i, 1]) * np.uint64(0xC2B2AE3D27D4EB4F)
             ^ np.uint64(bits[i, 2]) * np.uint64(0x165667B19E3779F9))
        j = (h ^ (h >> np.uint64(29))) & mask
        while True:
            t = table[j]
            if t < 0:
                table[j] = p
                first[p] = i
                uid[i] = p
                p += 1
                break
            r = first[t]
            if bits[r, 0] == bits[i, 0] and bits[r, 1] == bits[i, 1] and bits[r, 2] == bits[i, 2]:
                uid[i] = t
                break
            j = (j + np.uint64(1)) & mask
    return uid, first[:p]


@njit(cache=True)
def _plan(key, uid, n_crops, n_unique, share):
    """key [N] = crop * (24^3 + 1) + cell, uid [N] unique point of each row -> (row_point [R],
    seg_start [S+1], grid_cell [K], grid_seg [K])."""
    stride = N_CELLS + 1
    n = key.shape[0]
    slot_of = np.full(n_crops * stride, -1, np.int64)
    slot = np.empty(n, np.int64)
    slot_key = np.empty(n, np.int64)
    u = 0
    for i in range(n):
        k = key[i]
        if slot_of[k] < 0:
            slot_of[k] = u
            slot_key[u] = k
            u += 1
        slot[i] = slot_of[k]
    start = np.zeros(u + 1, np.int64)                 # counting sort of the rows by slot
    for i in range(n):
        start[slot[i] + 1] += 1
    for s in range(u):
        start[s + 1] += start[s]
    fill = start[:u].copy()
    members = np.empty(n, np.int64)
    for i in range(n):
        members[fill[slot[i]]] = uid[i]
        fill[slot[i]] += 1
    for s in range(u):                                 # each slot's points in uid order
        if start[s + 1] - start[s] > 32:
            members[start[s]:start[s + 1]] = np.sort(members[start[s]:start[s + 1]])
            continue
        for a in range(start[s] + 1, start[s + 1]):     # insertion sort: a few points per cell
            v = members[a]
            b = a - 1
            while b >= start[s] and members[b] > v:
                members[b + 1] = members[b]
                b -= 1
            members[b + 1] = v
    seg = np.empty(u, np.int64)                        # slot -> segment
    seg_slot = np.empty(u, np.int64)                   # segment -> its first slot
    head = np.full(n_unique, -1, np.int64)             # chains of segments by their smallest point
    chain = np.full(u, -1, np.int64)
    n_seg = 0
    n_rows = 0
    for s in range(u):
        a, m = start[s], start[s + 1] - start[s]
        found = -1
        if share:
            g = head[members[a]]
            while g >= 0 and found < 0:
                t = seg_slot[g]
                if start[t + 1] - start[t] == m:
                    same = True
                    for d in range(m):
                        if members[start[t] + d] != members[a + d]:
                            same = False
                            break
                    if same:
                        found = g
                g = chain[g]
        if found < 0:
            found = n_seg
            seg_slot[n_seg] = s
            chain[n_seg] = head[members[a]]
            head[members[a]] = n_seg
            n_seg += 1
            n_rows += m
        seg[s] = found
    seg_start = np.empty(n_seg + 1, np.int64)
    row_point = np.empty(n_rows, np.int64)
    r = 0
    for g in range(n_seg):
        seg_start[g] = r
        t = seg_slot[g]
        for a in range(start[t], start[t + 1]):
            row_point[r] = members[a]
            r += 1
    seg_start[n_seg] = r
    k = 0
    for s in range(u):
        if slot_key[s] % stride < N_CELLS:
            k += 1
    grid_cell = np.empty(k, np.int64)
    grid_seg = np.empty(k, np.int64)
    k = 0
    for s in range(u):
        b, cell = slot_key[s] // stride, slot_key[s] % stride
        if cell < N_CELLS:
            grid_cell[k] = b * N_CELLS + cell
            grid_seg[k] = seg[s]
            k += 1
    return row_point, seg_start, grid_cell, grid_seg


def pooling_plan(points: np.ndarray, crop_index: np.ndarray, crop_lo: np.ndarray, crop_hi: np.ndarray,
                 share: bool = True) -> PoolingPlan:
    """points [N,3] float32 world, crop_index [N] int64, crop_lo/hi [B,3] float32 -> PoolingPlan.
    share=False keeps one segment per occupied (crop, cell) and one row per input row (the
    reference's computation, for tests)."""
    cells = point_cells(points, crop_index, crop_lo, crop_hi)
    key = crop_index * (N_CELLS + 1) + cells
    if share:
        uid, first = _unique_points(np.ascontiguousarray(points).view(np.uint32))
    else:
        uid, first = np.arange(points.shape[0], dtype=np.int64), np.arange(points.shape[0], dtype=np.int64)
    row_point, seg_start, grid_cell, grid_seg = _plan(key, uid, crop_lo.shape[0], first.shape[0], share)
    return PoolingPlan(np.ascontiguousarray(points[first]), row_point, seg_start, grid_cell, grid_seg,
                       crop_lo.shape[0])


@njit(cache=True, nogil=True)
def _pool_concat(net, row_src, seg_start, out):
    """out[r] = [net[row_src[r]], max over the rows of r's segment] ([R, 2C]); nogil: the PointNet
    workers run it on their chunks."""
    c = net.shape[1]
    m = np.empty(c, np.float32)
    for s in range(seg_start.shape[0] - 1):
        a, b = seg_start[s], seg_start[s + 1]
        for ch in range(c):
            m[ch] = -np.inf
        for r in range(a, b):
            src = row_src[r]
            for ch in range(c):
                v = net[src, ch]
                out[r, ch] = v
                if v > m[ch]:
                    m[ch] = v
        for r in range(a, b):
            for ch in range(c):
                out[r, c + ch] = m[ch]
    return out


@dataclass
class RowChunk:
    """Rows r0:r1 of a plan, whole segments only: seg_start [S_c+1] the chunk's segment starts
    relative to r0 (so a chunk pools like a plan of its own)."""
    r0: int
    r1: int
    seg_start: np.ndarray


def row_chunks(plan: PoolingPlan, rows: int) -> list[RowChunk]:
    """The plan's rows cut into chunks of about `rows` rows at segment boundaries (a chunk ends at the
    first boundary at or past each multiple of `rows`; one segment longer than that is one chunk)."""
    seg = plan.seg_start
    n_rows = int(seg[-1])
    cuts = np.unique(np.concatenate([[0], np.searchsorted(seg, np.arange(rows, n_rows, rows)), [seg.shape[0] - 1]]))
    return [RowChunk(int(seg[a]), int(seg[b]), seg[a:b + 1] - seg[a]) for a, b in zip(cuts[:-1], cuts[1:])]


def pool_concat_chunk(net: np.ndarray, row_src: np.ndarray, chunk: RowChunk) -> np.ndarray:
    """The next ResNet block's input for one chunk: [r1 - r0, 2C], each row's features and its
    segment's max, from net rows row_src [r1 - r0] (plan.row_point[r0:r1] on block 0's per-point
    output, else arange over the chunk's own [r1 - r0, C] rows). nogil."""
    out = np.empty((chunk.r1 - chunk.r0, 2 * net.shape[1]), np.float32)
    return _pool_concat(np.ascontiguousarray(net, np.float32), row_src, chunk.seg_start, out)


@njit(cache=True)
def _segment_means(feat, seg_start):
    """[S, C] per-segment mean of feat [R, C] (float32 sums in row order)."""
    c = feat.shape[1]
    n_seg = seg_start.shape[0] - 1
    mean = np.zeros((n_seg, c), np.float32)
    for s in range(n_seg):
        a, b = seg_start[s], seg_start[s + 1]
        for r in range(a, b):
            for ch in range(c):
                mean[s, ch] += feat[r, ch]
        cnt = np.float32(b - a)
        for ch in range(c):
            mean[s, ch] = mean[s, ch] / cnt
    return mean


@njit(cache=True)
def _mean_grid(feat, seg_start, grid_cell, grid_seg, grid):
    """grid [B,C,24^3] (zeros) <- per-segment mean of feat [R,C]."""
    c = feat.shape[1]
    mean = _segment_means(feat, seg_start)
    for k in range(grid_cell.shape[0]):
        b, cell = grid_cell[k] // N_CELLS, grid_cell[k] % N_CELLS
        g = grid_seg[k]
        for ch in range(c):
            grid[b, ch, cell] = mean[g, ch]
    return grid


def mean_grid(feat: np.ndarray, plan: PoolingPlan) -> np.ndarray:
    """Scatter-mean of the point features [R,C] into the crops' grids [B,C,24,24,24] ([C,z,y,x]),
    empty cells 0."""
    grid = np.zeros((plan.n_crops, feat.shape[1], N_CELLS), np.float32)
    _mean_grid(np.ascontiguousarray(feat, np.float32), plan.seg_start, plan.grid_cell, plan.grid_seg, grid)
    return grid.reshape(plan.n_crops, feat.shape[1], GRID, GRID, GRID)


def mean_cells(feat: np.ndarray, plan: PoolingPlan) -> tuple[np.ndarray, np.ndarray]:
    """The scatter-mean of `mean_grid` on the occupied cells only: (keys [K] b * 24^3 + cell,
    values [K, C]), the same float32 values."""
    mean = _segment_means(np.ascontiguousarray(feat, np.float32), plan.seg_start)
    return plan.grid_cell, mean[plan.grid_seg]
