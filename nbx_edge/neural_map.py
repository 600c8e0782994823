"""NeuralMap: the growing voxel map (hash of voxel key -> slot) with latents, decoded occupancy and
node evidence.

Storage (numpy arrays, usable from numba), described once in ``NeuralMap.layout`` (which drives
init, growth, compaction and snapshots):
- hash table ``table_keys`` / ``table_slots`` (open addressing, linear probing, load <= 1/2);
- per slot (every allocated voxel): ``slot_keys`` int64, ``qstate`` uint8 (VOXEL_UNKNOWN,
  VOXEL_FREE, VOXEL_DECODED), ``hit`` bool (its cube held returns), ``dense`` int32 (index into the
  latent arrays, -1 if never encoded), ``ev`` int32 (index into the evidence arrays, -1 if none),
  and the query culls ``block_max`` int16 [nb,nb,nb] / ``voxel_max`` int16 (max over each 5^3 node
  block / the voxel of the node's cull value: its decoded logit, +32767 where the evidence makes it
  not free, -32768 where only evidence speaks and says free);
- per dense entry (encoded voxels): ``latent_sum`` float32 [128,6,6,6] (a float16 sum would halve the
  110 KB but its mean is off by 6e-3 / 2e-2 / 1.6e-1 after 3 / 30 / 300 observations), ``count`` int32
  (N_v), ``weight_sum`` float32 [6,6,6] (per latent cell, the sum of the frames' weights, see
  latent_cell_weights; = count for the plain mean), ``dirty`` bool, decoded ``logits`` int16 [n,n,n]
  indexed [kx,ky,kz] (fixed point 1/1024, rounded up towards occupied: error < 1e-3);
- per evidence entry (with EdgeConfig.measured_nodes_occupied, every allocated voxel: crossed by a
  ray, holding a return or encoded): ``evidence`` int8 [n,n,n],
  the node's clamped log-odds from this sensor's rays (EV_UNSEEN: no ray reached it), and the
  writer's per-frame scratch ``ev_scratch`` uint8 [n,n,n] and ``ev_touched`` uint8 (zero between frames).

Evidence (OctoMap-style, one update per node and frame, a hit winning over a miss): a node holding
any return of the frame is a hit, L = max(L, 0) + hit_logodds (so a return always makes its node
occupied); a node a sampled ray crosses is a miss, L - 1, except within the miss margin before the
ray's return, where the node only becomes seen (L = 0 if it was unseen). L is clamped to
[EV_MIN, 3 hit_logodds].

What queries read (queries.py), per node of voxel s:
- s absent -> UNKNOWN; qstate FREE (crossed by rays, no return, never encoded) without evidence -> FREE;
- with evidence: L unseen -> UNKNOWN; L > 0 -> OCCUPIED; L <= -k with k =
  EdgeConfig.evidence_clears_net_misses > 0 -> FREE; else the decoded net decides where the voxel is
  decoded (P_occ >= tau_occ -> OCCUPIED, else FREE) and evidence alone (FREE) where not;
- without evidence (EdgeConfig.measured_nodes_occupied false): the net where decoded, else UNKNOWN.

Threading: one writer (Edge holds its integrate lock) mutates latents and the scratch freely; what
queries read changes only in ``allocate``/``allocate_evidence``/``publish``, which the caller runs
under the query lock. New slots start VOXEL_UNKNOWN without evidence, which queries cannot tell from
an absent key, and new evidence entries start unseen, so allocation never exposes partial state.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nbx_edge.cell_pooling import GRID as ENCODER_GRID  # encoder cells per crop axis
from nbx_edge.config import EVIDENCE_FLOOR_MISSES
from nbx_edge.geometry import pack_key

LATENT_SHAPE = (128, 6, 6, 6)
BLOCK = 5  # nodes per summary block edge
LOGIT_SCALE = 1024  # decoded logits are stored as int16 multiples of 1/1024 (|logit| <= 32)

VOXEL_UNKNOWN = np.uint8(0)
VOXEL_FREE = np.uint8(1)
VOXEL_DECODED = np.uint8(2)

EV_UNSEEN = np.int8(-128)  # no ray reached the node
EV_MIN = -EVIDENCE_FLOOR_MISSES  # log-odds floor, in misses
CODE_SEEN, CODE_MISS, CODE_HIT = np.uint8(1), np.uint8(2), np.uint8(3)  # a node's update in one frame
CULL_OCCUPIED = np.int16(32767)  # block_max value of a node the evidence keeps from being free
CULL_FREE = np.int16(-32768)     # ... of a node only evidence speaks for, and says free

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
def cull_summary(evidence, has_evidence, logits, has_logits, nb, clear):
    """Per-voxel cull maxima (block_max [B,nb,nb,nb], voxel_max [B], int16) of B voxels: evidence
    [B,n,n,n] int8 (read where has_evidence [B]), decoded logits [B,n,n,n] int16 (where has_logits
    [B]). A node's value is CULL_OCCUPIED where its evidence is unseen or positive, CULL_FREE where it
    is at most clear (misses override the net), else its logit, else (evidence alone, free)
    CULL_FREE; a voxel with neither gives CULL_OCCUPIED everywhere."""
    B, n = evidence.shape[0], evidence.shape[1]
    bm = np.full((B, nb, nb, nb), CULL_FREE)
    vm = np.full(B, CULL_FREE)
    for b in range(B):
        for x in range(n):
            for y in range(n):
                for z in range(n):
                    L = evidence[b, x, y, z]
                    if has_evidence[b] and (L == EV_UNSEEN or L > 0):
                        v = CULL_OCCUPIED
                    elif has_evidence[b] and L <= clear:
                        v = CULL_FREE
                    elif has_logits[b]:
                        v = logits[b, x, y, z]
                    elif has_evidence[b]:
                        v = CULL_FREE
                    else:
                        v = CULL_OCCUPIED
                    bx, by, bz = x // BLOCK, y // BLOCK, z // BLOCK
                    if v > bm[b, bx, by, bz]:
                        bm[b, bx, by, bz] = v
                    if v > vm[b]:
                        vm[b] = v
    return bm, vm


@njit(cache=True, nogil=True, inline="always")
def _touch(touched, out, m, e):
    """Flag evidence entry e as touched this frame, appending it to out[:m] the first time; (out, m)."""
    if touched[e] == 0:
        touched[e] = 1
        if m == out.shape[0]:
            out = np.concatenate((out, np.empty(m, np.int64)))
        out[m] = e
        m += 1
    return out, m


@njit(cache=True, nogil=True, inline="always")
def _axis_setup(su, eu):
    """One axis of a DDA from su to eu (cell units): (start cell, step, first crossing t, t per cell, end cell)."""
    c = np.int64(np.floor(su))
    d = eu - su
    if d > 0:
        return c, np.int64(1), (c + 1 - su) / d, 1.0 / d, np.int64(np.floor(eu))
    if d < 0:
        return c, np.int64(-1), (su - c) / (-d), -1.0 / d, np.int64(np.floor(eu))
    return c, np.int64(0), np.inf, np.inf, np.int64(np.floor(eu))


@njit(cache=True, nogil=True)
def frame_evidence(returns, rays, sensor, origin, spacing, n, table_keys, table_slots, ev, scratch, touched,
                   margin_m, max_nodes_per_ray):
    """One frame's node codes, written into the writer's scratch [E,n,n,n] uint8 (zero before), in
    voxels with evidence storage; returns the evidence entries it touched [T] int64, ascending (their
    flags in touched [E] uint8, zero before, are set: evidence_rows clears both).

    Hits: the node nearest to each return, returns [N,3] (network frame, every valid pixel). Misses:
    the nodes whose cells the segment sensor [3] -> rays[i] ([M,3], the sampled points) crosses
    before its end node (3-D DDA over the node cells, at most max_nodes_per_ray steps; through a voxel
    without evidence in one step), a miss where the ray leaves the cell more than margin_m before its
    end, else seen. A node keeps its highest code
    of the frame (hit > miss > seen). A product with 1/t (not the queries' division) may round a
    return within an ulp of a node midpoint to the other node: both are within t sqrt(3)/2 of it,
    which is all is_free needs."""
    inv = 1.0 / spacing
    out = np.empty(64, np.int64)
    m = 0
    lv0 = lv1 = lv2 = np.int64(-(1 << 40))
    e = -1
    p0 = p1 = p2 = np.int64(-(1 << 62))
    for i in range(returns.shape[0]):
        g0 = np.int64(np.floor((np.float64(returns[i, 0]) - origin[0]) * inv + 0.5))
        g1 = np.int64(np.floor((np.float64(returns[i, 1]) - origin[1]) * inv + 0.5))
        g2 = np.int64(np.floor((np.float64(returns[i, 2]) - origin[2]) * inv + 0.5))
        if g0 == p0 and g1 == p1 and g2 == p2:  # neighbouring pixels mostly share a node
            continue
        p0, p1, p2 = g0, g1, g2
        v0, v1, v2 = g0 // n, g1 // n, g2 // n
        if v0 != lv0 or v1 != lv1 or v2 != lv2:  # ... and a voxel
            s = hash_lookup(table_keys, table_slots, pack_key(v0, v1, v2))
            e = ev[s] if s >= 0 else -1
            lv0, lv1, lv2 = v0, v1, v2
            if e >= 0:
                out, m = _touch(touched, out, m, e)
        if e >= 0:
            scratch[e, g0 - v0 * n, g1 - v1 * n, g2 - v2 * n] = CODE_HIT
    s0 = (sensor[0] - origin[0]) * inv + 0.5  # node cell g covers [g, g + 1) in these units
    s1 = (sensor[1] - origin[1]) * inv + 0.5
    s2 = (sensor[2] - origin[2]) * inv + 0.5
    for i in range(rays.shape[0]):
        # per axis: storage voxel vox (floor(cell / n)), cell within it loc, step, next crossing tmax, tdelta
        x0, st0, tm0, td0, x0end = _axis_setup(s0, (np.float64(rays[i, 0]) - origin[0]) * inv + 0.5)
        x1, st1, tm1, td1, x1end = _axis_setup(s1, (np.float64(rays[i, 1]) - origin[1]) * inv + 0.5)
        x2, st2, tm2, td2, x2end = _axis_setup(s2, (np.float64(rays[i, 2]) - origin[2]) * inv + 0.5)
        vx0, vx1, vx2 = x0 // n, x1 // n, x2 // n
        l0, l1, l2 = x0 - vx0 * n, x1 - vx1 * n, x2 - vx2 * n
        ev0, ev1, ev2 = x0end // n, x1end // n, x2end // n
        length = np.sqrt((rays[i, 0] - sensor[0]) ** 2 + (rays[i, 1] - sensor[1]) ** 2
                         + (rays[i, 2] - sensor[2]) ** 2) * inv
        t_stop = 1.0 - margin_m * inv / max(length, 1e-12)  # ray parameter where the margin starts
        new_voxel = True
        e = -1
        for _ in range(max_nodes_per_ray):
            if new_voxel:
                sl = hash_lookup(table_keys, table_slots, pack_key(vx0, vx1, vx2))
                e = ev[sl] if sl >= 0 else -1
                if e >= 0:
                    out, m = _touch(touched, out, m, e)
                new_voxel = False
            if e < 0:
                # no evidence here: jump to the first cell of the next voxel along the ray
                if vx0 == ev0 and vx1 == ev1 and vx2 == ev2:
                    break
                r0 = (n - 1 - l0 if st0 > 0 else l0) if st0 != 0 else 0
                r1 = (n - 1 - l1 if st1 > 0 else l1) if st1 != 0 else 0
                r2 = (n - 1 - l2 if st2 > 0 else l2) if st2 != 0 else 0
                t0 = tm0 + r0 * td0 if st0 != 0 else np.inf
                t1 = tm1 + r1 * td1 if st1 != 0 else np.inf
                t2 = tm2 + r2 * td2 if st2 != 0 else np.inf
                t_out = min(t0, t1, t2)
                if t_out > 1.0:
                    break
                a_out = 0 if t0 == t_out else (1 if t1 == t_out else 2)
                if a_out != 0 and st0 != 0 and tm0 < t_out:
                    k = min(np.int64((t_out - tm0) / td0) + 1, r0)  # crossings of this axis before t_out
                    l0 += k * st0
                    tm0 += k * td0
                if a_out != 1 and st1 != 0 and tm1 < t_out:
                    k = min(np.int64((t_out - tm1) / td1) + 1, r1)
                    l1 += k * st1
                    tm1 += k * td1
                if a_out != 2 and st2 != 0 and tm2 < t_out:
                    k = min(np.int64((t_out - tm2) / td2) + 1, r2)
                    l2 += k * st2
                    tm2 += k * td2
                if a_out == 0:
                    tm0 += (r0 + 1) * td0
                    vx0 += st0
                    l0 = 0 if st0 > 0 else n - 1
                elif a_out == 1:
                    tm1 += (r1 + 1) * td1
                    vx1 += st1
                    l1 = 0 if st1 > 0 else n - 1
                else:
                    tm2 += (r2 + 1) * td2
                    vx2 += st2
                    l2 = 0 if st2 > 0 else n - 1
                new_voxel = True
                continue
            if vx0 * n + l0 == x0end and vx1 * n + l1 == x1end and vx2 * n + l2 == x2end:
                break  # the end node: the return's, a hit
            t_exit = min(tm0, tm1, tm2)
            code = CODE_MISS if t_exit <= t_stop else CODE_SEEN
            if scratch[e, l0, l1, l2] < code:
                scratch[e, l0, l1, l2] = code
            if t_exit > 1.0:
                break
            if tm0 == t_exit:
                tm0 += td0
                l0 += st0
                if l0 == n or l0 < 0:
                    vx0 += st0
                    l0 = 0 if st0 > 0 else n - 1
                    new_voxel = True
            elif tm1 == t_exit:
                tm1 += td1
                l1 += st1
                if l1 == n or l1 < 0:
                    vx1 += st1
                    l1 = 0 if st1 > 0 else n - 1
                    new_voxel = True
            else:
                tm2 += td2
                l2 += st2
                if l2 == n or l2 < 0:
                    vx2 += st2
                    l2 = 0 if st2 > 0 else n - 1
                    new_voxel = True
    return np.sort(out[:m])


@njit(cache=True, nogil=True)
def evidence_rows(evidence, scratch, touched, entries, hit_logodds):
    """New evidence [T,n,n,n] int8 of entries [T] after the frame's codes in scratch (see the module
    docstring); clears those scratch rows and touched flags."""
    n = evidence.shape[1]
    top = 3 * hit_logodds
    out = np.empty((entries.shape[0], n, n, n), np.int8)
    for t in range(entries.shape[0]):
        e = entries[t]
        touched[e] = 0
        for x in range(n):
            for y in range(n):
                for z in range(n):
                    L = np.int64(evidence[e, x, y, z])
                    c = scratch[e, x, y, z]
                    if c == CODE_HIT:
                        L = min(max(L, 0) + hit_logodds, top)  # an unseen node counts as 0
                    elif c == CODE_MISS:
                        L = -1 if L == EV_UNSEEN else max(L - 1, EV_MIN)
                    elif c == CODE_SEEN and L == EV_UNSEEN:
                        L = 0
                    out[t, x, y, z] = np.int8(L)
                    scratch[e, x, y, z] = 0
    return out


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

    KINDS = ("slot", "dense", "evidence")  # what indexes an array: a slot, a dense entry, an evidence entry
    KEYS = {"slot": "slot_keys", "dense": "dense_keys", "evidence": "ev_keys"}  # each kind's voxel keys
    DERIVED = ("block_max", "voxel_max", "ev_scratch", "ev_touched")  # rebuilt, never saved

    def __init__(self, queries_per_axis: int = 25, capacity: int = 1024, dense_capacity: int = 64,
                 band_nodes: int = -1, evidence_capacity: int = 64, clears_net_misses: int = 0):
        """band_nodes >= 0: keep each voxel's raw decoded grid extended by band_nodes (+1 above) for
        boundary interpolation (``raw_ext`` [D, n + 2 e + 1]^3 int16, writer side only).
        clears_net_misses k > 0: a node whose evidence is at most -k reads free whatever the net decodes."""
        self.n = int(queries_per_axis)
        self.clears_net_misses = int(clears_net_misses)
        self.ev_clear = np.array([-k if (k := self.clears_net_misses) > 0 else EV_UNSEEN], np.int8)
        self.band_nodes = int(band_nodes)
        self.nb = -(-self.n // BLOCK)
        self.n_slots = self.n_dense = self.n_ev = 0
        caps = {"slot": capacity, "dense": dense_capacity, "evidence": evidence_capacity}
        for name, (kind, dtype, shape, fill) in self.layout().items():
            setattr(self, name, np.full((caps[kind], *shape), fill, dtype))
        self.table_keys, self.table_slots = _rehash(self.slot_keys, 0, _pow2(2 * capacity))

    def layout(self) -> dict:
        """{array name: (kind, dtype, per-entry shape, fill of a new entry)}: every per-voxel array."""
        n, nb = self.n, self.nb
        m = n + 2 * self.band_nodes + 1 if self.band_nodes >= 0 else 0
        return {
            "slot_keys": ("slot", np.int64, (), 0), "qstate": ("slot", np.uint8, (), VOXEL_UNKNOWN),
            "hit": ("slot", np.bool_, (), False), "dense": ("slot", np.int32, (), -1),
            "ev": ("slot", np.int32, (), -1), "block_max": ("slot", np.int16, (nb, nb, nb), CULL_OCCUPIED),
            "voxel_max": ("slot", np.int16, (), CULL_OCCUPIED),
            "dense_keys": ("dense", np.int64, (), 0), "latent_sum": ("dense", np.float32, LATENT_SHAPE, 0),
            "count": ("dense", np.int32, (), 0), "weight_sum": ("dense", np.float32, LATENT_SHAPE[1:], 0),
            "dirty": ("dense", np.bool_, (), False), "logits": ("dense", np.int16, (n, n, n), 0),
            "raw_ext": ("dense", np.int16, (m, m, m), 0), "has_raw": ("dense", np.bool_, (), False),
            "ev_keys": ("evidence", np.int64, (), 0), "evidence": ("evidence", np.int8, (n, n, n), EV_UNSEEN),
            "ev_scratch": ("evidence", np.uint8, (n, n, n), 0), "ev_touched": ("evidence", np.uint8, (), 0),
        }

    def _used(self, kind: str) -> int:
        return {"slot": self.n_slots, "dense": self.n_dense, "evidence": self.n_ev}[kind]

    # --- lookup ---------------------------------------------------------------------------------
    def slots_of(self, keys: np.ndarray) -> np.ndarray:
        """Slots [K] int64 of keys [K] (-1 where absent)."""
        return lookup_many(self.table_keys, self.table_slots, np.ascontiguousarray(keys, np.int64))

    def query_arrays(self) -> tuple:
        """The arrays queries read, as one tuple (take it under the query lock)."""
        return (self.table_keys, self.table_slots, self.qstate, self.dense, self.ev, self.logits, self.evidence,
                self.block_max, self.voxel_max, self.ev_clear)

    # --- allocation (caller holds the query lock) -----------------------------------------------
    def allocate(self, keys: np.ndarray) -> np.ndarray:
        """Ensure every key has a slot (new ones VOXEL_UNKNOWN); returns their slots."""
        keys = np.ascontiguousarray(keys, np.int64)
        need = self.n_slots + keys.shape[0]
        if need > self.slot_keys.shape[0]:
            self._grow("slot", need)
        if 2 * need > self.table_keys.shape[0]:
            self.table_keys, self.table_slots = _rehash(self.slot_keys, self.n_slots, _pow2(4 * need))
        self.n_slots = _insert_new(self.table_keys, self.table_slots, self.slot_keys, keys, self.n_slots)
        return self.slots_of(keys)

    def allocate_dense(self, slots: np.ndarray) -> np.ndarray:
        """Ensure slots have latent storage; returns their dense indices."""
        new = np.unique(np.asarray(slots, np.int64)[self.dense[slots] < 0])
        self.dense[new] = self._new_entries("dense", self.slot_keys[new])
        return self.dense[slots].astype(np.int64)

    def allocate_evidence(self, slots: np.ndarray) -> None:
        """Ensure slots have evidence storage (new entries unseen)."""
        new = np.unique(np.asarray(slots, np.int64)[self.ev[slots] < 0])
        self.ev[new] = self._new_entries("evidence", self.slot_keys[new])

    def _new_entries(self, kind: str, keys: np.ndarray) -> np.ndarray:
        """Append len(keys) fresh entries of kind (dense or evidence) with these voxel keys; their indices."""
        first = self._used(kind)
        need = first + keys.shape[0]
        if need > getattr(self, self.KEYS[kind]).shape[0]:
            self._grow(kind, need)
        idx = np.arange(first, need)
        for name, (k, _, _, fill) in self.layout().items():
            if k == kind:
                getattr(self, name)[idx] = fill
        getattr(self, self.KEYS[kind])[idx] = keys
        if kind == "dense":
            self.n_dense = need
        else:
            self.n_ev = need
        return idx.astype(np.int32)

    def _grow(self, kind: str, need: int) -> None:
        for name, (k, _, _, fill) in self.layout().items():
            if k == kind:
                a = getattr(self, name)
                setattr(self, name, _resized(a, max(need, 2 * a.shape[0]), fill))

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

    def stage(self, ev_entries=None, hit_logodds: int = 2, grids_idx=None, grids=None) -> dict:
        """Writer side, outside the query lock: the new evidence of the entries ev_entries [T] that
        frame_evidence touched (its codes in ev_scratch, cleared here), new decoded grids [G,n,n,n] of
        dense entries grids_idx [G], and the culls of every slot they change. Returns what publish writes."""
        ents = np.empty(0, np.int64) if ev_entries is None else np.asarray(ev_entries, np.int64)
        rows = evidence_rows(self.evidence, self.ev_scratch, self.ev_touched, ents, hit_logodds)
        gidx = np.empty(0, np.int64) if grids_idx is None else np.asarray(grids_idx, np.int64)
        g_slots = self.slots_of(self.dense_keys[gidx])
        slots = np.union1d(self.slots_of(self.ev_keys[ents]), g_slots)
        evid, has_evidence, lg, has_logits = self._cull_inputs(slots)
        if ents.size:
            evid[np.searchsorted(slots, self.slots_of(self.ev_keys[ents]))] = rows
        if gidx.size:
            where = np.searchsorted(slots, g_slots)
            lg[where] = grids
            has_logits[where] = True
        bm, vm = cull_summary(evid, has_evidence, lg, has_logits, self.nb, self.ev_clear[0])
        return {"ev_entries": ents, "ev_rows": rows, "grids_idx": gidx, "grids": grids, "slots": slots,
                "block_max": bm, "voxel_max": vm}

    # --- publication (caller holds the query lock) ----------------------------------------------
    def publish(self, staged: dict | None = None, hit_slots=None, observed_slots=None, decoded_idx=None,
                encoded_slots=None) -> None:
        """Make one frame's effect visible: ``stage``'s evidence, grids and culls, hits, observed free
        voxels; decoded_idx: the voxels whose decode this is (dirty cleared; default the staged grids')."""
        if staged is not None:
            if staged["ev_entries"].size:
                self.evidence[staged["ev_entries"]] = staged["ev_rows"]
            g = staged["grids_idx"]
            if g.size:
                self.logits[g] = staged["grids"]
                self.dirty[g if decoded_idx is None else decoded_idx] = False
                self.qstate[self.slots_of(self.dense_keys[g])] = VOXEL_DECODED
            self.block_max[staged["slots"]] = staged["block_max"]
            self.voxel_max[staged["slots"]] = staged["voxel_max"]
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
        out = NeuralMap(self.n, self.slot_keys.shape[0], self.dense_keys.shape[0], self.band_nodes,
                        self.ev_keys.shape[0], self.clears_net_misses)
        rows = {"slot": s}
        for kind, index in (("dense", "dense"), ("evidence", "ev")):
            old = getattr(self, index)[s]
            kept = np.sort(old[old >= 0])
            remap = np.full(max(self._used(kind), 1), -1, np.int32)
            remap[kept] = np.arange(kept.shape[0], dtype=np.int32)
            rows[kind] = kept
            getattr(out, index)[: s.shape[0]] = np.where(old >= 0, remap[np.maximum(old, 0)], -1)
        for name, (kind, _, _, _) in self.layout().items():
            if name not in ("dense", "ev"):
                r = rows[kind]
                np.take(getattr(self, name), r, axis=0, out=getattr(out, name)[: r.shape[0]])
        out.n_slots, out.n_dense, out.n_ev = s.shape[0], rows["dense"].shape[0], rows["evidence"].shape[0]
        out.table_keys, out.table_slots = _rehash(out.slot_keys, out.n_slots, self.table_keys.shape[0])
        return out

    # --- snapshots ------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Copies of every saved array (derived ones left out), trimmed to the entries in use."""
        return {name: getattr(self, name)[: self._used(kind)].copy()
                for name, (kind, _, _, _) in self.layout().items() if name not in self.DERIVED}

    def restore(self, arrays: dict) -> None:
        """Load snapshot() arrays into this empty map (caller holds the query lock); ValueError names
        what does not fit. Culls are rebuilt."""
        lay = self.layout()
        missing = sorted(set(lay) - set(self.DERIVED) - set(arrays))
        if missing:
            raise ValueError(f"lacks arrays {missing}")
        used = {kind: arrays[self.KEYS[kind]].shape[0] for kind in self.KINDS}
        for name, (kind, dtype, shape, _) in lay.items():
            if name in self.DERIVED:
                continue
            a = arrays[name]
            if a.shape != (used[kind], *shape) or a.dtype != dtype:
                raise ValueError(f"array {name} must be {np.dtype(dtype).name} {[used[kind], *shape]}, got "
                                 f"{a.dtype} {list(a.shape)}")
        for index, kind in (("dense", "dense"), ("ev", "evidence")):
            if not (np.all(arrays[index] < used[kind]) and np.all(arrays[index] >= -1)):
                raise ValueError(f"{index} indices out of range")
        slots = self.allocate(arrays["slot_keys"])
        if not np.array_equal(slots, np.arange(used["slot"])):
            raise ValueError("duplicate voxel keys")
        for kind in ("dense", "evidence"):
            if used[kind] > getattr(self, self.KEYS[kind]).shape[0]:
                self._grow(kind, used[kind])
        self.n_dense, self.n_ev = used["dense"], used["evidence"]
        for name, (kind, _, _, _) in lay.items():
            if name not in self.DERIVED:
                getattr(self, name)[: used[kind]] = arrays[name]
        self.ev_scratch[: self.n_ev] = 0
        self.ev_touched[: self.n_ev] = 0
        self.refresh_culls(np.arange(self.n_slots))

    def _cull_inputs(self, slots: np.ndarray):
        """Copies of the stored (evidence [S,n,n,n], has_evidence [S], logits [S,n,n,n], decoded [S]) of slots."""
        e, d = self.ev[slots].astype(np.int64), self.dense[slots].astype(np.int64)
        shape = (len(slots), self.n, self.n, self.n)
        evid = self.evidence[np.maximum(e, 0)] if self.n_ev else np.full(shape, EV_UNSEEN, np.int8)
        lg = self.logits[np.maximum(d, 0)] if self.n_dense else np.zeros(shape, np.int16)
        return evid, e >= 0, lg, self.qstate[slots] == VOXEL_DECODED

    def refresh_culls(self, slots: np.ndarray, batch: int = 256) -> None:
        """Recompute block_max / voxel_max of slots from the stored evidence and logits (batch slots at
        a time: the copies take about 47 KB per slot)."""
        slots = np.asarray(slots, np.int64)
        for i in range(0, len(slots), batch):
            s = slots[i:i + batch]
            self.block_max[s], self.voxel_max[s] = cull_summary(*self._cull_inputs(s), self.nb, self.ev_clear[0])

    # --- introspection --------------------------------------------------------------------------
    def state_counts(self) -> dict:
        q = self.qstate[: self.n_slots]
        return {"voxels_allocated": int(self.n_slots), "voxels_encoded": int(self.n_dense),
                "voxels_with_evidence": int(self.n_ev),
                "voxels_free": int(np.count_nonzero(q == VOXEL_FREE)),
                "voxels_decoded": int(np.count_nonzero(q == VOXEL_DECODED)),
                "voxels_unknown": int(np.count_nonzero(q == VOXEL_UNKNOWN)),
                "voxels_dirty": int(np.count_nonzero(self.dirty[: self.n_dense]))}

    def entry_bytes(self) -> dict:
        """Bytes of one entry of each kind (slot, dense, evidence), every array of the layout."""
        out = dict.fromkeys(self.KINDS, 0)
        for kind, dtype, shape, _ in self.layout().values():
            out[kind] += int(np.dtype(dtype).itemsize * np.prod(shape, dtype=np.int64))
        return out

    def bytes_per_encoded_voxel(self) -> int:
        """Storage of one encoded voxel: its slot, latent and evidence entries."""
        return int(sum(self.entry_bytes().values()))

    def nbytes(self) -> int:
        """Bytes in use (allocated entries; table at its capacity)."""
        b = self.entry_bytes()
        return int(self.n_slots * b["slot"] + self.n_dense * b["dense"] + self.n_ev * b["evidence"]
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
