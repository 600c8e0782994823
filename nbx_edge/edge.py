"""Edge: the public in-process API of the mapping runtime (integrate frames, answer planners).

Frames: every pose, point, segment and direction passed in or returned is in the configured map
frame (``EdgeConfig.map_frame``, local NED by default), in metres; ``T_map_cam`` maps camera
optical points (x right, y down, z forward) into the map frame. Internally the map lives in the
y-up network frame (``EdgeConfig.network_from_map``).

Threading: one thread integrates (``integrate``/``integrate_points``/``flush``/``save`` serialise
on a writer lock); any number of threads may query (``occupancy``/``is_free``/``is_free_batch``/
``ray_ranges``) at any time. Encoding and decoding run outside the query lock (onnxruntime and the
numba kernels release the GIL); each frame's result is published under a short lock, so queries
never wait for a frame and always see the last complete state. ``set_tau_occ`` may be called from
any thread (it swaps the threshold under the query lock). Within a frame, one helper thread runs the
ray carving and most of the returns' voxel keys beside the binning, half of the depth projection,
and the node evidence (hits and misses) beside the encoder (pure nogil kernels; the writer collects them
before anything they read changes).
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from nbx_edge import boundary
from nbx_edge import geometry as geo
from nbx_edge import neural_map as nm
from nbx_edge import queries as qry
from nbx_edge.config import EdgeConfig
from nbx_edge.frames import rigid_transform
from nbx_edge.intrinsics import Intrinsics
from nbx_edge.neural_map import NeuralMap, quantize_logits, quantized_threshold
from nbx_edge.pending import PendingPoints

UNKNOWN = int(qry.UNKNOWN)
FREE = int(qry.FREE)
OCCUPIED = int(qry.OCCUPIED)

# most voxels per fusion+decoder call; a frame's dirty voxels go in calls of about equal size
# (`_decode_batches`): 9 voxels as 8 + 1 left the single voxel off the crop lanes (Nets: a batch of 1 runs
# on intra-op threads); up to 16 in one call gives each of 2 lanes up to 8
DECODE_CHUNK = 16
MAX_VOXELS_PER_RAY = 4096
MAX_NODES_PER_RAY = 4096
STAGES = ("sample", "bin", "allocate", "evidence", "encode", "fuse", "decode", "blend_summary", "publish")


def get_nets(config: EdgeConfig, models=None):
    """The nets to use: a loaded Nets object, a model directory, or None (config / bundled)."""
    if models is not None and not isinstance(models, (str, Path)):
        return models
    from nbx_edge.nets import Nets, default_model_dir

    model_dir = models if models is not None else (config.model_dir or default_model_dir())
    return Nets.load(model_dir, precision=config.model_precision, threads=config.inference_threads)


class Edge:
    """A growing NeuralBlox map with planner queries. See the module docstring for frames/threads."""

    def __init__(self, config: EdgeConfig | None = None, models=None):
        self.config = config if config is not None else EdgeConfig()
        self.config.validate()
        self.nets = get_nets(self.config, models)
        self._query_lock = threading.Lock()
        self.set_tau_occ(self.config.tau_occ if self.config.tau_occ is not None
                         else float(getattr(self.nets, "tau_occ", 0.05)))
        self._T_net_map = np.ascontiguousarray(self.config.network_from_map, np.float64)
        self._T_map_net = np.ascontiguousarray(self.config.map_from_network, np.float64)
        self._origin = np.asarray(self.config.lattice_origin_net_m, np.float64)
        self._spacing = self.config.query_spacing_m
        self._n = self.config.queries_per_axis
        self.map = NeuralMap(self._n, band_nodes=boundary.band_nodes(self.config),
                             clears_net_misses=self.config.evidence_clears_net_misses)
        self._write_lock = threading.RLock()
        self._helper = ThreadPoolExecutor(1, thread_name_prefix="nbx-front")   # see the module docstring
        self._returns_buf = np.empty((0, 3), np.float64)   # integrate's per-frame returns (writer only)
        self._pending = PendingPoints()                     # under-threshold voxels' points (writer only)
        self._frames = 0
        self._points = 0
        self._voxels_encoded_total = 0
        self._voxels_decoded_total = 0
        self._voxels_evicted_total = 0
        self._last_stamp = None
        # every stage key exists from the start, so stats() can read them while a frame runs
        self._time_s = defaultdict(float, {k: 0.0 for k in STAGES})
        self._time_n = defaultdict(int, {k: 0 for k in STAGES})
        self._warm_up_kernels()

    def _warm_up_kernels(self) -> None:
        """Compile (or load from the numba cache) every kernel before the first frame arrives."""
        cfg = self.config
        pts = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5]], np.float32)
        geo.bin_points(pts, self._origin, cfg.voxel_size_m, cfg.input_size_m, cfg.voxel_update_threshold)
        geo.voxel_keys_of_points(pts, self._origin, cfg.voxel_size_m)
        geo.carve_rays(pts, np.zeros(3), self._origin, cfg.voxel_size_m, 8)
        buf = np.empty((1, 3), np.float64)
        for depth in (np.ones((2, 2), np.uint16), np.ones((2, 2), np.float32)):   # integrate's two depth types
            pix = geo.valid_pixels(depth, 1.0, 0.0, 3.0)
            geo.depth_points_into(depth, pix[:1], 1.0, 1.0, 1.0, 0.0, 0.0, np.eye(4), buf, 0, 1)
        geo.voxel_keys_of_points(buf, self._origin, cfg.voxel_size_m)          # integrate's float64 returns
        geo.sample_without_replacement(4, 2, 0)
        for p in (pts, buf):                                     # integrate_points' float32 or float64 input
            geo.transform_points_f32(np.eye(4), p)
        geo.transform_points_f64(np.eye(4), buf)
        ijk = geo.unpack_keys(np.zeros(1, np.int64))
        geo.pack_keys(ijk)
        _, _, ilo, ihi = geo.voxel_bounds(ijk, self._origin, cfg.voxel_size_m, cfg.input_size_m)
        nm.latent_cell_weights(pts, np.zeros(pts.shape[0], np.int64), ilo, ihi, ijk.shape[0],
                               np.float32(cfg.latent_unobserved_weight))
        geo.points_in_volumes(pts, ilo, ihi)
        scratch = NeuralMap(self._n, capacity=4, dense_capacity=1, band_nodes=self.map.band_nodes,
                            evidence_capacity=1, clears_net_misses=self.map.clears_net_misses)
        slot = scratch.allocate(geo.pack_keys(np.zeros((1, 3), np.int64)))  # its hash insert and lookup
        scratch.allocate_evidence(slot)                        # voxel (0,0,0) holds pts: the update kernels run
        for returns in (pts, pts.astype(np.float64)):  # integrate_points' and integrate's
            touched = nm.frame_evidence(returns, pts, np.zeros(3), self._origin, self._spacing, self._n,
                                        scratch.table_keys, scratch.table_slots, scratch.ev, scratch.ev_scratch,
                                        scratch.ev_touched, cfg.evidence_miss_margin_m, 8)
        scratch.publish(scratch.stage(touched, cfg.evidence_hit_logodds), np.zeros(0, np.int64), np.zeros(0, np.int64))
        if scratch.band_nodes >= 0:                            # boundary interpolation's blending
            boundary.neighbours_to_reblend(ijk, scratch.table_keys, scratch.table_slots, scratch.dense,
                                           scratch.has_raw)
            boundary.blend(ijk[:0], scratch.table_keys, scratch.table_slots, scratch.dense, scratch.has_raw,
                           scratch.raw_ext, self._n, scratch.band_nodes, 0.5)
        maps = scratch.query_arrays()
        seg = np.zeros((1, 2, 3))
        qry.is_free_batch(maps, seg, 0.1, False, self._origin, self._spacing, self._n, self._thr_q)
        qry.is_free_map_segment(maps, self._T_net_map, seg[0], 0.1, False, self._origin, self._spacing, self._n,
                                self._thr_q)
        qry.occupancy_batch(maps, seg[0], self._origin, self._spacing, self._n, self._thr_q)
        qry.ray_ranges(maps, np.zeros(3), np.array([[1.0, 0.0, 0.0]]), 0.1, 0.05, self._origin, self._spacing,
                       self._n, self._thr_q)

    # --- integration ----------------------------------------------------------------------------
    def integrate(self, depth: np.ndarray, T_map_cam: np.ndarray, intrinsics, stamp=None) -> dict:
        """Fuse one depth frame: [H,W] uint16 (units of 1/depth_units_per_m m) or float metres.

        intrinsics: an Intrinsics, a mapping (width, height, fx, fy, cx, cy) or a 3x3 K for this
        frame's size (Intrinsics.of).
        T_map_cam [4,4]: camera optical -> map frame. Samples sampling_ratio of the valid pixels
        within (depth_min_m, depth_max_m), seeded per frame. Returns a small per-frame report.
        """
        cfg = self.config
        depth = np.asarray(depth)
        if depth.ndim == 2:
            intrinsics = Intrinsics.of(intrinsics, depth.shape)
        elif not isinstance(intrinsics, Intrinsics):
            raise ValueError(f"depth must be a 2-D [H,W] image, got shape {depth.shape}")
        if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth must be [{intrinsics.height},{intrinsics.width}] to match the intrinsics, "
                             f"got shape {depth.shape}")
        if depth.dtype == np.uint16:
            units = cfg.depth_units_per_m
        elif depth.dtype in (np.float32, np.float64):
            units = 1.0
            depth = depth.astype(np.float32, copy=False)
        else:
            raise ValueError(f"depth must be uint16 (scaled) or float32/float64 metres, got {depth.dtype}")
        T_map_cam = _check_transform("T_map_cam", T_map_cam)
        with self._write_lock:
            t0 = time.perf_counter()
            pix = geo.valid_pixels(depth, units, cfg.depth_min_m, cfg.depth_max_m)
            k = geo.sample_count(pix.shape[0], cfg.sampling_ratio)
            seed = (cfg.sampling_seed * 0x9E3779B1 + self._frames * 0x85EBCA77 + 1) & 0xFFFFFFFFFFFF
            T_net_cam = self._T_net_map @ T_map_cam
            # every return (network frame): the voxels holding any are never called free, their nearest
            # nodes are measured; the net sees the seeded sample of them
            n = pix.shape[0]
            if self._returns_buf.shape[0] < n:      # reused: no page faults for a fresh 6 MB every frame
                self._returns_buf = np.empty((n, 3), np.float64)
            returns = self._returns_buf[:n]
            self._run_two(lambda i, w: geo.depth_points_into(depth, pix, units, intrinsics.fx, intrinsics.fy,
                                                             intrinsics.cx, intrinsics.cy, T_net_cam, returns,
                                                             n * i // w, n * (i + 1) // w))
            pts = returns[geo.sample_without_replacement(pix.shape[0], k, seed)].astype(np.float32)
            self._tick("sample", t0)
            return self._integrate_net(pts, T_net_cam[:3, 3].copy(), stamp, returns)

    def integrate_points(self, points_map: np.ndarray, sensor_origin: np.ndarray, stamp=None) -> dict:
        """Fuse already sampled points [N,3] (map frame) seen from sensor_origin [3] (map frame).

        The >voxel_update_threshold rule counts against N = len(points_map); these points are also
        the measured returns (measured_nodes_occupied).
        """
        pts = np.asarray(points_map)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"points_map must be a finite [N,3] array, got shape {pts.shape}")
        origin = np.asarray(sensor_origin, np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"sensor_origin must be 3 finite numbers, got {sensor_origin!r}")
        with self._write_lock:
            pts_net = geo.transform_points_f32(self._T_net_map, np.ascontiguousarray(pts))
            o_net = geo.transform_points_f64(self._T_net_map, np.ascontiguousarray(origin[None]))[0]
            return self._integrate_net(pts_net, o_net, stamp)

    def _integrate_net(self, pts: np.ndarray, sensor_net: np.ndarray, stamp, returns=None) -> dict:
        """Bin, allocate, encode, decode and publish network-frame points pts [N,3] float32 (the
        sample: the encoder's input and the rays of the misses); returns [M,3]: every measured point
        of the frame (default: pts), whose voxels are never called free and whose nodes are hits."""
        cfg = self.config
        t0 = time.perf_counter()
        if pts.shape[0]:
            span = np.abs(np.floor((np.array([pts.min(0), pts.max(0)], np.float64) - self._origin)
                                   / cfg.voxel_size_m))
            if span.max() >= geo.MAX_INDEX - 2:
                raise ValueError("points lie outside the voxel lattice's range (|index| < 2^20 voxels "
                                 "from lattice_origin_net_m)")
        carve = (self._helper.submit(geo.carve_rays, pts, sensor_net, self._origin, cfg.voxel_size_m,
                                     MAX_VOXELS_PER_RAY) if cfg.carve_free_space and pts.shape[0] else None)
        returns = pts if returns is None else returns
        # the returns' voxel keys in two row blocks: the helper's after its carving (about 2 ms of the
        # stage's 13 on Redwood), this thread's after the binning; the union is the same key set
        cut = returns.shape[0] * 7 // 10
        head = self._helper.submit(geo.voxel_keys_of_points, returns[:cut], self._origin, cfg.voxel_size_m)
        try:
            keys, pidx, cidx, counts, cand_keys, _ = geo.bin_points(pts, self._origin, cfg.voxel_size_m,
                                                                    cfg.input_size_m, cfg.voxel_update_threshold)
            tail_keys = geo.voxel_keys_of_points(returns[cut:], self._origin, cfg.voxel_size_m)
        finally:
            carve_keys = carve.result() if carve is not None else np.empty(0, np.int64)
            head_keys = head.result()
        hit_keys = np.union1d(head_keys, tail_keys)
        p_keys, p_pts, p_cidx = self._pending_crops(pts, keys, cand_keys)
        self._tick("bin", t0)
        t0 = time.perf_counter()
        with self._query_lock:
            enc_slots = self.map.allocate(np.concatenate([keys, p_keys]))
            hit_slots = self.map.allocate(hit_keys)
            carve_slots = self.map.allocate(carve_keys)
            dense = self.map.allocate_dense(enc_slots)
            if cfg.measured_nodes_occupied:
                self.map.allocate_evidence(np.concatenate([hit_slots, enc_slots, carve_slots]))
        self._tick("allocate", t0)
        m = self.map  # read without the query lock: only this (writer) thread mutates it
        # the node evidence reads the map's hash table and evidence index and writes only its scratch,
        # which neither the encoder nor accumulate touch: it runs beside them, collected before the decode
        evidence = (self._helper.submit(_timed, nm.frame_evidence, returns, pts, sensor_net, self._origin,
                                        self._spacing, self._n, m.table_keys, m.table_slots, m.ev, m.ev_scratch,
                                        m.ev_touched, cfg.evidence_miss_margin_m, MAX_NODES_PER_RAY)
                    if cfg.measured_nodes_occupied else None)
        try:
            t0 = time.perf_counter()
            for crop_keys, crop_pts, crop_idx, d in ((keys, pts[pidx], cidx, dense[: keys.shape[0]]),
                                                     (p_keys, p_pts, p_cidx, dense[keys.shape[0]:])):
                if crop_keys.shape[0]:
                    self._encode_into(crop_keys, np.ascontiguousarray(crop_pts), crop_idx, d)
            if keys.shape[0] or p_keys.shape[0]:
                self._tick("encode", t0)
        finally:
            ev_update, evidence_s = evidence.result() if evidence is not None else (None, 0.0)
        self._add_time("evidence", evidence_s)
        decoded = self._decode_dirty(cfg.decode_max_voxels_per_frame, hit_slots=hit_slots,
                                     observed_slots=carve_slots, encoded_slots=enc_slots, ev_update=ev_update)
        self._evict(sensor_net)
        self._frames += 1
        self._points += int(pts.shape[0])
        self._voxels_encoded_total += int(keys.shape[0] + p_keys.shape[0])
        self._last_stamp = stamp
        return {"points": int(pts.shape[0]), "voxels_encoded": int(keys.shape[0] + p_keys.shape[0]),
                "voxels_decoded": decoded, "voxels_observed": int(carve_keys.shape[0])}

    def _encode_into(self, keys, crop_pts, crop_index, dense) -> None:
        """Encode the crops of voxels keys [B] (points crop_pts [M,3] float32, crop_index [M]) and add
        their latents to dense entries [B]."""
        cfg = self.config
        _, _, ilo, ihi = geo.voxel_bounds(geo.unpack_keys(keys), self._origin, cfg.voxel_size_m, cfg.input_size_m)
        latents = self.nets.encode(crop_pts, crop_index, ilo, ihi)
        weights = (nm.latent_cell_weights(crop_pts, crop_index, ilo, ihi, keys.shape[0],
                                          np.float32(cfg.latent_unobserved_weight))
                   if cfg.latent_unobserved_weight < 1.0 else None)
        self.map.accumulate(dense, np.asarray(latents, np.float32), weights)

    def _pending_crops(self, pts, keys, cand_keys):
        """Keep the points of never-encoded voxels below this frame's update threshold (PendingPoints);
        returns the crops that now pass it: (keys [R], points [M,3], crop_index [M])."""
        cfg = self.config
        if not cfg.accumulate_below_threshold or not pts.shape[0]:
            return np.empty(0, np.int64), np.empty((0, 3), np.float32), np.empty(0, np.int64)
        self._pending.discard(keys)  # encoded from this frame's own points
        below = np.setdiff1d(cand_keys, keys, assume_unique=True)
        slots = self.map.slots_of(below)
        below = below[(slots < 0) | (self.map.dense[np.maximum(slots, 0)] < 0)]
        if below.shape[0]:
            _, _, lo, hi = geo.voxel_bounds(geo.unpack_keys(below), self._origin, cfg.voxel_size_m, cfg.input_size_m)
            pi, vi = geo.points_in_volumes(pts, lo, hi)
            self._pending.add(below, pts[pi], vi, self._frames)
        return self._pending.take_ready(cfg.voxel_update_threshold * pts.shape[0], self._frames)

    def _run_two(self, work) -> None:
        """work(i, 2) for i = 0 here and i = 1 on the helper thread (nogil kernels over row blocks)."""
        other = self._helper.submit(work, 1, 2)
        try:
            work(0, 2)
        finally:
            other.result()

    def _evict(self, sensor_net: np.ndarray) -> int:
        """Memory bound (writer side): drop voxels whose centre is beyond map_radius_m of the sensor
        (checked once the farthest is a voxel beyond it), then, above max_voxels, the farthest down
        to 90% of it. Dropped voxels leave the map: unknown, never free. Returns how many."""
        cfg, m = self.config, self.map
        if not m.n_slots or not (cfg.map_radius_m or (cfg.max_voxels and m.n_slots > cfg.max_voxels)):
            return 0
        centres = (geo.unpack_keys(m.slot_keys[: m.n_slots]) + 0.5) * cfg.voxel_size_m + self._origin
        dist = np.linalg.norm(centres - np.asarray(sensor_net, np.float64), axis=1)
        keep = np.ones(m.n_slots, np.bool_)
        if cfg.map_radius_m and dist.max() > cfg.map_radius_m + cfg.voxel_size_m:
            keep = dist <= cfg.map_radius_m
        if cfg.max_voxels and np.count_nonzero(keep) > cfg.max_voxels:
            order = np.argsort(np.where(keep, dist, np.inf), kind="stable")
            keep[:] = False
            keep[order[: max(1, int(0.9 * cfg.max_voxels))]] = True
        dropped = m.n_slots - int(np.count_nonzero(keep))
        if dropped:
            compact = m.compacted(keep)
            with self._query_lock:
                self.map = compact
            self._pending.discard(m.slot_keys[: m.n_slots][~keep])
            self._voxels_evicted_total += dropped
        return dropped

    def flush(self) -> int:
        """Decode every dirty voxel and publish: all integrated data is visible to queries."""
        with self._write_lock:
            return self._decode_dirty(0)

    def _decode_dirty(self, limit: int, hit_slots=None, observed_slots=None, encoded_slots=None,
                      ev_update=None) -> int:
        """Fusion + decoder on dirty voxels (into new buffers), then one publish under the lock."""
        cfg = self.config
        m = self.map
        e = m.band_nodes
        dirty = m.dirty_dense(limit)
        out_q = []
        for d in _decode_batches(dirty):
            t0 = time.perf_counter()
            fused = self.nets.fuse(m.latent_mean(d))
            self._tick("fuse", t0)
            t0 = time.perf_counter()
            qlo, _, ilo, ihi = geo.voxel_bounds(geo.unpack_keys(m.dense_keys[d]), self._origin,
                                                cfg.voxel_size_m, cfg.input_size_m)
            if e < 0:
                out_q.append(quantize_logits(self.nets.decode_grid(fused, ilo, ihi, qlo, size=cfg.voxel_size_m,
                                                                   n=self._n)))
            else:  # query volume: the node grid extended by e below and e + 1 above
                n_ext = self._n + 2 * e + 1
                raw = self.nets.decode_grid(fused, ilo, ihi, qlo - np.float32(e * self._spacing),
                                            size=n_ext * self._spacing, n=n_ext)
                m.raw_ext[d] = quantize_logits(raw)  # writer-side state; queries never read it
                m.has_raw[d] = True
            self._tick("decode", t0)
        t0 = time.perf_counter()
        if e < 0:
            grids_idx = dirty
            grids = np.concatenate(out_q) if out_q else None
        else:
            grids_idx = boundary.neighbours_to_reblend(geo.unpack_keys(m.dense_keys[dirty]), m.table_keys,
                                                       m.table_slots, m.dense, m.has_raw)
            t_over_2m = self._spacing / (cfg.query_size_m - cfg.voxel_size_m)
            grids = boundary.blend(geo.unpack_keys(m.dense_keys[grids_idx]), m.table_keys, m.table_slots, m.dense,
                                   m.has_raw, m.raw_ext, self._n, e, t_over_2m)
        staged = m.stage(ev_update, cfg.evidence_hit_logodds, grids_idx if grids is not None else None, grids)
        self._tick("blend_summary", t0)
        t0 = time.perf_counter()
        with self._query_lock:
            m.publish(staged, hit_slots, observed_slots, decoded_idx=dirty, encoded_slots=encoded_slots)
        self._tick("publish", t0)
        self._voxels_decoded_total += int(dirty.shape[0])
        return int(dirty.shape[0])

    # --- queries (map frame) --------------------------------------------------------------------
    def occupancy(self, points: np.ndarray):
        """points [N,3] (map frame) -> (probability [N] float32, state [N] uint8).

        state is UNKNOWN / FREE / OCCUPIED (module constants); probability is NaN where unknown,
        0.0 in observed empty voxels, else the decoded P_occ of the nearest occupancy node.
        """
        p = _check_points("points", points)
        pn = geo.transform_points_f64(self._T_net_map, p)
        with self._query_lock:
            return qry.occupancy_batch(self.map.query_arrays(), pn, self._origin, self._spacing, self._n,
                                       self._thr_q)

    def set_tau_occ(self, tau_occ: float) -> None:
        """Occupancy threshold of queries and the mesh: a node is occupied where P_occ >= tau_occ
        (0 < tau_occ < 1). The decoded logits are kept, so the change is immediate and exact."""
        tau = float(tau_occ)
        if not 0.0 < tau < 1.0:
            raise ValueError(f"tau_occ must lie in (0, 1), got {tau_occ!r}")
        logit = math.log(tau / (1.0 - tau))
        with self._query_lock:
            self._tau_occ, self._logit_tau, self._thr_q = tau, logit, quantized_threshold(logit)

    @property
    def tau_occ(self) -> float:
        """The occupancy threshold (probability) of queries and the mesh; change it with set_tau_occ."""
        return self._tau_occ

    def is_free(self, segment: np.ndarray, radius: float = 0.0, unknown_is_free: bool = False) -> bool:
        """True iff every point within `radius` m of segment [2,3] (map frame) is known free.

        Unknown space counts as free only with unknown_is_free=True. Same answer as is_free_batch.
        """
        seg = np.ascontiguousarray(segment, np.float64)  # one numba specialization
        if seg.shape != (2, 3):
            raise ValueError(f"segment must be [2,3] (start, end), got shape {seg.shape}")
        radius = _checked_radius(radius)
        with self._query_lock:  # one numba call: the latency planners see (no temporaries, no batch)
            answer = qry.is_free_map_segment(self.map.query_arrays(), self._T_net_map, seg, radius,
                                             bool(unknown_is_free), self._origin, self._spacing, self._n, self._thr_q)
        if answer < 0:
            raise ValueError(f"segment must be finite, got {seg.tolist()}")
        return answer == 1

    def is_free_batch(self, segments: np.ndarray, radius: float = 0.0, unknown_is_free: bool = False) -> np.ndarray:
        """segments [N,2,3] (map frame) -> bool [N]; see is_free."""
        seg = np.asarray(segments, np.float64)
        if seg.ndim != 3 or seg.shape[1:] != (2, 3) or not np.all(np.isfinite(seg)):
            raise ValueError(f"segments must be a finite [N,2,3] array, got shape {seg.shape}")
        radius = _checked_radius(radius)
        sn = geo.transform_points_f64(self._T_net_map, np.ascontiguousarray(seg.reshape(-1, 3))).reshape(seg.shape)
        with self._query_lock:
            return qry.is_free_batch(self.map.query_arrays(), sn, radius, bool(unknown_is_free),
                                     self._origin, self._spacing, self._n, self._thr_q)

    def ray_ranges(self, origin: np.ndarray, directions: np.ndarray, max_range_m: float, step_m: float | None = None):
        """Distances along rays, e.g. for MAVLink OBSTACLE_DISTANCE.

        origin [3] and directions [K,3] (map frame; normalised here). Samples every step_m
        (default: the occupancy node spacing) from 0 to max_range_m. Returns (range_m [K] float32,
        state [K] uint8): range to the first OCCUPIED or UNKNOWN sample and that state, or
        (max_range_m, FREE) when the ray is known free up to max_range_m.
        """
        o = np.asarray(origin, np.float64).reshape(-1)
        d = _check_points("directions", directions)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"origin must be 3 finite numbers, got {origin!r}")
        norms = np.linalg.norm(d, axis=1)
        if np.any(norms <= 0):
            raise ValueError("directions must be non-zero vectors")
        step = self._spacing if step_m is None else float(step_m)
        if not (max_range_m > 0 and step > 0 and math.isfinite(max_range_m) and math.isfinite(step)):
            raise ValueError(f"max_range_m and step_m must be positive, got {max_range_m}, {step_m}")
        on = geo.transform_points_f64(self._T_net_map, np.ascontiguousarray(o[None]))[0]
        dn = (d / norms[:, None]) @ self._T_net_map[:3, :3].T
        with self._query_lock:
            return qry.ray_ranges(self.map.query_arrays(), on, np.ascontiguousarray(dn), float(max_range_m), step,
                                  self._origin, self._spacing, self._n, self._thr_q)

    def decode_points(self, points: np.ndarray) -> np.ndarray:
        """Exact neural query: logits [N] float32 at arbitrary points [N,3] (map frame).

        Runs fusion + decoder on the latents of each point's voxel (NaN where the voxel was never
        encoded). Slower than occupancy() and serialised with integration; any query density.
        """
        cfg = self.config
        p = _check_points("points", points)
        pn = geo.transform_points_f64(self._T_net_map, p).astype(np.float32)
        ijk = np.floor((pn - self._origin) / cfg.voxel_size_m).astype(np.int64)
        out = np.full(p.shape[0], np.nan, np.float32)
        with self._write_lock:
            keys = geo.pack_keys(ijk)
            uniq, inv = np.unique(keys, return_inverse=True)
            slots = self.map.slots_of(uniq)
            dense = np.where(slots >= 0, self.map.dense[np.maximum(slots, 0)], -1)
            ok = np.flatnonzero((dense >= 0) & (self.map.count[np.maximum(dense, 0)] > 0))
            for u in _decode_batches(ok):
                d = dense[u].astype(np.int64)
                fused = self.nets.fuse(self.map.latent_mean(d))
                _, _, ilo, ihi = geo.voxel_bounds(geo.unpack_keys(uniq[u]), self._origin, cfg.voxel_size_m,
                                                  cfg.input_size_m)
                members = [np.flatnonzero(inv == j) for j in u]
                M = max(len(m) for m in members)
                qs = np.zeros((len(u), M, 3), np.float32)
                for b, m in enumerate(members):
                    qs[b, : len(m)] = pn[m]
                    qs[b, len(m):] = pn[m[0]]
                lg = np.asarray(self.nets.decode_points(fused, ilo, ihi, qs), np.float32)
                for b, m in enumerate(members):
                    out[m] = lg[b, : len(m)]
        return out

    # --- persistence, mesh, stats ---------------------------------------------------------------
    def save(self, path) -> None:
        """Write the map (config, latents, counts, decoded grids) atomically; see nbx_edge.mapfile."""
        from nbx_edge import mapfile

        with self._write_lock:
            with self._query_lock:
                arrays, tau = self._snapshot(), self._tau_occ
            meta = {"config": self.config.to_dict(), "frames": self._frames, "points": self._points,
                    "tau_occ": tau}
            mapfile.save(path, meta, arrays)

    @classmethod
    def load(cls, path, models=None) -> "Edge":
        """Load a map written by save(); a corrupt or foreign file raises mapfile.MapFileError. The map
        keeps the tau_occ it was saved with (the threshold that went with its decoded logits), also
        when loaded with other models."""
        from nbx_edge import mapfile

        meta, arrays = mapfile.load(path)
        if not isinstance(meta.get("config"), dict):
            raise mapfile.MapFileError(f"{path}: not a map written by Edge.save (no config in its meta)")
        edge = cls(EdgeConfig.from_dict(meta["config"]), models=models)
        if "tau_occ" in meta:  # the threshold that went with the saved logits (set_tau_occ included)
            try:
                edge.set_tau_occ(meta["tau_occ"])
            except (TypeError, ValueError) as e:
                raise mapfile.MapFileError(f"{path}: bad tau_occ in its meta ({e})") from None
        edge._restore(arrays)
        edge._frames = int(meta.get("frames", 0))
        edge._points = int(meta.get("points", 0))
        return edge

    def _snapshot(self) -> dict:
        return self.map.snapshot()

    def _restore(self, a: dict) -> None:
        from nbx_edge.mapfile import MapFileError

        a = dict(a)
        m = self.map
        if "dense_keys" in a and "count" in a and "weight_sum" not in a:
            # saved before cell weights: built with the plain mean, every weight 1, weight_sum = count
            a["weight_sum"] = np.ascontiguousarray(np.broadcast_to(
                a["count"].astype(np.float32)[:, None, None, None], (a["count"].shape[0], *m.weight_sum.shape[1:])))
        if "evidence" not in a and all(k in a for k in ("dense_keys", "logits", "dense", "qstate")):
            try:
                a.update(_evidence_of_measured_nodes(a, self.config.evidence_hit_logodds))
            except ValueError as e:
                raise MapFileError(f"map file: {e}") from None
        if "weight_sum" in a and "count" in a and a["weight_sum"].shape[:1] == a["count"].shape \
                and not np.all(a["weight_sum"][a["count"] > 0] > 0):
            raise MapFileError("map file array weight_sum must be positive where count > 0")
        try:
            with self._query_lock:
                m.restore(a)
        except ValueError as e:
            raise MapFileError(f"map file {e}") from None

    def export_mesh(self, path) -> dict:
        """Marching cubes at tau_occ over the decoded voxels -> binary PLY (map frame)."""
        from nbx_edge import mesh

        with self._query_lock:
            arrays, logit_tau = self._snapshot(), self._logit_tau
        return mesh.export_mesh(path, arrays, self.config, logit_tau)

    def stats(self) -> dict:
        """Counters, memory and mean per-stage times (ms) since construction."""
        with self._query_lock:
            counts = self.map.state_counts()
            nbytes = self.map.nbytes()
        return {
            "frames": self._frames, "points_integrated": self._points,
            "voxels_encoded_total": self._voxels_encoded_total,
            "voxels_decoded_total": self._voxels_decoded_total,
            "voxels_evicted_total": self._voxels_evicted_total, **counts,
            "map_bytes": nbytes, "bytes_per_encoded_voxel": self.map.bytes_per_encoded_voxel(),
            "pending_voxels": len(self._pending), "pending_points": self._pending.n_points(),
            "tau_occ": self.tau_occ, "last_stamp": self._last_stamp,
            "stage_ms_total": {k: 1e3 * v for k, v in self._time_s.items()},
            "stage_calls": dict(self._time_n),
        }

    def _tick(self, stage: str, t0: float) -> None:
        self._add_time(stage, time.perf_counter() - t0)

    def _add_time(self, stage: str, seconds: float) -> None:
        self._time_s[stage] += seconds
        self._time_n[stage] += 1


def _evidence_of_measured_nodes(a: dict, hit_logodds: int) -> dict:
    """ev, ev_keys, evidence arrays for a map saved before node evidence: every encoded voxel gets an
    entry, its measured nodes (``node_hit``, if saved) a hit; the other nodes are seen where the voxel
    was decoded (the net decided them) and unseen where not (the voxel was unknown)."""
    logits, dense = a["logits"], a["dense"]
    node_hit = a.get("node_hit", np.zeros(logits.shape, np.bool_))
    if node_hit.shape != logits.shape or node_hit.dtype != np.bool_:
        raise ValueError(f"array node_hit must be bool {list(logits.shape)}, got {node_hit.dtype} "
                         f"{list(node_hit.shape)}")
    decoded = np.zeros(logits.shape[0], np.bool_)
    has = dense >= 0
    if has.any() and (dense.max() >= logits.shape[0]):
        raise ValueError("dense indices out of range")
    decoded[dense[has]] = a["qstate"][has] == nm.VOXEL_DECODED
    evidence = np.where(decoded[:, None, None, None], np.int8(0), nm.EV_UNSEEN).astype(np.int8)
    evidence = np.broadcast_to(evidence, logits.shape).copy()
    evidence[node_hit] = np.int8(hit_logodds)
    return {"ev": dense.astype(np.int32), "ev_keys": a["dense_keys"].copy(), "evidence": evidence}


def _decode_batches(idx: np.ndarray) -> list[np.ndarray]:
    """idx [N] in consecutive batches of at most DECODE_CHUNK, about equal in size (none empty)."""
    return np.array_split(idx, -(-idx.shape[0] // DECODE_CHUNK)) if idx.shape[0] else []


def _timed(fn, *args):
    """(fn(*args), its wall seconds): for a helper-thread stage, ticked by the writer."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def _check_points(name: str, points) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite [N,3] array, got shape {p.shape}")
    return np.ascontiguousarray(p)


def _check_transform(name: str, T) -> np.ndarray:
    return np.ascontiguousarray(rigid_transform(T, name))


def _checked_radius(radius) -> float:
    radius = float(radius)
    if not (radius >= 0.0 and math.isfinite(radius)):
        raise ValueError(f"radius must be a finite number >= 0, got {radius}")
    return radius
