"""The NeuralBlox nets at runtime: onnxruntime sessions over an exported model folder (no torch).

All arrays are float32 numpy in the network frame (y-up world coordinates, metres). A crop is a voxel's
input volume [crop_lo, crop_hi] (1.2 m for the paper's CPU configuration); latents are
[B,128,6,6,6] and feature volumes [B,32,24,24,24], both [C, z, y, x].

The model folder is what `tools/export/to_onnx.py` writes: the encoder's PointNet split at its
poolings (`encoder_block0..4`), the GEMMs of the U-Net's two 24^3 convolutions (`encoder_conv24_1/2`,
on the occupied cells only: nbx_edge.sparse_stage), `encoder` (pooled [B,32,12,12,12] -> latent:
the 12^3 and 6^3 stages), `fusion`, `decoder` (latent -> feature volume), `decoder_pos` (query
coordinates -> the decoder's first-layer position term, one [32] vector per axis) and
`decoder_mlp` (position term + sampled feature -> logit) graphs in fp32 and static INT8 (QDQ; the
manifest's `graphs` maps each graph to its file per precision), and `manifest.json` with their
sha256 and the configuration the nets assume. The INT8 decoder also comes cut at its code-fed
GroupNorms (`split_graphs`: parts run by onnxruntime, the norms between them by nbx_edge.code_norm);
the whole graph is kept as their reference (Nets.load(split_norms=False)). numba does the encoder's
binning, per-cell pooling and scatter-mean (nbx_edge.cell_pooling, cells shared between overlapping
crops), the rest of the sparse 24^3 stage (rulebook, GroupNorm statistics, tap sums, maxpool; tap
sums and maxpool split over the row workers), the INT8 decoder's code norms and, per chunk of queries,
the decoder's trilinear feature sampling (align_corners, border, continuous index pn * 23)
together with the position terms, in nogil kernels that the MLP workers run beside the MLP;
onnxruntime runs the nets.

The position term is separable: the positional encoding is per axis and fc_p is linear, so
fc_p(PE(p)) - bias = T_x(p_x) + T_y(p_y) + T_z(p_z). `decode_points` evaluates the three terms per
point; `decode_grid` evaluates them on the n values of each axis only and the kernel sums them per
query (the same float additions, so both paths give identical logits at the same points).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from nbx_edge import cell_pooling as cp
from nbx_edge import sparse_stage as ss
from nbx_edge.code_norm import CODES_INPUT, CodeNorm

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1
POINTNET_GRAPHS = ("encoder_block0", "encoder_block1", "encoder_block2", "encoder_block3", "encoder_block4")
CONV24_GRAPHS = ("encoder_conv24_1", "encoder_conv24_2")
GRAPHS = POINTNET_GRAPHS + CONV24_GRAPHS + ("encoder", "fusion", "decoder", "decoder_pos", "decoder_mlp")
PRECISIONS = ("int8", "fp32")
_MLP_CHUNK = 2048        # query points per decoder_mlp call: keeps its 32-wide layers cache-resident
# PointNet rows per chunk (cut at segment boundaries) of a PointNet worker: a chunk's activations stay
# cache-resident through the 5 blocks. 30 Redwood frames (12.6k rows each), 1 worker, shared 2-core
# machine (tools/bench_pointnet.py): 16-20 ms/frame at 512-1024 rows, 25-35 in one call per block
_PN_CHUNK = 1024
# crop groups per lane in a crop-parallel encode's sparse stage + 12^3/6^3 graph, taken from one queue
# largest first: balances the lanes when the helper thread's work (measured nodes) takes a core for a while
ENCODE_GROUPS_PER_LANE = 2
_PN_ALIGN = 64           # block 0's chunks start at multiples of this many points (see Nets._pointnet)


class ModelError(RuntimeError):
    """A model folder that cannot be used: missing files, hash mismatch, unknown format."""


def default_model_dir() -> Path:
    """`$NBX_EDGE_MODELS` if set, else the bundled `<repo>/models/default`."""
    env = os.environ.get("NBX_EDGE_MODELS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "models" / "default"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(model_dir: Path) -> dict:
    path = Path(model_dir) / MANIFEST_NAME
    if not path.is_file():
        raise ModelError(f"{path} not found: not an exported model folder (run tools/export/to_onnx.py)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise ModelError(f"{path}: the manifest must be a JSON object, got {type(manifest).__name__}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: format_version {manifest.get('format_version')!r}, "
                         f"this runtime reads {FORMAT_VERSION}")
    for key in ("graphs", "files", "config"):
        if not isinstance(manifest.get(key), dict):
            raise ModelError(f"{path}: no {key!r} object in the manifest (re-export the models)")
    return manifest


def verify_files(model_dir: Path, manifest: dict, names) -> None:
    """Check that each file in `names` exists and has the sha256 the manifest records."""
    for name in names:
        entry = manifest["files"].get(name)
        if entry is None:
            raise ModelError(f"{Path(model_dir) / MANIFEST_NAME}: no entry for {name}")
        path = Path(model_dir) / name
        if not path.is_file():
            raise ModelError(f"{path} missing (listed in the manifest)")
        actual = sha256_of(path)
        if actual != entry["sha256"]:
            raise ModelError(f"{path}: sha256 mismatch: manifest expects {entry['sha256']}, file has {actual} "
                             f"(file changed after export; re-export or restore it)")


@njit(cache=True, nogil=True, inline="always")
def _source_index(p, n_full):
    """grid_sample's source index of normalised p on an axis of n_full voxels: g = 2 p - 1, index
    ((g + 1) / 2) * (n_full - 1), clipped to the border (float32, as torch)."""
    i = ((np.float32(2.0) * p - np.float32(1.0) + np.float32(1.0)) / np.float32(2.0)) * np.float32(n_full - 1)
    return min(max(i, np.float32(0.0)), np.float32(n_full - 1))


@njit(cache=True, nogil=True)
def _sample_into(volume_cl, b, px, py, pz, feat, k, n_full, off):
    """feat[k, :C] = the feature volume of crop b sampled at normalised (px, py, pz) (indexing W, H, D)
    like grid_sample(align_corners=True, padding_mode='border') on its n_full^3 voxels; volume_cl[b]
    ([D,H,W,C] channel-last) holds voxels off.. of each axis (all of them: off 0, size n_full; a box
    `_grid_box` gave: the same floats, its indices shifted exactly). A column C (if feat has one) is set
    to 1 (the MLP graph's bias column)."""
    _, dd, hh, ww, nc = volume_cl.shape
    ix = _source_index(px, n_full) - np.float32(off)
    iy = _source_index(py, n_full) - np.float32(off)
    iz = _source_index(pz, n_full) - np.float32(off)
    x0 = int(np.floor(ix))
    y0 = int(np.floor(iy))
    z0 = int(np.floor(iz))
    # weights and summation order as torch's 3-D grid sampler: (x, y, z) products, corners z-y-x. A
    # corner past the border (index size - 1 + 1) has weight 0: it reads the border voxel instead,
    # adding an exact 0
    wx0, wx1 = np.float32(x0 + 1) - ix, ix - np.float32(x0)
    wy0, wy1 = np.float32(y0 + 1) - iy, iy - np.float32(y0)
    wz0, wz1 = np.float32(z0 + 1) - iz, iz - np.float32(z0)
    x1, y1, z1 = min(x0 + 1, ww - 1), min(y0 + 1, hh - 1), min(z0 + 1, dd - 1)
    v = volume_cl[b]
    w0, w1, w2, w3 = wx0 * wy0 * wz0, wx1 * wy0 * wz0, wx0 * wy1 * wz0, wx1 * wy1 * wz0
    w4, w5, w6, w7 = wx0 * wy0 * wz1, wx1 * wy0 * wz1, wx0 * wy1 * wz1, wx1 * wy1 * wz1
    for c in range(nc):
        feat[k, c] = (((((((w0 * v[z0, y0, x0, c] + w1 * v[z0, y0, x1, c]) + w2 * v[z0, y1, x0, c])
                          + w3 * v[z0, y1, x1, c]) + w4 * v[z1, y0, x0, c]) + w5 * v[z1, y0, x1, c])
                       + w6 * v[z1, y1, x0, c]) + w7 * v[z1, y1, x1, c])
    if feat.shape[1] > nc:
        feat[k, nc] = 1.0


@njit(cache=True, nogil=True)
def _grid_box(axes, lo, ext, n_full):
    """(first, last) voxel index any grid query of axes [B,n,3] reads on any axis (floor of its source
    index and the next, capped at n_full - 1), with the floats of `_grid_chunk`."""
    first, last = n_full, 0
    for b in range(axes.shape[0]):
        for a in range(3):
            for j in range(axes.shape[1]):
                i = int(np.floor(_source_index((axes[b, j, a] - lo[b, a]) / ext[b, a], n_full)))
                first = min(first, i)
                last = max(last, min(i + 1, n_full - 1))
    return first, last


@njit(cache=True, nogil=True)
def _sample_points(volume_cl, pn, out):
    """Channel-last volumes [B,D,H,W,C] at normalised coords pn [B,M,3] -> out [B,M,C]."""
    for b in range(pn.shape[0]):
        for i in range(pn.shape[1]):
            _sample_into(volume_cl, b, pn[b, i, 0], pn[b, i, 1], pn[b, i, 2], out[b], i, volume_cl.shape[3], 0)
    return out


@njit(cache=True, nogil=True)
def _grid_chunk(volume_cl, b0, n_full, off, axes, terms, lo, ext, start, stop, feat, pos):
    """Grid queries start..stop-1 (of the [B, n^3] grids, [kx, ky, kz] order) -> features feat[:stop-start]
    and position terms pos[:stop-start] = (T_x + T_y) + T_z from the axis terms [B n, 3, 32] of axes
    [B,n,3]; lo, ext [B,3] the crops' corners and sizes; volume_cl holds crops b0.. (volume_cl[b - b0] is
    crop b's), n_full and off as `_sample_into`."""
    n = axes.shape[1]
    n3 = n * n * n
    for q in range(start, stop):
        b = q // n3
        r = q - b * n3
        kx = r // (n * n)
        ky = (r // n) % n
        kz = r % n
        k = q - start
        _sample_into(volume_cl, b - b0, (axes[b, kx, 0] - lo[b, 0]) / ext[b, 0], (axes[b, ky, 1] - lo[b, 1]) / ext[b, 1],
                     (axes[b, kz, 2] - lo[b, 2]) / ext[b, 2], feat, k, n_full, off)
        for c in range(pos.shape[1]):
            pos[k, c] = (terms[b * n + kx, 0, c] + terms[b * n + ky, 1, c]) + terms[b * n + kz, 2, c]


@njit(cache=True, nogil=True)
def _points_chunk(volume_cl, b0, n_full, off, queries, terms, lo, ext, start, stop, feat, pos):
    """Point queries start..stop-1 of queries [B,M,3] (flattened) with their axis terms [B M, 3, 32] ->
    feat[:stop-start], pos[:stop-start] (the same additions as `_grid_chunk`; volume_cl from crop b0)."""
    m = queries.shape[1]
    for q in range(start, stop):
        b = q // m
        i = q - b * m
        k = q - start
        _sample_into(volume_cl, b - b0, (queries[b, i, 0] - lo[b, 0]) / ext[b, 0], (queries[b, i, 1] - lo[b, 1]) / ext[b, 1],
                     (queries[b, i, 2] - lo[b, 2]) / ext[b, 2], feat, k, n_full, off)
        for c in range(pos.shape[1]):
            pos[k, c] = (terms[q, 0, c] + terms[q, 1, c]) + terms[q, 2, c]


def sample_volume(volume: np.ndarray, pn: np.ndarray) -> np.ndarray:
    """Trilinear features [B,M,C] of feature volumes [B,C,24,24,24] at normalised coords pn [B,M,3]."""
    volume_cl = np.ascontiguousarray(volume.transpose(0, 2, 3, 4, 1))
    out = np.empty((pn.shape[0], pn.shape[1], volume.shape[1]), np.float32)
    return _sample_points(volume_cl, np.ascontiguousarray(pn, dtype=np.float32), out)


def grid_axes(query_lo: np.ndarray, size: float = 1.0, n: int = 25) -> np.ndarray:
    """[B,3] lower corners -> [B,n,3] coordinates query_lo + k * t of each axis, t = ((lo + size) - lo) / n
    in float32 (as the reference)."""
    lo = np.asarray(query_lo, np.float32)
    t = ((lo + np.float32(size)) - lo) / np.float32(n)
    k = np.arange(n, dtype=np.float32)
    return lo[:, None, :] + k[None, :, None] * t[:, None, :]


def grid_queries(query_lo: np.ndarray, size: float = 1.0, n: int = 25) -> np.ndarray:
    """[B,3] lower corners -> [B,n,n,n,3] query points (`grid_axes` combined), indexed [kx, ky, kz]."""
    return _grid_points(grid_axes(query_lo, size, n))


def _grid_points(axes: np.ndarray) -> np.ndarray:
    n = axes.shape[1]
    q = np.empty((axes.shape[0], n, n, n, 3), np.float32)
    q[..., 0] = axes[:, :, None, None, 0]
    q[..., 1] = axes[:, None, :, None, 1]
    q[..., 2] = axes[:, None, None, :, 2]
    return q


def _f32(name: str, a, shape_tail: tuple, ndim: int | None = None) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind != "f":
        raise ValueError(f"{name}: expected a float array, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    nd = ndim if ndim is not None else len(shape_tail) + 1
    if a.ndim != nd or tuple(a.shape[nd - len(shape_tail):]) != shape_tail:
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, shape_tail))}] with {nd} dims, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


