"""Crop shards (from make_data.py) in memory, served as batches in the nets' batched layout (torch).

Batch layout (all in the network frame, world coordinates):
``points [N,3]``, ``crop_index [N]`` (which crop each point feeds), ``crop_lo/crop_hi [B,3]`` input
volumes, ``queries [B,M,3]``, ``occ [B,M]`` float 0/1. Fusion batches additionally carry the scans:
``scan_index [N]`` (crop * 8 + scan) for the per-scan latents.

Train-time augmentation: a random element of the dihedral group of the square about the crop's
vertical centre axis (yaw by k * 90 degrees, optional mirror). It maps the crop's input and query
volumes and the 2 cm positional-encoding lattice onto themselves, so labels stay exact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tools.train.crops import CropConfig, crop_bounds

MAX_SCANS = 8


class CropSet:
    """All crops of a folder of shards; `refresh()` picks up shards written since."""

    def __init__(self, folder: str | Path, cfg: CropConfig, max_crops: int | None = None):
        self.folder = Path(folder)
        self.cfg = cfg
        self.max_crops = max_crops
        self.shards: dict[str, dict] = {}
        self.index = np.zeros((0, 2), np.int64)   # rows (shard number, crop in shard)
        self._names: list[str] = []
        self.refresh()

    def refresh(self) -> int:
        """Load shards not loaded yet (oldest dropped beyond max_crops); returns the number of crops."""
        paths = sorted(self.folder.glob("shard_*.npz")) if self.folder.is_dir() else []
        for p in paths:
            if p.name in self.shards:
                continue
            with np.load(p) as z:
                arrays = {k: z[k] for k in z.files}
            if len(arrays.get("voxel", ())) == 0:
                continue
            dilate = float(arrays.get("label_dilate_m", 0.0))
            if abs(dilate - self.cfg.label_dilate_m) > 1e-6:
                raise ValueError(f"{p}: labels made with label_dilate_m={dilate:g}, the config asks for "
                                 f"{self.cfg.label_dilate_m:g}: use a data root made with this config")
            self.shards[p.name] = arrays
        names = sorted(self.shards)
        if self.max_crops is not None:
            total, keep = 0, []
            for n in reversed(names):
                total += len(self.shards[n]["voxel"])
                keep.append(n)
                if total >= self.max_crops:
                    break
            for n in set(names) - set(keep):
                del self.shards[n]
            names = sorted(keep)
        self._names = names
        rows = [np.stack([np.full(len(self.shards[n]["voxel"]), i), np.arange(len(self.shards[n]["voxel"]))], 1)
                for i, n in enumerate(names)]
        self.index = np.concatenate(rows) if rows else np.zeros((0, 2), np.int64)
        return len(self.index)

    def __len__(self) -> int:
        return len(self.index)

    @property
    def n_shards(self) -> int:
        return len(self._names)

    def crop(self, i: int) -> dict:
        """Crop i as numpy arrays: points [P,3], voxel [3], queries [M,3], occ [M], scan [P] if any."""
        s, c = self.index[i]
        sh = self.shards[self._names[s]]
        a, b = sh["offsets"][c], sh["offsets"][c + 1]
        out = {"points": sh["points"][a:b], "voxel": sh["voxel"][c], "queries": sh["queries"][c], "occ": sh["occ"][c]}
        if "scan" in sh:
            out["scan"] = sh["scan"][a:b]
        return out

    def batch(self, ids, rng: np.random.Generator | None = None, device: str | torch.device = "cpu") -> dict:
        """Batch of crops `ids`; augmented with a random dihedral transform per crop when rng is given."""
        pts, cidx, sidx, voxels, queries, occ = [], [], [], [], [], []
        for b, i in enumerate(ids):
            cr = self.crop(int(i))
            p, q = cr["points"], cr["queries"]
            if rng is not None:
                p, q = _dihedral(p, q, cr["voxel"], self.cfg.voxel_size_m, int(rng.integers(8)))
            pts.append(p)
            cidx.append(np.full(len(p), b, np.int64))
            if "scan" in cr:
                sidx.append(b * MAX_SCANS + cr["scan"].astype(np.int64))
            voxels.append(cr["voxel"])
            queries.append(q)
            occ.append(cr["occ"])
        lo, hi = crop_bounds(np.stack(voxels), self.cfg)
        cidx = np.concatenate(cidx)
        # float32 rounding of an augmented point must not leave [lo, hi) (the encoder's cell range)
        points = np.clip(np.concatenate(pts).astype(np.float32), lo[cidx], np.nextafter(hi, lo)[cidx])
        out = {
            "points": torch.from_numpy(points),
            "crop_index": torch.from_numpy(cidx),
            "crop_lo": torch.from_numpy(lo),
            "crop_hi": torch.from_numpy(hi),
            "queries": torch.from_numpy(np.stack(queries).astype(np.float32)),
            "occ": torch.from_numpy(np.stack(occ).astype(np.float32)),
        }
        if sidx:
            out["scan_index"] = torch.from_numpy(np.concatenate(sidx))
        return {k: v.to(device) for k, v in out.items()}


def _dihedral(points: np.ndarray, queries: np.ndarray, voxel, voxel_size_m: float, k: int):
    """Apply element k (0..7) of the square's dihedral group about the crop's vertical centre axis."""
    if k == 0:
        return points, queries
    c = (np.asarray(voxel, dtype=np.float64) + 0.5) * voxel_size_m

    def f(x):
        d = x.astype(np.float64) - c
        for _ in range(k % 4):   # yaw 90 degrees about y: (x, z) -> (z, -x)
            d = np.stack([d[:, 2], d[:, 1], -d[:, 0]], axis=1)
        if k >= 4:
            d[:, 0] = -d[:, 0]
        return (d + c).astype(np.float32)

    return f(points), f(queries)
