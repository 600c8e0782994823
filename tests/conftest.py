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
