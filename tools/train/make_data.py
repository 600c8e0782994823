"""Pre-generate training crops from the simulator into npz shards (run it in the background).

    python -m tools.train.make_data --config tools/train/configs/backbone.yaml --split train --shards 200

Each shard is one procedural scene (seed = split seed base + shard index) and a flight through it:
depth frames are rendered with noise, back-projected, sampled (1%-20% of a frame's points, 5% the
deployment setting), moved into the network frame with a random yaw and lattice offset, and cut
into the crops the runtime would update. Shards that exist are skipped, so rerunning with more
``--shards`` extends a data set; a shard is written to a temporary name and renamed when complete.

Two shard layouts (``kind`` of the split):
- ``backbone``: one crop = the points of one scan or of a short accumulation of 2..5 scans, plus
  query points (uniform + near-surface) and their occupancy from the scene's solid test.
- ``fusion``: one crop = the points of up to 8 scans of a window (scan id per point), only scans
  that update the voxel at runtime, plus query points (for the reconstruction loss).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbx_edge.frames import invert_transform, network_from_map, transform_points
from nbx_edge.intrinsics import PRESETS
from tools.train import crops as C


@dataclass(frozen=True)
class SplitConfig:
    """One data split: which scenes, which shard layout, how scans are sampled."""

    kind: str = "backbone"               # backbone | fusion
    seed_base: int = 1000                # scene seed of shard i is seed_base + i
    scene_kinds: tuple[str, ...] = ("room", "apartment")
    flight_s: float = 20.0
    windows_per_shard: int = 24
    multi_scan_prob: float = 0.4         # backbone: probability of a 2..max_scans accumulation
    max_scans: int = 5                   # backbone accumulations; fusion windows are exactly window_scans
    window_scans: int = 8
    frame_stride: tuple[int, int] = (2, 8)   # frames between successive scans of a window (inclusive)
    deploy_fraction: float = 0.05
    deploy_prob: float = 0.5             # else log-uniform in [min_fraction, max_fraction]
    min_fraction: float = 0.01
    max_fraction: float = 0.20
    max_crops_per_window: int = 12

    @classmethod
    def from_dict(cls, d: dict) -> "SplitConfig":
        d = dict(d)
        for k in ("scene_kinds", "frame_stride"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class DataConfig:
    root: str = "runs/data"
    intrinsics: str = "primesense"
    seed: int = 0
    crops: C.CropConfig = field(default_factory=C.CropConfig)
    splits: dict = field(default_factory=dict)   # name -> SplitConfig

    @classmethod
    def from_dict(cls, d: dict) -> "DataConfig":
        d = dict(d)
        crops = C.CropConfig.from_dict(d.pop("crops", None))
        splits = {k: SplitConfig.from_dict(v) for k, v in d.pop("splits", {}).items()}
        return cls(crops=crops, splits=splits, **d)

    def split_dir(self, split: str) -> Path:
        return Path(self.root) / split


def get_data_config(config: dict) -> DataConfig:
    """DataConfig from a training config's ``data`` section."""
    return DataConfig.from_dict(config.get("data", {}))


def _scan_fraction(split: SplitConfig, rng: np.random.Generator) -> float:
    if rng.random() < split.deploy_prob:
        return split.deploy_fraction
    return float(np.exp(rng.uniform(np.log(split.min_fraction), np.log(split.max_fraction))))


