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

    @classmethod
    def of(cls, value, image_shape) -> "Intrinsics":
        """An Intrinsics as given, from a mapping with width, height, fx, fy, cx, cy, or from a 3x3
        pinhole K (no skew) for an image of image_shape (height, width); TypeError naming
        `intrinsics` for anything else, ValueError for a bad value."""
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            missing = sorted({"width", "height", "fx", "fy", "cx", "cy"} - set(value))
            if missing:
                raise TypeError(f"intrinsics mapping lacks {missing}")
            return cls.from_dict(value)
        K = np.asarray(value, dtype=np.float64) if isinstance(value, (list, tuple, np.ndarray)) else None
        if K is None or K.shape != (3, 3):
            raise TypeError("intrinsics must be an Intrinsics, a mapping with width, height, fx, fy, cx, cy or a "
                            f"3x3 camera matrix K, got {type(value).__name__}"
                            + (f" of shape {K.shape}" if K is not None else ""))
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"intrinsics K must be a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
        return cls(int(image_shape[1]), int(image_shape[0]), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                   float(K[1, 2]))


# PrimeSense / Redwood default (what the paper and ../shared/data use).
PRIMESENSE = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
# Intel RealSense D435 depth stream at 640x480 (typical factory calibration).
REALSENSE_D435 = Intrinsics(640, 480, 385.0, 385.0, 320.0, 240.0)
PRESETS = {"primesense": PRIMESENSE, "d435": REALSENSE_D435}
