"""One depth frame as every reader yields it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _no_pose() -> np.ndarray:
    pose = np.full((4, 4), np.nan)
    pose.setflags(write=False)
    return pose


# The pose of a frame read without poses (ReaderOptions.poses False): all NaN, so that a map refuses it
# (geometry.pose_problem) should one reach it before the odometry stage gives it a pose.
NO_POSE = _no_pose()


@dataclass(frozen=True)
class ColourImage:
    """A frame's RGB image and the colour camera it was taken with.

    rgb: (Hc, Wc, 3) uint8, red first; its size may differ from the depth image's.
    intrinsics: (3, 3) float64 OpenCV pinhole matrix of the colour camera.
    depth_to_colour: (4, 4) float64 rigid transform from the depth camera's axes to the colour
    camera's (identity where the two are registered).
    """

    rgb: np.ndarray
    intrinsics: np.ndarray
    depth_to_colour: np.ndarray

    def __post_init__(self) -> None:
        assert self.rgb.ndim == 3 and self.rgb.shape[2] == 3 and self.rgb.dtype == np.uint8, "rgb must be (H, W, 3) uint8"
        assert self.intrinsics.shape == (3, 3), "colour intrinsics must be 3x3"
        assert self.depth_to_colour.shape == (4, 4), "depth_to_colour must be 4x4"


@dataclass(frozen=True)
class Frame:
    """A depth image with its camera.

    depth: (H, W) float32 metres along the optical axis, holes as 0.
    intrinsics: (3, 3) float64 OpenCV pinhole matrix.
    pose: (4, 4) float64 camera-to-world (OpenCV camera axes); `NO_POSE` from a reader opened with
    `ReaderOptions(poses=False)`, until the odometry stage (sensor/odometry.py) fills it in.
    colour: the RGB image, where the reader was asked for colour and the recording has it.
    """

    index: int
    timestamp: float
    depth: np.ndarray
    intrinsics: np.ndarray
    pose: np.ndarray
    source: str = ""
    colour: ColourImage | None = None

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