class _FlightScans:
    """Renders (and caches) frames of one flight as world points; the only place the sim is used."""

    CACHE_FRAMES = 24

    def __init__(self, scene_seed: int, scene_kind: str, intrinsics_name: str, cfg: C.CropConfig,
                 flight_s: float = 20.0):
        from nbx_edge import sim

        self.rng = np.random.default_rng(scene_seed)
        self.scene = sim.make_scene(scene_seed, kind=scene_kind)
        # vary how the drone flies and looks: pitch, speed, height band
        self.flight = sim.make_flight(self.scene, scene_seed, duration_s=flight_s,
                                      speed_mps=float(self.rng.uniform(0.5, 1.5)),
                                      camera_pitch_deg=float(self.rng.uniform(-10.0, 35.0)),
                                      height_range_m=(0.6, 2.0))
        self.intrinsics = PRESETS[intrinsics_name]
        self.camera = sim.DepthCamera(self.intrinsics, seed=scene_seed)
        self.cfg = cfg
        self._cache: dict[int, np.ndarray] = {}

    @property
    def n_frames(self) -> int:
        return len(self.flight.T_world_cam)

    def world_points(self, frame: int) -> np.ndarray:
        """All valid points [N,3] float64 of a frame, in the scene's ENU world frame."""
        if frame not in self._cache:
            T = self.flight.T_world_cam[frame]
            depth = self.camera.render(self.scene, T, self.rng)
            pts = C.backproject(depth, self.intrinsics, self.cfg.depth_trunc_m).astype(np.float64)
            if len(self._cache) >= self.CACHE_FRAMES:
                self._cache.pop(next(iter(self._cache)))
            self._cache[frame] = transform_points(T, pts)
        return self._cache[frame]

    def occupied(self, points_world: np.ndarray, dilate_m: float = 0.0) -> np.ndarray:
        """[N] bool: inside a solid (dilate_m == 0, the exact test) or within dilate_m of one."""
        if dilate_m > 0:
            return np.asarray(self.scene.sdf(points_world) < dilate_m, dtype=bool)
        return np.asarray(self.scene.occupied(points_world), dtype=bool)


