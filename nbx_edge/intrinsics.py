"""Pinhole depth-camera intrinsics (camera optical frame: x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole model of a depth image [height, width]; pixel (u, v) = (column, row)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not np.all(np.isfinite([self.fx, self.fy, self.cx, self.cy])):
            raise ValueError(f"intrinsics must be finite, got fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")

    @property
    def matrix(self) -> np.ndarray:
        """3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))


# PrimeSense / Redwood default (what the paper and ../shared/data use).
PRIMESENSE = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
# Intel RealSense D435 depth stream at 640x480 (typical factory calibration).
REALSENSE_D435 = Intrinsics(640, 480, 385.0, 385.0, 320.0, 240.0)
PRESETS = {"primesense": PRIMESENSE, "d435": REALSENSE_D435}