_SHARED_ARENA_LOCK = threading.Lock()
_shared_arena_registered = False


def _register_shared_arena(ort) -> None:
    """Register onnxruntime's process-wide CPU arena once (sessions opt in with session.use_env_allocators).
    One arena instead of one per session: 30 Redwood frames, 2 lanes, peak RSS 473 -> 331-354 MB."""
    global _shared_arena_registered
    with _SHARED_ARENA_LOCK:
        if not _shared_arena_registered:
            info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
            ort.create_and_register_allocator(info, None)
            _shared_arena_registered = True


def _table_gemms(sessions: dict) -> list:
    """The sparse stage's two table GEMMs (encoder_conv24_1/2) on these sessions."""
    return [lambda t, s=sessions[g]: s.run(None, {"table": t})[0] for g in CONV24_GRAPHS]


def _chain(files: list, norms: list, has_valid: bool, open_session) -> tuple:
    """(parts, norms, last_valid or None) of a cut decoder from its split files (parts, then last_valid)."""
    parts = [open_session(f) for f in files]
    return parts[:len(norms) + 1], norms, parts[len(norms) + 1] if has_valid else None


@dataclass(frozen=True)
class _Lane:
    """One worker's 1-thread sessions of the batch graphs, for crop-parallel encode / fuse / decode (each
    worker takes a contiguous group of the batch's crops through the whole net, with no sync between the
    graphs: better use of both cores than intra-op threads on batches of a few crops)."""

    encoder: object
    fusion: object
    conv24: tuple                 # table GEMMs of encoder_conv24_1/2: table [T, 33] -> taps
    decoder: object               # the whole decoder graph, or None with a chain
    chain: tuple | None           # (parts, norms, last_valid) of the cut INT8 decoder, as Nets._decoder_chain


