"""One depth frame as every reader yields it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """A depth image with its camera.

    depth: (H, W) float32 metres along the optical axis, holes as 0.
    intrinsics: (3, 3) float64 OpenCV pinhole matrix.
    pose: (4, 4) float64 camera-to-world (OpenCV camera axes).
    """

    index: int
    timestamp: float
    depth: np.ndarray
    intrinsics: np.ndarray
    pose: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        assert self.depth.ndim == 2 and self.depth.dtype == np.float32, "depth must be (H, W) float32"
        assert self.intrinsics.shape == (3, 3), "intrinsics must be 3x3"
        assert self.pose.shape == (4, 4), "pose must be 4x4"

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])
