"""Shared fixtures: locations of ../shared material (tests that need it skip without it)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("NBX_SHARED_DIR", REPO_ROOT.parent / "shared"))
GOLDEN_DIR = SHARED_DIR / "golden"
REDWOOD_DIR = SHARED_DIR / "data" / "redwood_apartment_13k"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found (../shared is absent in a fresh clone)")
    return path


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    return _need(GOLDEN_DIR / "vectors.npz").parent


@pytest.fixture(scope="session")
def golden(golden_dir) -> dict:
    with np.load(golden_dir / "vectors.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="session")
def redwood_dir() -> Path:
    return _need(REDWOOD_DIR)


@pytest.fixture(scope="session")
def random_models_dir(tmp_path_factory) -> Path:
    """A model folder (fp32 + int8, manifest) exported from a seeded random backbone + fusion,
    calibrated on a few synthetic crops; needs no ../shared. Stands in for trained models in tests."""
    from tools.export import calib, nets_torch
    from tools.export.to_onnx import export_models

    out = tmp_path_factory.mktemp("random_models")
    frames = [calib.crops_of_frame(p, max_crops=4) for _, p in calib.synthetic_frames(4, seed=0, n_points=8000)]
    export_models(nets_torch.random_backbone(0), nets_torch.random_fusion(0), out,
                  frames=("synthetic box room, 4 views", [f for f in frames if f is not None]),
                  calib_frames=3, eval_frames=1, progress=False)
    return out


@pytest.fixture(scope="session")
def golden_models_dir(golden_dir, tmp_path_factory) -> Path:
    """fp32 export of the golden checkpoints (skips without ../shared)."""
    from tools.export.to_onnx import export_models

    out = tmp_path_factory.mktemp("golden_models")
    export_models(golden_dir / "backbone_random.pt", golden_dir / "fusion_random.pt", out, int8=False,
                  frames=_golden_frames(), progress=False)
    return out


def _golden_frames():
    """Two synthetic frames for the fp32 export's torch-vs-ORT check (no calibration needed)."""
    from tools.export import calib

    frames = [calib.crops_of_frame(p, max_crops=2) for _, p in calib.synthetic_frames(2, seed=1, n_points=4000)]
    return "synthetic box room, 2 views", [f for f in frames if f is not None]
