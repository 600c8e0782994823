"""EdgeConfig: the typed, validated configuration of the mapping runtime (YAML in, YAML out).

Defaults are the paper's CPU configuration (architecture.md §3): 1 m voxels, 1.2 m input volumes,
query volume = voxel (no boundary interpolation), 25^3 queries per voxel, 5% input sampling,
voxel update threshold 5% of the frame's sampled points, tau_occ 0.05, depth truncation 3 m.

Frames: ``map_frame`` is the frame of every pose, point and query handed to ``Edge`` ("ned", the
MAVLink local frame, by default; "enu" selectable). The nets run in a y-up network frame;
``EdgeConfig.network_from_map`` (T_net_map, 4x4) is the one place that maps between them. It is
derived from ``map_frame`` unless ``T_net_map`` is given (datasets such as Redwood pass their
alignment matrix A here). The voxel lattice is axis-aligned in the network frame with its origin at
``lattice_origin_net_m`` (network-frame metres).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbx_edge import frames

PRECISIONS = ("int8", "fp32")
EVIDENCE_FLOOR_MISSES = 4  # node log-odds never go below -4 misses (neural_map.EV_MIN)
# T_net_map for the Redwood apartment frames (their world frame -> y-up network frame): the golden
# alignment A = T_y(2.7) R_z(0) R_y(-32.6 deg) R_x(-35 deg) diag(1,-1,-1,1), applied as A @ T_world_cam.
REDWOOD_T_NET_WORLD = [[0.842452397, -0.309026227, 0.44133519, 0.0],
                       [0.0, -0.819152044, -0.573576436, 2.7],
                       [0.538770785, 0.483210844, -0.690096603, 0.0],
                       [0.0, 0.0, 0.0, 1.0]]


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names it."""


