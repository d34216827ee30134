"""Frames at another resolution: depth resampled by nearest neighbour (no new depth values appear
between surfaces), intrinsics scaled to match."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from scfusion_ti.sensor.frame import Frame


def nearest_indices(source: int, target: int) -> np.ndarray:
    """For each of `target` pixel centres, the source pixel containing it (pixel-centre convention)."""
    return np.minimum(((np.arange(target) + 0.5) * source / target).astype(np.int64), source - 1)


def scaled_intrinsics(intrinsics: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """K for an image scaled by (scale_x, scale_y), pixel centres at integer coordinates."""
    scaled = np.array(intrinsics, np.float64)
    scaled[0, 0] *= scale_x
    scaled[1, 1] *= scale_y
    scaled[0, 2] = (scaled[0, 2] + 0.5) * scale_x - 0.5
    scaled[1, 2] = (scaled[1, 2] + 0.5) * scale_y - 0.5
    return scaled


def resize_frame(frame: Frame, width: int, height: int) -> Frame:
    if (frame.width, frame.height) == (width, height):
        return frame
    rows = nearest_indices(frame.height, height)
    columns = nearest_indices(frame.width, width)
    depth = np.ascontiguousarray(frame.depth[rows[:, None], columns[None, :]])
    intrinsics = scaled_intrinsics(frame.intrinsics, width / frame.width, height / frame.height)
    return replace(frame, depth=depth, intrinsics=intrinsics)
