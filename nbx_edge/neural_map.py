"""NeuralMap: the growing voxel map (hash of voxel key -> slot) with latents and decoded occupancy.

Storage (numpy arrays, usable from numba):
- hash table ``table_keys`` / ``table_slots`` (open addressing, linear probing, load <= 1/2);
- per slot (every allocated voxel): ``slot_keys`` int64, ``qstate`` uint8 (what queries see:
  VOXEL_UNKNOWN, VOXEL_FREE, VOXEL_DECODED), ``hit`` bool (its cube held measured points),
  ``dense`` int32 (index into the dense arrays, -1 if never encoded);
- per dense entry (encoded voxels only): ``latent_sum`` float32 [128,6,6,6] (measured on the golden
  latents: a float16 sum would halve the 110 KB/voxel but its mean is off by 6e-3 / 2e-2 / 1.6e-1
  after 3 / 30 / 300 observations, decoded logits by 1e-3 / 3e-3 / 3e-2; 300 is 10 s of
  hovering at 30 Hz, so float32), ``count``
  int32 (N_v), ``weight_sum`` float32 [6,6,6] (per latent cell, the sum of the frames' weights:
  latent_sum is the weighted sum, see latent_cell_weights; = count for the plain mean), ``dirty``
  bool, decoded ``logits`` int16 [n,n,n] indexed [kx,ky,kz] (fixed point 1/1024, rounded up towards
  occupied: error < 1e-3, 2 bytes per node), ``node_hit`` bool [n,n,n] (the node is the nearest of a
  measured return), ``block_max`` int16 [nb,nb,nb] (max of each 5^3 node block,
  a measured node counting as +32767) and ``voxel_max`` int16.

Tri-state (architecture.md §5, paper Sec. 3.3): a key not in the table is unknown; a voxel
allocated as observed (crossed by sensor rays, no return) with N_v = 0 is free; a voxel whose cube
held measured returns (any valid pixel of a frame, not only the sample) but that was never encoded
(below the 5% threshold), or that is encoded but not yet decoded for the first time, stays unknown
(conservative: measured surface is never called free);
a decoded voxel is free per node where P_occ < tau_occ and no measured return has that node as
its nearest (``node_hit``, kept when EdgeConfig.measured_nodes_occupied), occupied elsewhere.

Threading: one writer (Edge holds its integrate lock) mutates latents freely; everything queries
read (table, qstate, dense, logits, node_hit, block_max, voxel_max) changes only inside ``publish``/
``allocate``, which the caller runs under the query lock. New slots start as VOXEL_UNKNOWN, which
queries cannot tell from an absent key, so allocation never exposes partial state.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nbx_edge.cell_pooling import GRID as ENCODER_GRID  # encoder cells per crop axis
from nbx_edge.geometry import pack_key

LATENT_SHAPE = (128, 6, 6, 6)
BLOCK = 5  # nodes per summary block edge
LOGIT_SCALE = 1024  # decoded logits are stored as int16 multiples of 1/1024 (|logit| <= 32)

VOXEL_UNKNOWN = np.uint8(0)
VOXEL_FREE = np.uint8(1)
VOXEL_DECODED = np.uint8(2)

EMPTY_KEY = np.int64(-1)


@njit(cache=True, nogil=True, inline="always")
def _hash(key, mask):
    h = key * np.int64(-7046029254386353131)
    return (h ^ (h >> np.int64(29))) & mask


@njit(cache=True, nogil=True)
def hash_lookup(table_keys, table_slots, key):
    """Slot of key, or -1."""
    mask = table_keys.shape[0] - 1
    idx = _hash(key, mask)
    while True:
        k = table_keys[idx]
        if k == key:
            return table_slots[idx]
        if k == EMPTY_KEY:
            return -1
        idx = (idx + 1) & mask


@njit(cache=True, nogil=True)
def hash_insert(table_keys, table_slots, key, slot):
    """Insert key -> slot (key must be absent and the table not full)."""
    mask = table_keys.shape[0] - 1
    idx = _hash(key, mask)
    while table_keys[idx] != EMPTY_KEY:
        idx = (idx + 1) & mask
    table_slots[idx] = slot
    table_keys[idx] = key


@njit(cache=True, nogil=True)
def lookup_many(table_keys, table_slots, keys):
    out = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        out[i] = hash_lookup(table_keys, table_slots, keys[i])
    return out


@njit(cache=True, nogil=True)
def _rehash(slot_keys, n_slots, capacity):
    table_keys = np.full(capacity, EMPTY_KEY)
    table_slots = np.full(capacity, np.int32(-1))
    for s in range(n_slots):
        hash_insert(table_keys, table_slots, slot_keys[s], np.int32(s))
    return table_keys, table_slots


@njit(cache=True, nogil=True)
def _insert_new(table_keys, table_slots, slot_keys, keys, n_slots):
    """Insert the absent keys of `keys`; returns the new slot count."""
    for i in range(keys.shape[0]):
        if hash_lookup(table_keys, table_slots, keys[i]) < 0:
            slot_keys[n_slots] = keys[i]
            hash_insert(table_keys, table_slots, keys[i], np.int32(n_slots))
            n_slots += 1
    return n_slots


def quantize_logits(logits: np.ndarray) -> np.ndarray:
    """float32 logits -> int16 fixed point (1/LOGIT_SCALE), rounded up (towards occupied), clipped."""
    q = np.ceil(np.asarray(logits, np.float32) * np.float32(LOGIT_SCALE))
    return np.clip(q, -32767, 32767).astype(np.int16)


def quantized_threshold(logit_tau: float) -> int:
    """Integer threshold: a stored node q is free iff q < quantized_threshold(logit(tau_occ))."""
    return int(np.ceil(logit_tau * LOGIT_SCALE))


@njit(cache=True, nogil=True)
def block_summary(logits, node_hit, nb):
    """Per-voxel block maxima [B,nb,nb,nb] and voxel maxima [B] (int16) of logits [B,n,n,n] int16,
    a measured node (node_hit [B,n,n,n]) counting as +32767 (the queries' cull: no free answer there)."""
    B, n = logits.shape[0], logits.shape[1]
    bm = np.full((B, nb, nb, nb), np.int16(-32768))
    vm = np.full(B, np.int16(-32768))
    for b in range(B):
        for x in range(n):
            for y in range(n):
                for z in range(n):
                    v = np.int16(32767) if node_hit[b, x, y, z] else logits[b, x, y, z]
                    bx, by, bz = x // BLOCK, y // BLOCK, z // BLOCK
                    if v > bm[b, bx, by, bz]:
                        bm[b, bx, by, bz] = v
                    if v > vm[b]:
                        vm[b] = v
    return bm, vm


@njit(cache=True, nogil=True)
def measured_nodes(xyz, origin, spacing, n, table_keys, table_slots, dense, node_hit):
    """Distinct flat node indices d n^3 + (kx n + ky) n + kz (ascending) of the nodes nearest to
    network-frame points xyz [N,3] (measured returns), in voxels with latent storage (dense d >= 0),
    not measured yet (node_hit [D,n,n,n]: the writer's view). A product with 1/t (not the queries'
    division) may round a point within an ulp of a node midpoint to the other node: both are within
    t sqrt(3)/2 of it, which is all is_free's guarantee needs."""
    inv = 1.0 / spacing
    flat_hit = node_hit.reshape(-1)
    out = np.empty(xyz.shape[0], np.int64)
    m = 0
    last_key = np.int64(-1)
    d = -1
    p0 = p1 = p2 = np.int64(-(1 << 62))
    for i in range(xyz.shape[0]):
        g0 = np.int64(np.floor((np.float64(xyz[i, 0]) - origin[0]) * inv + 0.5))
        g1 = np.int64(np.floor((np.float64(xyz[i, 1]) - origin[1]) * inv + 0.5))
        g2 = np.int64(np.floor((np.float64(xyz[i, 2]) - origin[2]) * inv + 0.5))
        if g0 == p0 and g1 == p1 and g2 == p2:  # neighbouring pixels mostly share a node
            continue
        p0, p1, p2 = g0, g1, g2
        v0, v1, v2 = g0 // n, g1 // n, g2 // n
        key = pack_key(v0, v1, v2)
        if key != last_key:  # ... and a voxel
            s = hash_lookup(table_keys, table_slots, key)
            d = dense[s] if s >= 0 else -1
            last_key = key
        if d < 0:
            continue
        f = ((np.int64(d) * n + (g0 - v0 * n)) * n + (g1 - v1 * n)) * n + (g2 - v2 * n)
        if not flat_hit[f]:
            out[m] = f
            m += 1
    return np.unique(out[:m])


@njit(cache=True, nogil=True)
def _mark_nodes(node_hit, block_max, voxel_max, nodes, n):
    """Set node_hit at flat nodes [M] and raise their block and voxel maxima to +32767."""
    flat_hit = node_hit.reshape(-1)
    n3 = n * n * n
    for f in nodes:
        flat_hit[f] = True
        d = f // n3
        r = f - d * n3
        x, y, z = r // (n * n), (r // n) % n, r % n
        block_max[d, x // BLOCK, y // BLOCK, z // BLOCK] = np.int16(32767)
        voxel_max[d] = np.int16(32767)


@njit(cache=True, nogil=True)
def _publish_states(qstate, hit, dense, hit_slots, observed_slots, encoded_slots):
    for s in hit_slots:
        hit[s] = True
        if qstate[s] == VOXEL_FREE:
            qstate[s] = VOXEL_UNKNOWN
    for s in encoded_slots:  # latents pending a first decode: not free any more
        if qstate[s] == VOXEL_FREE:
            qstate[s] = VOXEL_UNKNOWN
    for s in observed_slots:
        if qstate[s] == VOXEL_UNKNOWN and not hit[s] and dense[s] < 0:
            qstate[s] = VOXEL_FREE


@njit(cache=True)
def latent_cell_weights(points, crop_index, crop_lo, crop_hi, n_crops, unobserved_weight):
    """Per-frame weights [B,6,6,6] float32 ([z,y,x], latent memory order) of a frame's latents: 1 in
    the latent cells (0.2 m of the 1.2 m input volume) that hold one of the crop's points, else
    unobserved_weight. points [N,3] float32 (network frame), crop_index [N], crop_lo/hi [B,3]; the cell
    of a point is its encoder cell (cell_pooling.point_cells: float32 arithmetic and flat index as the
    reference, whose overflow cell marks nothing) pooled 4^3 -> 1.

    Why: a voxel is updated by every frame with > 5% of its points in the input volume, also by
    frames that saw none of a given corner of it; in a plain mean those frames' codes (which decode as
    empty there) dilute the frames that saw the surface, and the surface decodes free (a hole)."""
    side = LATENT_SHAPE[1]
    pool = ENCODER_GRID // side  # encoder cells per latent cell and axis
    w = np.full((n_crops, side, side, side), np.float32(unobserved_weight), np.float32)
    G = ENCODER_GRID
    g = np.float32(G)
    for i in range(points.shape[0]):
        c = crop_index[i]
        x0 = np.int64((points[i, 0] - crop_lo[c, 0]) / (crop_hi[c, 0] - crop_lo[c, 0]) * g)
        x1 = np.int64((points[i, 1] - crop_lo[c, 1]) / (crop_hi[c, 1] - crop_lo[c, 1]) * g)
        x2 = np.int64((points[i, 2] - crop_lo[c, 2]) / (crop_hi[c, 2] - crop_lo[c, 2]) * g)
        flat = x0 + G * (x1 + G * x2)
        if flat >= G * G * G:
            continue
        w[c, flat // (G * G) // pool, flat // G % G // pool, flat % G // pool] = np.float32(1.0)
    return w


class NeuralMap:
    """Voxel hash map; see the module docstring for layout, tri-state and threading rules."""

    def __init__(self, queries_per_axis: int = 25, capacity: int = 1024, dense_capacity: int = 64,
                 band_nodes: int = -1):
        """band_nodes >= 0: keep each voxel's raw decoded grid extended by band_nodes (+1 above) for
        boundary interpolation (``raw_ext`` [D, n + 2 e + 1]^3 int16, writer side only)."""
        self.n = int(queries_per_axis)
        self.band_nodes = int(band_nodes)
        self.nb = -(-self.n // BLOCK)
        self.n_slots = 0
        self.n_dense = 0
        self.slot_keys = np.empty(capacity, np.int64)
        self.qstate = np.zeros(capacity, np.uint8)
        self.hit = np.zeros(capacity, np.bool_)
        self.dense = np.full(capacity, -1, np.int32)
        self.table_keys, self.table_slots = _rehash(self.slot_keys, 0, _pow2(2 * capacity))
        self.dense_keys = np.empty(dense_capacity, np.int64)
        self.latent_sum = np.zeros((dense_capacity, *LATENT_SHAPE), np.float32)
        self.count = np.zeros(dense_capacity, np.int32)
        self.weight_sum = np.zeros((dense_capacity, *LATENT_SHAPE[1:]), np.float32)
        self.dirty = np.zeros(dense_capacity, np.bool_)
        self.logits = np.zeros((dense_capacity, self.n, self.n, self.n), np.int16)
        self.node_hit = np.zeros((dense_capacity, self.n, self.n, self.n), np.bool_)
        self.block_max = np.zeros((dense_capacity, self.nb, self.nb, self.nb), np.int16)
        self.voxel_max = np.full(dense_capacity, 32767, np.int16)
        m = self.n + 2 * self.band_nodes + 1 if self.band_nodes >= 0 else 0
        self.raw_ext = np.zeros((dense_capacity, m, m, m), np.int16)
        self.has_raw = np.zeros(dense_capacity, np.bool_)

    # --- lookup ---------------------------------------------------------------------------------
    def slots_of(self, keys: np.ndarray) -> np.ndarray:
        """Slots [K] int64 of keys [K] (-1 where absent)."""
        return lookup_many(self.table_keys, self.table_slots, np.ascontiguousarray(keys, np.int64))

    def query_arrays(self) -> tuple:
        """The arrays queries read, as one tuple (take it under the query lock)."""
        return (self.table_keys, self.table_slots, self.qstate, self.dense, self.logits, self.node_hit,
                self.block_max, self.voxel_max)

    # --- allocation (caller holds the query lock) -----------------------------------------------
    def allocate(self, keys: np.ndarray) -> np.ndarray:
        """Ensure every key has a slot (new ones VOXEL_UNKNOWN); returns their slots."""
        keys = np.ascontiguousarray(keys, np.int64)
        need = self.n_slots + keys.shape[0]
        if need > self.slot_keys.shape[0]:
            self._grow_slots(need)
        if 2 * need > self.table_keys.shape[0]:
            self.table_keys, self.table_slots = _rehash(self.slot_keys, self.n_slots, _pow2(4 * need))
        self.n_slots = _insert_new(self.table_keys, self.table_slots, self.slot_keys, keys, self.n_slots)
        return self.slots_of(keys)

    def allocate_dense(self, slots: np.ndarray) -> np.ndarray:
        """Ensure slots have latent storage; returns their dense indices."""
        new = [s for s in slots if self.dense[s] < 0]
        need = self.n_dense + len(new)
        if need > self.dense_keys.shape[0]:
            self._grow_dense(need)
        for s in new:
            d = self.n_dense
            self.dense_keys[d] = self.slot_keys[s]
            self.latent_sum[d] = 0.0
            self.count[d] = 0
            self.weight_sum[d] = 0.0
            self.dirty[d] = False
            self.voxel_max[d] = 32767
            self.node_hit[d] = False
            self.has_raw[d] = False
            self.dense[s] = d
            self.n_dense += 1
        return self.dense[slots].astype(np.int64)

    def _grow_slots(self, need):
        cap = max(need, 2 * self.slot_keys.shape[0])
        self.slot_keys = _resized(self.slot_keys, cap)
        self.qstate = _resized(self.qstate, cap)
        self.hit = _resized(self.hit, cap)
        self.dense = _resized(self.dense, cap, fill=-1)

    def _grow_dense(self, need):
        cap = max(need, 2 * self.dense_keys.shape[0])
        self.dense_keys = _resized(self.dense_keys, cap)
        self.latent_sum = _resized(self.latent_sum, cap)
        self.count = _resized(self.count, cap)
        self.weight_sum = _resized(self.weight_sum, cap)
        self.dirty = _resized(self.dirty, cap)
        self.logits = _resized(self.logits, cap)
        self.node_hit = _resized(self.node_hit, cap)
        self.block_max = _resized(self.block_max, cap)
        self.voxel_max = _resized(self.voxel_max, cap, fill=32767)
        self.raw_ext = _resized(self.raw_ext, cap)
        self.has_raw = _resized(self.has_raw, cap)

    # --- writer side ----------------------------------------------------------------------------
    def accumulate(self, dense_idx: np.ndarray, latents: np.ndarray, weights: np.ndarray | None = None) -> None:
        """latent_sum[d] += w z, weight_sum[d] += w, count[d] += 1, dirty[d] = True for latents [B,128,6,6,6]
        and per-cell weights [B,6,6,6] (None: 1 everywhere, the plain sum). Writer only; no query reads these."""
        if weights is None:
            self.latent_sum[dense_idx] += latents
            self.weight_sum[dense_idx] += np.float32(1.0)
        else:
            self.latent_sum[dense_idx] += latents * weights[:, None]
            self.weight_sum[dense_idx] += weights
        self.count[dense_idx] += 1
        self.dirty[dense_idx] = True

    def dirty_dense(self, limit: int = 0) -> np.ndarray:
        """Dense indices of dirty voxels (at most `limit` if > 0, oldest-index first)."""
        d = np.flatnonzero(self.dirty[: self.n_dense])
        return d[:limit] if limit > 0 else d

    def latent_mean(self, dense_idx: np.ndarray) -> np.ndarray:
        """latent_sum / weight_sum [B,128,6,6,6] float32 (the plain latent_sum / count when every weight was 1)."""
        return self.latent_sum[dense_idx] / self.weight_sum[dense_idx][:, None]

    # --- publication (caller holds the query lock) ----------------------------------------------
    def publish(self, hit_slots=None, observed_slots=None, dense_idx=None, logits_q=None,
                block_max=None, voxel_max=None, decoded_idx=None, encoded_slots=None, hit_nodes=None) -> None:
        """Make one frame's effect visible: hits, observed free voxels, new grids of dense_idx, new
        measured nodes (flat indices, measured_nodes).

        decoded_idx: the voxels whose decode this is (dirty cleared); default dense_idx.
        """
        if dense_idx is not None and len(dense_idx):
            self.logits[dense_idx] = logits_q
            self.block_max[dense_idx] = block_max
            self.voxel_max[dense_idx] = voxel_max
            self.dirty[dense_idx if decoded_idx is None else decoded_idx] = False
            slots = self.slots_of(self.dense_keys[dense_idx])
            self.qstate[slots] = VOXEL_DECODED
        if hit_nodes is not None and len(hit_nodes):
            _mark_nodes(self.node_hit, self.block_max, self.voxel_max, np.asarray(hit_nodes, np.int64), self.n)
        empty = np.empty(0, np.int64)
        _publish_states(self.qstate, self.hit, self.dense,
                        empty if hit_slots is None else np.asarray(hit_slots, np.int64),
                        empty if observed_slots is None else np.asarray(observed_slots, np.int64),
                        empty if encoded_slots is None else np.asarray(encoded_slots, np.int64))

    # --- eviction (memory bound) ------------------------------------------------------------
    def compacted(self, keep: np.ndarray) -> "NeuralMap":
        """A new map with only the slots where keep [n_slots] is True, same capacities and order.
        Dropped voxels are absent from it (unknown). Reads this map only: build it on the writer
        side, then swap it in under the query lock."""
        s = np.flatnonzero(keep[: self.n_slots])
        d_old = self.dense[s]
        keep_d = np.zeros(self.n_dense, np.bool_)
        keep_d[d_old[d_old >= 0]] = True
        d = np.flatnonzero(keep_d)
        remap = np.full(max(self.n_dense, 1), -1, np.int32)
        remap[d] = np.arange(d.shape[0], dtype=np.int32)
        out = NeuralMap(self.n, self.slot_keys.shape[0], self.dense_keys.shape[0], self.band_nodes)
        k, kd = s.shape[0], d.shape[0]
        for name in ("slot_keys", "qstate", "hit"):
            np.take(getattr(self, name), s, axis=0, out=getattr(out, name)[:k])
        out.dense[:k] = np.where(d_old >= 0, remap[np.maximum(d_old, 0)], -1)
        for name in ("dense_keys", "latent_sum", "count", "weight_sum", "dirty", "logits", "node_hit", "block_max",
                     "voxel_max", "raw_ext", "has_raw"):
            np.take(getattr(self, name), d, axis=0, out=getattr(out, name)[:kd])
        out.n_slots, out.n_dense = k, kd
        out.table_keys, out.table_slots = _rehash(out.slot_keys, k, self.table_keys.shape[0])
        return out

    # --- introspection --------------------------------------------------------------------------
    def state_counts(self) -> dict:
        q = self.qstate[: self.n_slots]
        return {"voxels_allocated": int(self.n_slots), "voxels_encoded": int(self.n_dense),
                "voxels_free": int(np.count_nonzero(q == VOXEL_FREE)),
                "voxels_decoded": int(np.count_nonzero(q == VOXEL_DECODED)),
                "voxels_unknown": int(np.count_nonzero(q == VOXEL_UNKNOWN)),
                "voxels_dirty": int(np.count_nonzero(self.dirty[: self.n_dense]))}

    def bytes_per_encoded_voxel(self) -> int:
        """Storage of one encoded voxel (latent sum, count, cell weights, flags, decoded grid, summaries)."""
        return int(self.latent_sum[0].nbytes + self.weight_sum[0].nbytes + self.logits[0].nbytes
                   + self.node_hit[0].nbytes + self.block_max[0].nbytes + self.voxel_max[0].nbytes + 4 + 1 + 8)

    def nbytes(self) -> int:
        """Bytes in use (allocated slots and dense entries; table at its capacity)."""
        per_slot = 8 + 1 + 1 + 4
        return int(self.n_slots * per_slot + self.n_dense * self.bytes_per_encoded_voxel()
                   + self.table_keys.nbytes + self.table_slots.nbytes)


def _pow2(n: int) -> int:
    p = 1
    while p < n:
        p *= 2
    return p


def _resized(a: np.ndarray, cap: int, fill=0) -> np.ndarray:
    out = np.full((cap, *a.shape[1:]), fill, a.dtype)
    out[: a.shape[0]] = a
    return out