@dataclass
class EdgeConfig:
    """Runtime configuration. Units are in the names; validated on construction."""

    # Frames and lattice.
    map_frame: str = "ned"  # frame of poses, points and queries: "ned" | "enu"
    T_net_map: list | None = None  # 4x4 rigid transform map -> network frame; None: from map_frame
    lattice_origin_net_m: tuple = (0.0, 0.0, 0.0)  # voxel lattice origin, network frame
    # Voxels and queries (paper Sec. 3: d_V, d_I, d_q).
    voxel_size_m: float = 1.0  # d_V
    input_size_m: float = 1.2  # d_I, input volume edge (voxel grown by (d_I - d_V)/2 per side)
    queries_per_axis: int = 25  # decoded occupancy grid per voxel: n^3 nodes, spacing d_V/n
    boundary_interpolation: bool = False  # d_q = d_V + (d_I - d_V)/2 and linear blending (Sec. 3.3)
    # Depth frames.
    depth_min_m: float = 0.0  # points need depth > depth_min_m
    depth_max_m: float = 3.0  # truncation: points need depth < depth_max_m
    depth_units_per_m: float = 1000.0  # uint16 depth scale (mm)
    # Integration.
    sampling_ratio: float = 0.05  # fraction of a frame's valid points kept, uniformly at random
    sampling_seed: int = 0  # seed of the sampling generator (one stream per Edge)
    voxel_update_threshold: float = 0.05  # a voxel is encoded if its input volume holds > this
    #                                      fraction of the frame's sampled points
    latent_unobserved_weight: float = 0.3  # weight of a frame's latent in a 0.2 m latent cell where that
    #                                        frame had no sampled point (the voxel's running mean is weighted
    #                                        per cell; 1.0: the paper's plain mean over the N_v updates)
    carve_free_space: bool = True  # allocate voxels crossed by sensor rays as observed free space
    accumulate_below_threshold: bool = True  # a never-encoded voxel's points from frames below the update
    #                                          threshold are kept and encoded once they pass it together
    decode_max_voxels_per_frame: int = 0  # 0: decode every dirty voxel each frame; else a budget
    # Memory bound for long flights: evicted voxels are dropped and become unknown, never free.
    max_voxels: int = 0  # 0: no bound; else at most this many voxels after each frame (farthest go first)
    map_radius_m: float = 0.0  # 0: no bound; else voxels whose centre is farther from the sensor are dropped
    # Occupancy.
    tau_occ: float | None = None  # a query node is free if P_occ < tau_occ; None: the models' value
    measured_nodes_occupied: bool = True  # node evidence in queries (neural_map): a node holding a return is
    #                                       occupied until later rays clear it, one no ray reached is unknown;
    #                                       false: the decoded net alone (never the mesh, which is the net's)
    evidence_hit_logodds: int = 2  # a return's log-odds, in misses: frames whose rays must cross a node hit
    #                                once before it reads free again (clamped at 3x this)
    evidence_miss_margin_m: float = 0.04  # the last this many metres before a ray's return see nodes but
    #                                       clear none (depth noise, grazing rays)
    evidence_clears_net_misses: int = 4  # k in 1..4: a node whose rays missed it in k more frames than they
    #                                      hit it reads free even where the net decodes it occupied; 0: never
    # Models.
    model_dir: str | None = None  # exported ONNX models; None: the bundled default
    model_precision: str = "int8"  # "int8" (static QDQ) | "fp32"
    inference_threads: int = 2  # onnxruntime intra-op threads

    def __post_init__(self):
        self.validate()

    # --- validation -----------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ConfigError naming the first invalid value."""
        if self.map_frame not in frames.MAP_FRAMES:
            raise ConfigError(f"map_frame must be one of {frames.MAP_FRAMES}, got {self.map_frame!r}")
        if self.T_net_map is not None:
            try:
                self.T_net_map = frames.rigid_transform(self.T_net_map, "T_net_map").tolist()
            except ValueError as e:
                raise ConfigError(str(e)) from None
        origin = tuple(float(v) for v in np.asarray(self.lattice_origin_net_m, dtype=np.float64).ravel())
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ConfigError(f"lattice_origin_net_m must be 3 finite numbers, got {self.lattice_origin_net_m!r}")
        self.lattice_origin_net_m = origin
        _check_range("voxel_size_m", self.voxel_size_m, 0.05, 10.0)
        _check_range("input_size_m", self.input_size_m, self.voxel_size_m, 3.0 * self.voxel_size_m)
        if not isinstance(self.queries_per_axis, int) or isinstance(self.queries_per_axis, bool) \
                or not 2 <= self.queries_per_axis <= 128:
            raise ConfigError(f"queries_per_axis must be an integer in [2, 128], got {self.queries_per_axis!r}")
        _check_bool("boundary_interpolation", self.boundary_interpolation)
        _check_bool("carve_free_space", self.carve_free_space)
        _check_bool("measured_nodes_occupied", self.measured_nodes_occupied)
        _check_bool("accumulate_below_threshold", self.accumulate_below_threshold)
        _check_int("evidence_hit_logodds", self.evidence_hit_logodds, 1, 40)
        _check_range("evidence_miss_margin_m", self.evidence_miss_margin_m, 0.0, 10.0)
        _check_int("evidence_clears_net_misses", self.evidence_clears_net_misses, 0, EVIDENCE_FLOOR_MISSES)
        if self.boundary_interpolation and self.input_size_m <= self.voxel_size_m:
            raise ConfigError("boundary_interpolation needs input_size_m > voxel_size_m")
        _check_range("depth_min_m", self.depth_min_m, 0.0, 100.0)
        _check_range("depth_max_m", self.depth_max_m, 0.0, 100.0, low_open=True)
        if self.depth_max_m <= self.depth_min_m:
            raise ConfigError(f"depth_max_m ({self.depth_max_m}) must exceed depth_min_m ({self.depth_min_m})")
        _check_range("depth_units_per_m", self.depth_units_per_m, 0.0, 1e6, low_open=True)
        _check_range("sampling_ratio", self.sampling_ratio, 0.0, 1.0, low_open=True)
        if not isinstance(self.sampling_seed, int) or isinstance(self.sampling_seed, bool) or self.sampling_seed < 0:
            raise ConfigError(f"sampling_seed must be a non-negative integer, got {self.sampling_seed!r}")
        _check_range("voxel_update_threshold", self.voxel_update_threshold, 0.0, 1.0, high_open=True)
        _check_range("latent_unobserved_weight", self.latent_unobserved_weight, 0.0, 1.0, low_open=True)
        if not isinstance(self.decode_max_voxels_per_frame, int) or self.decode_max_voxels_per_frame < 0:
            raise ConfigError("decode_max_voxels_per_frame must be a non-negative integer, "
                              f"got {self.decode_max_voxels_per_frame!r}")
        if not isinstance(self.max_voxels, int) or isinstance(self.max_voxels, bool) or self.max_voxels < 0:
            raise ConfigError(f"max_voxels must be a non-negative integer (0: no bound), got {self.max_voxels!r}")
        _check_range("map_radius_m", self.map_radius_m, 0.0, 1e5)
        if self.tau_occ is not None:
            _check_range("tau_occ", self.tau_occ, 0.0, 1.0, low_open=True, high_open=True)
        if self.model_dir is not None and not isinstance(self.model_dir, str):
            self.model_dir = str(self.model_dir)
        if not isinstance(self.inference_threads, int) or not 1 <= self.inference_threads <= 64:
            raise ConfigError(f"inference_threads must be an integer in [1, 64], got {self.inference_threads!r}")
        if self.model_precision not in PRECISIONS:
            raise ConfigError(f"model_precision must be one of {PRECISIONS}, got {self.model_precision!r}")

    # --- derived --------------------------------------------------------------------------------
    @property
    def network_from_map(self) -> np.ndarray:
        """T_net_map [4,4] float64: map frame -> y-up network frame."""
        if self.T_net_map is not None:
            return np.asarray(self.T_net_map, dtype=np.float64)
        return frames.network_from_map(self.map_frame)

    @property
    def map_from_network(self) -> np.ndarray:
        """T_map_net [4,4] float64."""
        return frames.invert_transform(self.network_from_map)

    @property
    def query_size_m(self) -> float:
        """d_q: d_V, or d_V + (d_I - d_V)/2 with boundary interpolation."""
        if self.boundary_interpolation:
            return self.voxel_size_m + 0.5 * (self.input_size_m - self.voxel_size_m)
        return self.voxel_size_m

    @property
    def query_spacing_m(self) -> float:
        """Spacing of the decoded occupancy nodes (a global lattice): d_V / n."""
        return self.voxel_size_m / self.queries_per_axis

    # --- YAML -----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["lattice_origin_net_m"] = list(self.lattice_origin_net_m)
        return d

    @classmethod
    def from_dict(cls, d: dict | None) -> "EdgeConfig":
        """Build from a mapping; unknown keys are rejected by name."""
        d = dict(d or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config key(s) {unknown}; known keys: {sorted(known)}")
        for name in ("voxel_size_m", "input_size_m", "depth_min_m", "depth_max_m", "depth_units_per_m",
                     "sampling_ratio", "voxel_update_threshold", "map_radius_m", "evidence_miss_margin_m"):
            if name in d and isinstance(d[name], int) and not isinstance(d[name], bool):
                d[name] = float(d[name])
        return cls(**d)

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)

    @classmethod
    def from_yaml(cls, path_or_text) -> "EdgeConfig":
        """Load from a YAML file path (str/Path to an existing file) or YAML text."""
        import yaml

        text = path_or_text
        if isinstance(path_or_text, Path) or (isinstance(path_or_text, str) and "\n" not in path_or_text
                                              and Path(path_or_text).is_file()):
            text = Path(path_or_text).read_text()
        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f"config is not valid YAML: {e}") from None
        if d is not None and not isinstance(d, dict):
            raise ConfigError(f"config YAML must be a mapping of keys to values, got {type(d).__name__}")
        return cls.from_dict(d)


def _check_bool(name, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{name} must be true or false, got {v!r}")


def _check_int(name, v, lo, hi):
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ConfigError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")


def _check_range(name, v, lo, hi, low_open=False, high_open=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, got {v!r}")
    bad_lo = v <= lo if low_open else v < lo
    bad_hi = v >= hi if high_open else v > hi
    if bad_lo or bad_hi:
        lb = "(" if low_open else "["
        hb = ")" if high_open else "]"
        raise ConfigError(f"{name} must be in {lb}{lo}, {hi}{hb}, got {v}")


def dump_config(path: str | None = None) -> str:
    """YAML of the config in `path` (validated), or of the defaults."""
    cfg = EdgeConfig.from_yaml(path) if path else EdgeConfig()
    return cfg.to_yaml()

