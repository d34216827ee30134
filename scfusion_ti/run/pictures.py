"""views.png: the map before and after completion, ray-cast from an elevated overview looking down
into the room (ceiling cut away) and from a camera pose of the trajectory.

"Before" shows what depth observed (voxels with depth weight >= 2, sensor_model.observed_weight)
in grey; "after" everything occupied, coloured by class (occupied voxels without a label in grey).
Renders run on the map owner's thread (Taichi); the figure is drawn with matplotlib's Agg backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.geometry import intrinsics_matrix, look_at
from scfusion_ti.labels import COLORS, NAMES
from scfusion_ti.mapping import STATE_OCCUPIED

if TYPE_CHECKING:
    from scfusion_ti.mapping import OccupancyMap

WIDTH, HEIGHT = 480, 360
FOCAL = 0.9 * WIDTH  # about 59 degrees across
BACKGROUND = np.array([245, 245, 245], np.float32)
UNLABELLED = np.array([170, 170, 170], np.float32)
CEILING_CUT = 0.35  # m below the highest observed occupied layer: the ceiling slab goes, walls stay
VIEW_FILE = "views.png"
MAP_UP = np.array([0.0, 1.0, 0.0])


def observed_box(exported: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """Map-frame min and max corners of the occupied voxels depth observed, None if there are none."""
    solid = (exported["state"] == STATE_OCCUPIED) & exported["observed"]
    if not solid.any():
        return None
    index = np.argwhere(solid)
    voxel = float(exported["voxel_size"])
    origin = exported["origin"]
    return origin + index.min(axis=0) * voxel, origin + (index.max(axis=0) + 1) * voxel


def overview_pose(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """From above one corner of the box, looking down at about 50 degrees at its centre, far enough
    back that the whole footprint fits the view."""
    centre = (low + high) / 2
    span = float(max(high[0] - low[0], high[2] - low[2], 1.0))
    offset = np.array([-0.6, 0.0, -0.6]) * span
    eye = centre + offset + np.array([0.0, 1.0 * span + (high[1] - centre[1]), 0.0])
    return look_at(eye, centre - np.array([0.0, 0.25 * (high[1] - low[1]), 0.0]), MAP_UP)


def shading(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Headlight Lambert shading from the normals of the rendered depth, in [0.35, 1]."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    points = np.stack([(u - intrinsics[0, 2]) / intrinsics[0, 0], (v - intrinsics[1, 2]) / intrinsics[1, 1],
                       np.ones_like(u)], axis=-1) * depth[..., None]
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    normal = np.cross(du, dv)
    length = np.linalg.norm(normal, axis=-1)
    rays = points / np.maximum(np.linalg.norm(points, axis=-1, keepdims=True), 1e-9)
    facing = np.abs(np.sum(normal * rays, axis=-1)) / np.maximum(length, 1e-12)
    return np.where(length > 0, 0.35 + 0.65 * facing, 0.8)


def colour_render(depth: np.ndarray, labels: np.ndarray, intrinsics: np.ndarray, by_class: bool) -> np.ndarray:
    """uint8 RGB: shaded class colours (or grey), the background where nothing was hit."""
    base = np.where((labels > 0)[..., None] & by_class, COLORS[np.clip(labels, 0, len(COLORS) - 1)], UNLABELLED)
    image = base.astype(np.float32) * shading(depth, intrinsics)[..., None].astype(np.float32)
    image = np.where((depth > 0)[..., None], image, BACKGROUND)
    return np.clip(image, 0, 255).astype(np.uint8)


def render_pair(
    occupancy_map: OccupancyMap, pose_world: np.ndarray, max_height: float | None, observed_weight: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(before, after, labels after) images from one camera-to-world pose; "before" shows voxels
    with depth weight >= observed_weight (sensor_model.observed_weight)."""
    intrinsics = intrinsics_matrix(FOCAL, FOCAL, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
    observed = int(observed_weight)
    views = []
    for min_weight, by_class in ((observed, False), (1, True)):
        depth, labels = occupancy_map.render(pose_world, intrinsics, WIDTH, HEIGHT, near=0.05, far=30.0,
                                             min_depth_weight=min_weight, max_height=max_height)
        views.append((colour_render(depth, labels, intrinsics, by_class), labels))
    return views[0][0], views[1][0], views[1][1]


def write_views(folder: Path, occupancy_map: OccupancyMap, exported: dict[str, np.ndarray],
                trajectory_pose: np.ndarray | None, mapping_only: bool, observed_weight: float) -> list[str]:
    """views.png (nothing if the map holds no observed surface)."""
    box = observed_box(exported)
    if box is None:
        return []
    low, high = box
    map_to_world = np.linalg.inv(occupancy_map.world_to_map)
    rows = [("overview from above (ceiling cut away)",
             render_pair(occupancy_map, map_to_world @ overview_pose(low, high), high[1] - CEILING_CUT, observed_weight))]
    if trajectory_pose is not None:
        rows.append(("from the trajectory", render_pair(occupancy_map, trajectory_pose, None, observed_weight)))
    _draw(folder / VIEW_FILE, rows, mapping_only)
    return [VIEW_FILE]


def _draw(path: Path, rows: list[tuple[str, tuple[np.ndarray, ...]]], mapping_only: bool) -> None:
    # matplotlib: slow to import, and its Agg backend is chosen only when a picture is drawn.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    titles = ("depth observed (w >= 2)", "mapping only: occupied" if mapping_only else "after completion, by class")
    figure, axes = plt.subplots(len(rows), 2, figsize=(10, 3.9 * len(rows)), squeeze=False)
    present: set[int] = set()
    for row, (name, (before, after, labels)) in zip(axes, rows):
        present |= {int(n) for n in np.unique(labels) if n > 0}
        for axis, image, title in zip(row, (before, after), titles):
            axis.imshow(image)
            axis.set_title(f"{title}: {name}", fontsize=9)
            axis.axis("off")
    if present:
        handles = [Patch(color=COLORS[n] / 255.0, label=NAMES[n]) for n in sorted(present)]
        figure.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8, frameon=False)
    figure.tight_layout(rect=(0, 0.05 if present else 0, 1, 1))
    figure.savefig(path, dpi=100)
    plt.close(figure)