def _window_frames(n_frames: int, n_scans: int, split: SplitConfig, rng: np.random.Generator) -> list[int]:
    stride = int(rng.integers(split.frame_stride[0], split.frame_stride[1] + 1))
    span = stride * (n_scans - 1)
    if span >= n_frames:
        stride = max(1, (n_frames - 1) // max(1, n_scans - 1))
        span = stride * (n_scans - 1)
    start = int(rng.integers(0, max(1, n_frames - span)))
    return [min(start + k * stride, n_frames - 1) for k in range(n_scans)]


def _labels(scans: _FlightScans, queries_net: np.ndarray, T_net_world: np.ndarray, cfg: C.CropConfig) -> np.ndarray:
    q = transform_points(invert_transform(T_net_world), queries_net.reshape(-1, 3).astype(np.float64))
    return scans.occupied(q, cfg.label_dilate_m).reshape(queries_net.shape[:-1])


def backbone_crops(scans: _FlightScans, split: SplitConfig, cfg: C.CropConfig, rng: np.random.Generator) -> dict:
    """One shard's backbone crops as flat arrays (see module docstring)."""
    T_net_map = network_from_map("enu")
    out = {k: [] for k in ("points", "n_points", "voxel", "queries", "occ", "n_scans", "fraction")}
    for _ in range(split.windows_per_shard):
        n_scans = 1
        if split.max_scans > 1 and rng.random() < split.multi_scan_prob:
            n_scans = int(rng.integers(2, split.max_scans + 1))
        frames = _window_frames(scans.n_frames, n_scans, split, rng)
        T_net_world = C.random_augmentation(rng, T_net_map, cfg.voxel_size_m)
        fraction = _scan_fraction(split, rng)
        full, sampled = [], []
        for f in frames:
            pts = transform_points(T_net_world, scans.world_points(f))
            full.append(pts[::4])
            sampled.append(C.subsample(pts, fraction, rng))
        pts = np.concatenate(sampled)
        per_scan = len(pts) / n_scans
        voxels = C.updated_voxels(pts, int(per_scan), cfg)
        keys = list(voxels)
        rng.shuffle(keys)
        seeds = np.concatenate(full)
        for key in keys[: split.max_crops_per_window]:
            crop_pts = C.cap_points(pts[voxels[key]], cfg, rng)
            q = C.sample_queries(seeds, key, cfg, rng)
            out["points"].append(crop_pts.astype(np.float32))
            out["n_points"].append(len(crop_pts))
            out["voxel"].append(key)
            out["queries"].append(q)
            out["occ"].append(_labels(scans, q, T_net_world, cfg))
            out["n_scans"].append(n_scans)
            out["fraction"].append(fraction)
    return _pack(out)


def fusion_crops(scans: _FlightScans, split: SplitConfig, cfg: C.CropConfig, rng: np.random.Generator) -> dict:
    """One shard's fusion sequences: per crop the points of the scans that update it, scan id per point."""
    T_net_map = network_from_map("enu")
    out = {k: [] for k in ("points", "n_points", "scan", "voxel", "queries", "occ", "n_scans", "fraction")}
    for _ in range(split.windows_per_shard):
        frames = _window_frames(scans.n_frames, split.window_scans, split, rng)
        T_net_world = C.random_augmentation(rng, T_net_map, cfg.voxel_size_m)
        per_voxel: dict[tuple, list] = {}
        full = []
        fraction = _scan_fraction(split, rng)
        for s, f in enumerate(frames):
            pts = transform_points(T_net_world, scans.world_points(f))
            full.append(pts[::4])
            sampled = C.subsample(pts, fraction, rng)
            for key, ix in C.updated_voxels(sampled, len(sampled), cfg).items():
                per_voxel.setdefault(key, []).append((s, C.cap_points(sampled[ix], cfg, rng)))
        keys = list(per_voxel)
        rng.shuffle(keys)
        seeds = np.concatenate(full)
        for key in keys[: split.max_crops_per_window]:
            scan_pts = per_voxel[key]
            crop_pts = np.concatenate([p for _, p in scan_pts]).astype(np.float32)
            q = C.sample_queries(seeds, key, cfg, rng)
            out["points"].append(crop_pts)
            out["n_points"].append(len(crop_pts))
            out["scan"].append(np.concatenate([np.full(len(p), s, np.int8) for s, p in scan_pts]))
            out["voxel"].append(key)
            out["queries"].append(q)
            out["occ"].append(_labels(scans, q, T_net_world, cfg))
            out["n_scans"].append(len(scan_pts))
            out["fraction"].append(fraction)
    return _pack(out)


def _pack(out: dict) -> dict:
    if not out["voxel"]:
        return {}
    packed = {
        "points": np.concatenate(out["points"]).astype(np.float32),
        "offsets": np.concatenate([[0], np.cumsum(out["n_points"])]).astype(np.int64),
        "voxel": np.asarray(out["voxel"], dtype=np.int32),
        "queries": np.stack(out["queries"]).astype(np.float32),
        "occ": np.stack(out["occ"]).astype(bool),
        "n_scans": np.asarray(out["n_scans"], dtype=np.int16),
        "fraction": np.asarray(out["fraction"], dtype=np.float32),
    }
    if "scan" in out:
        packed["scan"] = np.concatenate(out["scan"]).astype(np.int8)
    return packed


def make_shard(data: DataConfig, split_name: str, index: int) -> Path | None:
    """Generate shard `index` of a split (skipped when it exists); returns its path or None if empty."""
    split = data.splits[split_name]
    out_dir = data.split_dir(split_name)
    path = out_dir / f"shard_{index:05d}.npz"
    if path.exists():
        return path
    scene_seed = split.seed_base + index
    kind = split.scene_kinds[index % len(split.scene_kinds)]
    rng = np.random.default_rng([data.seed, scene_seed])
    scans = _FlightScans(scene_seed, kind, data.intrinsics, data.crops, split.flight_s)
    make = fusion_crops if split.kind == "fusion" else backbone_crops
    arrays = make(scans, split, data.crops, rng)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not arrays:
        arrays = {"voxel": np.zeros((0, 3), np.int32)}
    arrays["scene_seed"] = np.int64(scene_seed)
    arrays["n_uniform"] = np.int64(data.crops.n_uniform)
    arrays["label_dilate_m"] = np.float32(data.crops.label_dilate_m)
    tmp = out_dir / f".tmp_{os.getpid()}_{index:05d}.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


def main(config: Path, split: str, shards: int, start: int = 0) -> None:
    import yaml
    from tqdm import tqdm

    data = get_data_config(yaml.safe_load(Path(config).read_text()))
    if split not in data.splits:
        raise SystemExit(f"split {split!r} not in {config} (has {sorted(data.splits)})")
    t0 = time.time()
    for i in tqdm(range(start, start + shards), desc=f"shards {split}", unit="shard"):
        make_shard(data, split, i)
    print(f"{split}: shards {start}..{start + shards - 1} in {data.split_dir(split)} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def generate(config: Path = typer.Option(..., help="training config (YAML) with a data section"),
                 split: str = typer.Option("train", help="split name in data.splits"),
                 shards: int = typer.Option(10, help="number of shards to make (existing ones are skipped)"),
                 start: int = typer.Option(0, help="first shard index")):
        """Pre-generate crop shards of one split."""
        main(config, split, shards, start)

    app()