def crop_groups(weights: np.ndarray, n_groups: int) -> list[tuple[int, int]]:
    """Contiguous ranges [(b0, b1)] cutting crops 0..B-1 into min(n_groups, B) non-empty groups of about
    equal total weight (weights [B] > 0)."""
    w = np.cumsum(np.asarray(weights, np.float64))
    k = min(int(n_groups), w.shape[0])
    cuts = [0]
    for j in range(1, k):
        c = int(np.searchsorted(w, w[-1] * j / k)) + 1
        cuts.append(min(max(c, cuts[-1] + 1), w.shape[0] - (k - j)))
    cuts.append(w.shape[0])
    return [(cuts[j], cuts[j + 1]) for j in range(k)]


class Nets:
    """Encoder, fusion and decoder sessions of one model folder, created once and warmed up."""

    def __init__(self, sessions: dict, manifest: dict, model_dir: Path, precision: str, mlp_sessions=(),
                 pointnet_sessions=(), decoder_chain=None, lanes=()):
        self._s = sessions
        # per worker, its _Lane (1-thread sessions of the batch graphs): batches of >= 2 crops are split
        # into contiguous crop groups, one per lane; without lanes (or for 1 crop) the batch graphs run
        # on `sessions` (intra-op threads) and the row work splits over the workers
        self._lanes = list(lanes)
        # (part sessions, CodeNorms between them, the unpadded last part or None) of the cut INT8 decoder,
        # or None: the whole graph
        self._decoder_chain = decoder_chain
        # decoder_mlp and the PointNet blocks as several 1-thread sessions, one per worker over interleaved
        # chunks: their small row-wise GEMMs scale better across cores that way than with intra-op
        # threads (sync per node). pointnet_sessions: per worker, its sessions of POINTNET_GRAPHS
        self._mlp_s = list(mlp_sessions) or [sessions["decoder_mlp"]]
        self._pn_s = [tuple(w) for w in pointnet_sessions] or [tuple(sessions[g] for g in POINTNET_GRAPHS)]
        n_workers = max(len(self._mlp_s), len(self._pn_s))
        self._pool = ThreadPoolExecutor(n_workers, thread_name_prefix="nbx-rows") if n_workers > 1 else None
        self.manifest = manifest
        self.model_dir = Path(model_dir)
        self.precision = precision
        cfg = manifest["config"]
        self.voxel_size_m = float(cfg["voxel_size_m"])
        self.input_size_m = float(cfg["input_size_m"])
        self.grid = int(cfg["grid"])
        self.latent_shape = tuple(cfg["latent_shape"])
        self.feature_channels = int(cfg["feature_channels"])
        self.query_grid_n = int(cfg["query_grid_n"])
        self.tau_occ = float(cfg["tau_occ"])
        # decoder_mlp's features input: [K,32] or [K,33] with a constant-1 column (its biases as weight rows)
        cols = {i.name: i.shape[-1] for i in self._mlp_s[0].get_inputs()}.get("features")
        self._mlp_feature_cols = cols if isinstance(cols, int) else self.feature_channels
        self._pn_hidden = self._pn_s[0][1].get_inputs()[0].shape[-1] // 2   # block 1 reads [R, 2 hidden]
        self._conv24 = _table_gemms(self._s)

    @classmethod
    def load(cls, model_dir: str | Path | None = None, precision: str = "int8", threads: int = 2,
             spinning: bool = False, optimization: str = "all", verify: bool = True,
             split_norms: bool = True, crop_parallel: bool = True, shared_arena: bool = True) -> "Nets":
        """Open `model_dir` (default: `default_model_dir()`), verify the manifest hashes, create and
        warm up the sessions. precision: "int8" (static QDQ) or "fp32"; threads: ORT intra-op threads
        (decoder_mlp and the PointNet blocks: that many 1-thread sessions over interleaved chunks instead);
        spinning: let idle ORT threads spin (lower latency, burns CPU); optimization: ORT graph
        optimisation level "basic" | "extended" | "all"; split_norms: run a decoder the manifest lists in
        `split_graphs` as its parts with the norms in numba (False: its whole graph, the reference);
        crop_parallel: with threads > 1, also one 1-thread session set of the batch graphs per worker, which
        takes a group of a batch's crops through encode, fuse and decode (the same floats; False: batches
        run on intra-op threads); shared_arena: every session allocates from one process-wide CPU arena
        (onnxruntime's environment allocator) instead of an arena each."""
        import onnxruntime as ort

        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        levels = {"basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
        if optimization not in levels:
            raise ValueError(f"optimization must be one of {tuple(levels)}, got {optimization!r}")
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        model_dir = Path(model_dir) if model_dir is not None else default_model_dir()
        manifest = read_manifest(model_dir)
        files = manifest["graphs"].get(precision)
        if not isinstance(files, dict):
            raise ModelError(f"{model_dir / MANIFEST_NAME}: no {precision!r} graphs in this folder (it has "
                             f"{sorted(manifest['graphs'])}): load another precision, or export {precision!r} "
                             f"with tools/export/to_onnx.py (an fp32-only export skips INT8)")
        if not all(g in files for g in GRAPHS):
            missing = [g for g in GRAPHS if g not in files]
            raise ModelError(f"{model_dir / MANIFEST_NAME}: no complete {precision!r} graph set {GRAPHS}: missing "
                             f"{missing} (precisions listed: {sorted(manifest['graphs'])}; a folder exported before "
                             f"this runtime's graph set: re-export it with tools/export/to_onnx.py)")
        split = manifest.get("split_graphs", {}).get(precision, {}).get("decoder") if split_norms else None
        if split is not None and (not isinstance(split, dict) or not isinstance(split.get("parts"), list)
                                  or not isinstance(split.get("norms"), list)
                                  or len(split["parts"]) != len(split["norms"]) + 1):
            raise ModelError(f"{model_dir / MANIFEST_NAME}: split_graphs.{precision}.decoder must be "
                             f"{{parts: [K+1 files], norms: [K specs]}}, got {split!r:.200}")
        split_files = [f for f in split["parts"] + [split.get("last_valid")] if f] if split else []
        if verify:
            verify_files(model_dir, manifest, [files[g] for g in GRAPHS] + split_files)
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.graph_optimization_level = levels[optimization]
        so.log_severity_level = 3
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        # keep ORT's CPU memory arena (the default): without it every intermediate tensor is a malloc from
        # several threads and glibc's heaps fragment; soak (tools/soak.py --max-voxels 400 --threads 2),
        # RSS at frames 0/60/120: arena 365/606/607 MiB (flat after frame 60), no arena 265/850/1303 MiB
        so.enable_cpu_mem_arena = True
        if shared_arena:
            _register_shared_arena(ort)
            so.add_session_config_entry("session.use_env_allocators", "1")
        row_graphs = POINTNET_GRAPHS + ("decoder_mlp",)

        def file_session(name):             # with `so` as it is at the call (its thread count changes below)
            return ort.InferenceSession(str(model_dir / name), so, providers=["CPUExecutionProvider"])

        def session(g):
            return file_session(files[g])

        sessions = {g: session(g) for g in GRAPHS if g not in row_graphs}
        so.intra_op_num_threads = 1
        workers = [{g: session(g) for g in row_graphs} for _ in range(int(threads))]
        sessions.update(workers[0])
        chain = None
        if split is not None:
            so.intra_op_num_threads = int(threads)
            try:
                norms = [CodeNorm.from_spec(n) for n in split["norms"]]
            except (KeyError, TypeError, ValueError) as e:
                raise ModelError(f"{model_dir / MANIFEST_NAME}: split_graphs.{precision}.decoder: "
                                 f"bad norm ({e})") from e
            chain = _chain(split_files, norms, "last_valid" in split, file_session)
        lanes = []
        if crop_parallel and int(threads) > 1:
            so.intra_op_num_threads = 1
            for _ in range(int(threads)):
                s = {g: session(g) for g in CONV24_GRAPHS + ("encoder", "fusion")
                     + (("decoder",) if chain is None else ())}
                lanes.append(_Lane(s["encoder"], s["fusion"], tuple(_table_gemms(s)), s.get("decoder"),
                                   None if chain is None else _chain(split_files, chain[1], chain[2] is not None,
                                                                     file_session)))
        nets = cls(sessions, manifest, model_dir, precision, [w["decoder_mlp"] for w in workers],
                   [[w[g] for g in POINTNET_GRAPHS] for w in workers], chain, lanes)
        nets._warm_up()
        return nets

    def _warm_up(self) -> None:
        lo = np.zeros((2, 3), np.float32)
        hi = lo + np.float32(self.input_size_m)
        pts = np.full((16, 3), self.input_size_m / 2, np.float32)
        lat = self.encode(pts, np.arange(16) % 2, lo, hi)                   # 2 crops: on the lanes, if any
        fused = self.fuse(lat)
        self.decode_grid(fused, lo, hi, lo + 0.1, n=4)
        self.decode_points(fused, lo, hi, np.broadcast_to(pts[:4], (2, 4, 3)))
        if self._lanes:                                                       # 1 crop: the batch sessions
            one = self.fuse(self.encode(pts, np.zeros(16, np.int64), lo[:1], hi[:1]))
            self.decode_grid(one, lo[:1], hi[:1], lo[:1] + 0.1, n=4)
        pos = np.zeros((8, self.feature_channels), np.float32)
        feat = np.ones((8, self._mlp_feature_cols), np.float32)
        for session in self._mlp_s[1:]:
            session.run(None, {"position": pos, "features": feat})
        for blocks in self._pn_s[1:]:
            net = blocks[0].run(None, {"points": pts})[0]
            for block in blocks[1:]:
                net = block.run(None, {"x": np.concatenate([net, net], axis=1)})[0]

    # ------------------------------------------------------------------ nets

    def encode(self, points, crop_index, crop_lo, crop_hi, share_cells: bool = True) -> np.ndarray:
        """points [N,3] world, crop_index [N] (0..B-1, the crop each point feeds), crop_lo/hi [B,3]
        input-volume bounds -> latents [B,128,6,6,6]. Every point must lie in its crop (bounds inclusive).
        share_cells: run the PointNet once for the cells that overlapping crops share (same result;
        False runs every (point, crop) pair, as the reference). With lanes, the PointNet runs over the whole
        batch (its row chunks over every worker: crop groups would repeat the points their crops share,
        +51% rows in 4 groups of a Redwood frame), then contiguous crop groups (about equal in occupied
        cells + a crop's mean) take the sparse 24^3 stage and the encoder graph on their own lane (the same
        floats)."""
        pts, ci, lo, hi = self._encoder_inputs(points, crop_index, crop_lo, crop_hi)
        b = lo.shape[0]
        keys, x = self._occupied_cells(pts, ci, lo, hi, share_cells)
        if len(self._lanes) < 2 or b < 2:
            return self.encode_pooled(self._pooled(keys, x, b))
        if np.any(keys[1:] < keys[:-1]):
            order = np.argsort(keys, kind="stable")
            keys, x = keys[order], x[order]
        counts = np.bincount(keys // cp.N_CELLS, minlength=b)
        weights = counts + max(counts.mean(), 1.0)
        groups = crop_groups(weights, ENCODE_GROUPS_PER_LANE * len(self._lanes))
        queue = sorted(groups, key=lambda g: -weights[g[0]:g[1]].sum())     # largest first
        starts = np.concatenate([[0], np.cumsum(counts)])
        out = np.empty((b,) + self.latent_shape, np.float32)
        lock = threading.Lock()

        def take():
            with lock:
                return queue.pop(0) if queue else None

        def work(i, workers):
            lane = self._lanes[i]
            for b0, b1 in iter(take, None):
                k0, k1 = starts[b0], starts[b1]
                pooled = ss.pooled_stage(keys[k0:k1] - b0 * cp.N_CELLS, x[k0:k1], b1 - b0, *lane.conv24)
                out[b0:b1] = lane.encoder.run(None, {"pooled": pooled})[0]

        self._run_workers(min(len(self._lanes), len(groups)), work)
        return out

    def pooled(self, points, crop_index, crop_lo, crop_hi, share_cells: bool = True) -> np.ndarray:
        """encode()'s inputs -> the 24^3 stage and maxpool [B,32,12,12,12] (the `encoder` graph's input,
        which the INT8 calibration feeds it)."""
        pts, ci, lo, hi = self._encoder_inputs(points, crop_index, crop_lo, crop_hi)
        return self._pooled(*self._occupied_cells(pts, ci, lo, hi, share_cells), lo.shape[0])

    def encode_pooled(self, pooled: np.ndarray) -> np.ndarray:
        """[B,32,12,12,12] (`pooled` / `pooled_grid`) -> latents [B,128,6,6,6] (the 12^3 and 6^3 stages)."""
        return self._s["encoder"].run(None, {"pooled": pooled})[0]

    def encode_grid(self, grid) -> np.ndarray:
        """Feature grids [B,32,24,24,24] ([C,z,y,x], e.g. `feature_grid`) -> latents [B,128,6,6,6]."""
        return self.encode_pooled(self.pooled_grid(grid))

    def pooled_grid(self, grid) -> np.ndarray:
        """Feature grids [B,32,24,24,24] -> the U-Net's 24^3 stage and maxpool [B,32,12,12,12] (the
        `encoder` graph's input, from a dense grid)."""
        g = _f32("grid", grid, (self.feature_channels, self.grid, self.grid, self.grid), 5)
        return self._pooled(*ss.active_cells(g), g.shape[0])

    def _pooled(self, keys, x, n_crops: int) -> np.ndarray:
        return ss.pooled_stage(keys, x, n_crops, *self._conv24, run_workers=self._split)

    @staticmethod
    def _encoder_inputs(points, crop_index, crop_lo, crop_hi):
        """Validated (points [N,3] f32, crop_index [N] i64, crop_lo, crop_hi [B,3] f32)."""
        lo = _f32("crop_lo", crop_lo, (3,))
        hi = _f32("crop_hi", crop_hi, (3,))
        if lo.shape != hi.shape or lo.shape[0] == 0:
            raise ValueError(f"crop_lo {lo.shape} and crop_hi {hi.shape} must both be [B,3] with B >= 1")
        if not (hi > lo).all():
            raise ValueError("crop_hi must exceed crop_lo on every axis")
        pts = _f32("points", points, (3,))
        ci = np.asarray(crop_index)
        if ci.dtype.kind not in "iu" or ci.shape != (pts.shape[0],):
            raise ValueError(f"crop_index: expected an integer array of shape ({pts.shape[0]},), got {ci.dtype} {ci.shape}")
        ci = ci.astype(np.int64)
        if len(ci) and (ci.min() < 0 or ci.max() >= lo.shape[0]):
            raise ValueError(f"crop_index out of range 0..{lo.shape[0] - 1}: min {ci.min()}, max {ci.max()}")
        outside = ~np.all((pts >= lo[ci]) & (pts <= hi[ci]), axis=1)
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(f"{int(outside.sum())} points lie outside their crop's input volume, e.g. point {i} "
                             f"{pts[i].tolist()} not in crop {ci[i]} [{lo[ci[i]].tolist()}, {hi[ci[i]].tolist()}]")
        return pts, ci, lo, hi

    def _point_features(self, pts, ci, lo, hi, share_cells: bool):
        """(PoolingPlan, PointNet features [R,32] of its rows, None without points)."""
        plan = cp.pooling_plan(pts, ci, lo, hi, share=share_cells)
        if plan.row_point.shape[0] == 0:
            return plan, None
        return plan, self._pointnet(plan)

    def _run_workers(self, workers: int, work) -> None:
        """work(i, workers) for i in 0..workers-1 on the pool (worker i takes items i::workers); a single
        worker runs in the calling thread, none not at all."""
        if workers == 1:
            work(0, 1)
        elif workers > 1:
            for f in [self._pool.submit(work, i, workers) for i in range(workers)]:
                f.result()

    def _split(self, work) -> None:
        """work(i, workers) over one worker per PointNet session set (the numba splits of the sparse
        stage and the decoder's code norms)."""
        self._run_workers(len(self._pn_s), work)

    def _pointnet(self, plan: cp.PoolingPlan, chunk_rows: int = _PN_CHUNK) -> np.ndarray:
        """PointNet features [R,32] of a plan's rows. Each worker runs its own 1-thread block sessions:
        block 0 over chunks of the unique points, then blocks 1..4 and the poolings between them over
        chunks of whole segments (`cp.row_chunks`), with no sync between blocks. The graphs are row-wise
        and the pooling per segment, so the chunks give the floats of one call, provided block 0's chunks
        are multiples of _PN_ALIGN points: its positional encoding's Sin/Cos take a vector path over whole
        SIMD vectors and a scalar path (other floats) on the tail, so every chunk but the last must be
        whole vectors (chunks of 333 points differ in the last bit; blocks 1..4 (GEMMs, Relu, Add) take
        any row count)."""
        pts = plan.points
        net0 = np.empty((pts.shape[0], self._pn_hidden), np.float32)
        out = np.empty((plan.row_point.shape[0], self.feature_channels), np.float32)
        step = max(_PN_ALIGN, chunk_rows // _PN_ALIGN * _PN_ALIGN)
        spans = [(s, min(s + step, pts.shape[0])) for s in range(0, pts.shape[0], step)]
        chunks = cp.row_chunks(plan, chunk_rows)

        def block0(i, workers):
            for s, e in spans[i::workers]:
                net0[s:e] = self._pn_s[i][0].run(None, {"points": pts[s:e]})[0]

        def blocks(i, workers):
            for c in chunks[i::workers]:
                x = cp.pool_concat_chunk(net0, plan.row_point[c.r0:c.r1], c)
                local = np.arange(c.r1 - c.r0, dtype=np.int64)
                for j, block in enumerate(self._pn_s[i][1:]):
                    net = block.run(None, {"x": x})[0]
                    if j < len(POINTNET_GRAPHS) - 2:
                        x = cp.pool_concat_chunk(net, local, c)
                out[c.r0:c.r1] = net

        self._run_workers(min(len(self._pn_s), len(spans)), block0)
        self._run_workers(min(len(self._pn_s), len(chunks)), blocks)
        return out

    def _occupied_cells(self, pts, ci, lo, hi, share_cells: bool):
        """(keys [K] b * 24^3 + cell, scatter-mean features [K,32]) of the occupied grid cells."""
        plan, net = self._point_features(pts, ci, lo, hi, share_cells)
        if net is None:
            return np.zeros(0, np.int64), np.zeros((0, self.feature_channels), np.float32)
        return cp.mean_cells(net, plan)

    def _feature_grid(self, pts, ci, lo, hi, share_cells: bool) -> np.ndarray:
        plan, net = self._point_features(pts, ci, lo, hi, share_cells)
        if net is None:
            return np.zeros((lo.shape[0], self.feature_channels, self.grid, self.grid, self.grid), np.float32)
        return cp.mean_grid(net, plan)

    def feature_grid(self, points, crop_index, crop_lo, crop_hi, share_cells: bool = True) -> np.ndarray:
        """The encoder's scatter-mean PointNet features [B,32,24,24,24] ([C,z,y,x]) of encode()'s
        inputs (the dense torch U-Net's input; `pooled_grid` turns it into the `encoder` graph's)."""
        return self._feature_grid(*self._encoder_inputs(points, crop_index, crop_lo, crop_hi), share_cells)

    def fuse(self, latent_mean) -> np.ndarray:
        """latent_mean [B,128,6,6,6] (latent_sum / count) -> fused latents [B,128,6,6,6]."""
        z = _f32("latent_mean", latent_mean, self.latent_shape, 5)
        if len(self._lanes) < 2 or z.shape[0] < 2:
            return self._s["fusion"].run(None, {"latent_mean": z})[0]
        groups = crop_groups(np.ones(z.shape[0]), len(self._lanes))
        out = np.empty_like(z)

        def work(i, workers):
            b0, b1 = groups[i]
            out[b0:b1] = self._lanes[i].fusion.run(None, {"latent_mean": z[b0:b1]})[0]

        self._run_workers(len(groups), work)
        return out

    def feature_volume(self, latents) -> np.ndarray:
        """latents [B,128,6,6,6] -> decoder feature volumes [B,32,24,24,24] (a view of the graph's
        channel-last [B,24,24,24,32]; decoding reads that output directly)."""
        z = _f32("latents", latents, self.latent_shape, 5)
        return self._volume_cl(z)[0].transpose(0, 4, 1, 2, 3)

    def _volume_cl(self, z: np.ndarray, box=None, lane: _Lane | None = None) -> tuple[np.ndarray, int]:
        """Validated latents [B,128,6,6,6] -> (channel-last feature volumes, off): the decoder graph, or its
        parts with the code norms between them (split across the row workers' threads), [B,24,24,24,32]
        and off 0; given box (first, last) voxel indices that the queries read (`_grid_box`), a cut
        decoder with an unpadded last part computes only that cube: [B,S,S,S,32], S = last - first + 1,
        off = first (the same floats there). lane: run on its sessions, the norms serial in this thread."""
        chain = self._decoder_chain if lane is None else lane.chain
        if chain is None:
            return (self._s["decoder"] if lane is None else lane.decoder).run(None, {"latents": z})[0], 0
        parts, norms, last_valid = chain
        x = parts[0].run(None, {"latents": z})[0]
        for j, (norm, part) in enumerate(zip(norms, parts[1:])):
            codes = norm(x, self._split if lane is None else None)
            if j == len(norms) - 1 and last_valid is not None and box is not None \
                    and box[0] >= 1 and box[1] <= self.grid - 2:
                a, e = box[0] - 1, box[1] + 2                         # the cube grown by the 3^3 conv's radius
                return last_valid.run(None, {CODES_INPUT: np.ascontiguousarray(codes[:, a:e, a:e, a:e])})[0], box[0]
            x = part.run(None, {CODES_INPUT: codes})[0]
        return x, 0

    def _axis_terms(self, coords: np.ndarray) -> np.ndarray:
        """coords [K,3] world -> [K,3,32] first-layer position terms T_a(coords[:, a]) per axis a."""
        return self._s["decoder_pos"].run(None, {"points": coords})[0]

    def position_terms(self, points: np.ndarray) -> np.ndarray:
        """[K,3] world query points -> [K,32] first-layer position terms (fc_p(PE(p)) without its bias)."""
        t = self._axis_terms(points)
        return (t[:, 0] + t[:, 1]) + t[:, 2]

    def _crops(self, latents, crop_lo, crop_hi, b: int):
        """Validated (latents [B,128,6,6,6], crop_lo, crop_hi [B,3]) for B = b query batches."""
        lo = _f32("crop_lo", crop_lo, (3,))
        hi = _f32("crop_hi", crop_hi, (3,))
        if lo.shape[0] != b or hi.shape[0] != b or np.shape(latents)[0] != b:
            raise ValueError(f"batch sizes differ: latents {np.shape(latents)[0]}, crop_lo {lo.shape[0]}, "
                             f"crop_hi {hi.shape[0]}, queries {b}")
        return _f32("latents", latents, self.latent_shape, 5), lo, hi

    def _decode(self, z, lo, hi, n_queries: int, chunk_fn, box=None) -> np.ndarray:
        """Logits [B * n_queries] of each crop's queries (inputs from `_crops`): the decoder volume (of
        `box` if given, see `_volume_cl`), then per chunk of _MLP_CHUNK queries
        chunk_fn(volume_cl, b0, n_full, off, lo, ext, start, stop, feat, pos) (a nogil numba kernel writing
        the chunk's sampled features and position terms; volume_cl holds crops b0..) and decoder_mlp on
        them, each worker on its own 1-thread MLP session. With lanes, each worker first computes the volume
        of its contiguous crop group, then takes the chunks of its group and, once done, helps with the
        other groups' remaining chunks (no barrier between the volume and the MLP); else the volume of the
        whole batch comes first and the workers take interleaved chunks (one chunk's sampling overlaps
        another's MLP)."""
        ext = hi - lo
        b = lo.shape[0]
        out = np.empty(b * n_queries, np.float32)
        lanes = len(self._lanes) >= 2 and b >= 2
        groups = crop_groups(np.ones(b), len(self._lanes)) if lanes else [(0, b)]
        queues = [[(s, min(s + _MLP_CHUNK, b1 * n_queries)) for s in range(b0 * n_queries, b1 * n_queries,
                                                                           _MLP_CHUNK)] for b0, b1 in groups]
        if not lanes:
            volumes = [self._volume_cl(z, box)]
        else:
            volumes = [None] * len(groups)
            ready = [threading.Event() for _ in groups]
            taken = [0] * len(groups)
            lock = threading.Lock()

        def take(g):
            with lock:
                k = taken[g]
                taken[g] += 1
            return queues[g][k] if k < len(queues[g]) else None

        def run_chunks(i, g, chunks):
            session = self._mlp_s[i]
            feat = np.empty((_MLP_CHUNK, self._mlp_feature_cols), np.float32)
            pos = np.empty((_MLP_CHUNK, self.feature_channels), np.float32)
            volume_cl, off = volumes[g]
            for s, e in chunks:
                chunk_fn(volume_cl, groups[g][0], self.grid, off, lo, ext, s, e, feat, pos)
                out[s:e] = session.run(None, {"position": pos[:e - s], "features": feat[:e - s]})[0]

        def interleaved(i, workers):
            run_chunks(i, 0, queues[0][i::workers])

        def by_group(i, workers):
            try:
                b0, b1 = groups[i]
                volumes[i] = self._volume_cl(z[b0:b1], box, self._lanes[i])
            finally:
                ready[i].set()                      # a failed volume leaves None: the others skip its chunks
            for g in [i] + [g for g in range(len(groups)) if g != i]:
                ready[g].wait()
                if volumes[g] is not None:
                    run_chunks(i, g, iter(lambda: take(g), None))

        if lanes:
            self._run_workers(len(groups), by_group)
        else:
            self._run_workers(min(len(self._mlp_s), len(queues[0])), interleaved)
        return out

    def decode_points(self, latents, crop_lo, crop_hi, queries) -> np.ndarray:
        """Occupancy logits [B,M] at world query points [B,M,3] of each crop (outside the input volume
        the features are clamped to its border, as in the reference)."""
        q = _f32("queries", queries, (3,), 3)
        b, m = q.shape[:2]
        crops = self._crops(latents, crop_lo, crop_hi, b)
        terms = self._axis_terms(q.reshape(-1, 3))

        def chunk(volume_cl, b0, n_full, off, lo, ext, s, e, feat, pos):
            _points_chunk(volume_cl, b0, n_full, off, q, terms, lo, ext, s, e, feat, pos)

        return self._decode(*crops, m, chunk).reshape(b, m)

    def decode_grid(self, latents, crop_lo, crop_hi, query_lo, size: float = 1.0, n: int = 25) -> np.ndarray:
        """Logits [B,n,n,n] ([kx,ky,kz]) on the grid query_lo + k * size / n, k = 0..n-1 per axis."""
        qlo = _f32("query_lo", query_lo, (3,))
        if n < 1 or not size > 0:
            raise ValueError(f"need n >= 1 and size > 0, got n={n}, size={size}")
        b = qlo.shape[0]
        crops = self._crops(latents, crop_lo, crop_hi, b)
        axes = grid_axes(qlo, size, n)
        terms = self._axis_terms(np.ascontiguousarray(axes.reshape(b * n, 3)))     # [B n, 3, 32]

        def chunk(volume_cl, b0, n_full, off, lo, ext, s, e, feat, pos):
            _grid_chunk(volume_cl, b0, n_full, off, axes, terms, lo, ext, s, e, feat, pos)

        z, lo, hi = crops
        return self._decode(z, lo, hi, n ** 3, chunk, box=_grid_box(axes, lo, hi - lo, self.grid)).reshape(b, n, n, n)
