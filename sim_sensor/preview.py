"""A top view of a labelled room: the highest solid below the ceiling in each column, coloured by
class and shaded by height, with the camera path drawn over it and a legend."""

from __future__ import annotations

import cv2
import numpy as np

from scfusion_ti import labels

LEGEND_WIDTH = 150


def top_view(
    grid: np.ndarray,
    origin: np.ndarray,
    voxel_size: float,
    path_xy: np.ndarray | None = None,
    pixels_per_metre: float = 100.0,
    view_every: int = 0,
    path_yaw: np.ndarray | None = None,
) -> np.ndarray:
    """RGB uint8 image of a world-frame (z up) label grid seen from above, x to the right, y up.

    path_xy: (N, 2) camera positions drawn as a line (start marked); with path_yaw and
    view_every > 0, every view_every-th camera also gets a short viewing-direction tick.
    """
    assert grid.ndim == 3 and grid.dtype == np.uint8, "grid must be uint8 [x, y, z]"
    label, height = _highest_below_ceiling(grid)
    shade = 0.75 + 0.25 * height / max(1, grid.shape[2] - 1)
    rgb = labels.colorize(label).astype(np.float32) * shade[..., None]
    rgb[label == labels.EMPTY] = 40  # outside the room
    image = np.ascontiguousarray(np.transpose(rgb, (1, 0, 2))[::-1]).astype(np.uint8)  # rows: y down the image
    scale = pixels_per_metre * voxel_size
    image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    if path_xy is not None and len(path_xy) > 1:
        _draw_path(image, path_xy, origin, pixels_per_metre, grid.shape[1] * voxel_size, view_every, path_yaw)
    legend = _legend(sorted(set(np.unique(label).tolist()) - {labels.EMPTY}))
    rows = max(image.shape[0], legend.shape[0])
    return np.concatenate([_pad_rows(image, rows, 40), _pad_rows(legend, rows, 255)], axis=1)


def _pad_rows(image: np.ndarray, rows: int, value: int) -> np.ndarray:
    missing = rows - image.shape[0]
    return image if missing <= 0 else np.concatenate([image, np.full((missing, *image.shape[1:]), value, np.uint8)])


def _highest_below_ceiling(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    solid = (grid != labels.EMPTY) & (grid != labels.CEILING)
    any_solid = solid.any(axis=2)
    top = grid.shape[2] - 1 - np.argmax(solid[:, :, ::-1], axis=2)
    label = np.take_along_axis(grid, top[..., None], axis=2)[..., 0]
    return np.where(any_solid, label, labels.EMPTY), np.where(any_solid, top, 0).astype(np.float32)


def _draw_path(
    image: np.ndarray,
    path_xy: np.ndarray,
    origin: np.ndarray,
    pixels_per_metre: float,
    extent_y: float,
    view_every: int,
    path_yaw: np.ndarray | None,
) -> None:
    def to_pixels(xy: np.ndarray) -> np.ndarray:
        u = (xy[:, 0] - origin[0]) * pixels_per_metre
        v = (extent_y - (xy[:, 1] - origin[1])) * pixels_per_metre
        return np.round(np.stack([u, v], axis=1)).astype(np.int32)

    points = to_pixels(np.asarray(path_xy, dtype=np.float64))
    cv2.polylines(image, [points.reshape(-1, 1, 2)], False, (20, 20, 20), 2, cv2.LINE_AA)
    if path_yaw is not None and view_every > 0:
        ends = np.asarray(path_xy) + 0.35 * np.stack([np.cos(path_yaw), np.sin(path_yaw)], axis=1)
        tips = to_pixels(ends)
        for k in range(0, len(points), view_every):
            cv2.line(image, tuple(int(v) for v in points[k]), tuple(int(v) for v in tips[k]), (200, 30, 30), 1, cv2.LINE_AA)
    cv2.circle(image, tuple(int(v) for v in points[0]), 6, (0, 170, 0), -1, cv2.LINE_AA)
    cv2.circle(image, tuple(int(v) for v in points[-1]), 6, (200, 0, 0), -1, cv2.LINE_AA)


def _legend(present: list[int]) -> np.ndarray:
    panel = np.full((22 * len(present) + 10, LEGEND_WIDTH, 3), 255, np.uint8)
    for row, label in enumerate(present):
        y = 10 + 22 * row
        colour = tuple(int(c) for c in labels.COLORS[label])
        cv2.rectangle(panel, (8, y), (24, y + 16), colour, -1)
        cv2.putText(panel, labels.NAMES[label], (32, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return panel
