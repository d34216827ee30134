"""Which sub-map boxes cover the camera's view (DESIGN.md section 5, paper section 3.2.1).

A box is `submap.size`^3 voxels identified by its anchor, the min-corner voxel index in the
map's voxel grid (int32[3]; it may lie partly outside the extent). Every box of a covering has its
bottom at the floor, so boxes span the slab floor .. floor + size voxels, and a box meets the
region to cover (the view frustum intersected with that slab) iff its x-z square meets the region's
x-z footprint, a convex polygon: the test below is exact.

The frustum is the image rectangle [-0.5, W - 0.5] x [-0.5, H - 0.5] (every pixel's full footprint,
so every voxel the mapping can update from this view is inside) between camera depths
submap.frustum_near and submap.frustum_far.

Rules (submap.covering):
- `frustum` (paper): the first box takes the minimum x and z of the region (the voxels holding
  them), adjacent boxes follow with stride `size` (no overlap) until the region is covered.
- `grid` (ours): boxes snap to a global grid of `size`-voxel cells in x and z anchored at voxel
  index 0, so repeated visits hit the same boxes.
- `lattice` (ours): boxes snap to a global grid of `size - lattice_overlap` voxels, so repeated
  visits hit the same boxes and neighbouring boxes overlap by `lattice_overlap` voxels (the
  network's borders, where it sees least context, are covered by the neighbour's interior too).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.geometry import compose, intrinsics_problem, inverse3, pose_problem, transform_points
from scfusion_ti.kernels import submap as kernels

if TYPE_CHECKING:
    from scfusion_ti.config import SubmapConfig
    from scfusion_ti.mapping import OccupancyMap

COVERING_RULES = ("frustum", "grid", "lattice")

# The floor estimate: a layer is well supported if it holds at least this many upward-facing
# surface voxels (0.5 m^2 at 5 cm) and this fraction of the best-supported layer below the camera.
FLOOR_MIN_VOXELS = 200
FLOOR_MIN_FRACTION = 0.25

# The frustum's 12 edges as pairs of corner indices (corners: near 0-3, far 4-7, same order).
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def floor_voxel_index(occupancy_map: OccupancyMap, floor_height: float) -> int:
    """The map-y voxel index of the lowest voxel layer above the floor (the origin is voxel aligned)."""
    return int(round((float(floor_height) - occupancy_map.origin[1]) / occupancy_map.voxel_size))


def submap_bottom_index(occupancy_map: OccupancyMap, floor_height: float, floor_margin: int) -> int:
    """The map-y voxel index of every sub-map's bottom layer: floor_margin (submap.floor_margin) layers
    below the floor surface (ours), so that sub-maps hold the floor's own voxels and the network learns it."""
    return floor_voxel_index(occupancy_map, floor_height) - int(floor_margin)


def frustum_corners(
    occupancy_map: OccupancyMap, pose: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
    near: float, far: float,
) -> np.ndarray:
    """(8, 3) map-frame corners of the view frustum between camera depths near and far
    (submap.frustum_near, submap.frustum_far): near plane 0-3, far plane 4-7."""
    camera_to_map = compose(occupancy_map.world_to_map, pose)
    pixels = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    rays = np.einsum("ij,kj->ki", inverse3(intrinsics), np.c_[pixels, np.ones(4)])  # camera frame, z = 1
    return transform_points(camera_to_map, np.concatenate([rays * near, rays * far]))


def region_footprint(corners: np.ndarray, y_low: float, y_high: float) -> np.ndarray:
    """(K, 2) x-z points whose convex hull is the footprint of the frustum within y_low <= y <= y_high
    (empty if they do not meet). The vertices of a convex polytope cut by a slab are its own vertices
    inside the slab and the crossings of its edges with the slab's two planes."""
    inside = corners[(corners[:, 1] >= y_low) & (corners[:, 1] <= y_high)]
    crossings = []
    for a, b in _EDGES:
        start, end = corners[a], corners[b]
        rise = end[1] - start[1]
        if rise == 0.0:
            continue
        for plane in (y_low, y_high):
            t = (plane - start[1]) / rise
            if 0.0 <= t <= 1.0:
                crossings.append(start + t * (end - start))
    points = np.concatenate([inside, np.reshape(crossings, (-1, 3))])
    return points[:, [0, 2]]


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise hull vertices of (K, 2) points (Andrew's monotone chain); may be degenerate."""
    unique = np.unique(points, axis=0)
    if len(unique) <= 2:
        return unique

    def half(ordered: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for point in ordered:
            while len(chain) >= 2 and _cross(chain[-2], chain[-1], point) <= 0:
                chain.pop()
            chain.append(point)
        return chain

    lower, upper = half(unique), half(unique[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def square_meets_polygon(low: np.ndarray, high: np.ndarray, hull: np.ndarray) -> bool:
    """Whether the axis-aligned square [low, high] meets the convex polygon `hull` (separating axes:
    the square's two axes and the polygon's edge normals; a two-point hull, a segment, gets both of
    its normals from the two directed edges)."""
    if np.any(hull.max(axis=0) < low) or np.any(hull.min(axis=0) > high):
        return False
    if len(hull) == 1:
        return True  # a point: the bounding-box test is exact
    square = np.array([[low[0], low[1]], [high[0], low[1]], [high[0], high[1]], [low[0], high[1]]])
    for start, end in zip(hull, np.roll(hull, -1, axis=0)):
        normal = np.array([end[1] - start[1], start[0] - end[0]])  # outward for a counter-clockwise hull
        if np.min(((square - start) * normal).sum(axis=1)) > 0.0:  # elementwise: no BLAS (geometry.compose)
            return False
    return True


def cover_frustum(
    occupancy_map: OccupancyMap,
    pose: np.ndarray,
    intrinsics: np.ndarray,
    width: int,
    height: int,
    floor_height: float,
    settings: SubmapConfig,
    rule: str | None = None,
) -> np.ndarray:
    """(N, 3) int32 anchors of the boxes that cover the view frustum between the sub-maps' bottom
    (`submap_bottom_index`, just below the floor) and size voxels above it, in lexicographic order;
    pose is camera-to-world. settings: the submap section (size, frustum_near, frustum_far,
    floor_margin, covering); rule: `frustum` or `grid` (default settings.covering). Only boxes that
    meet the region are returned."""
    rule = settings.covering if rule is None else rule
    assert rule in COVERING_RULES, f"covering rule must be one of {COVERING_RULES} (got {rule!r})"
    assert pose_problem(pose) is None and intrinsics_problem(intrinsics) is None, "pose/intrinsics unusable"
    assert width > 0 and height > 0, "image size must be positive"
    size = int(settings.size)
    voxel = occupancy_map.voxel_size
    origin_xz = occupancy_map.origin[[0, 2]]
    bottom = submap_bottom_index(occupancy_map, floor_height, settings.floor_margin)
    y_low = occupancy_map.origin[1] + bottom * voxel
    corners = frustum_corners(occupancy_map, pose, intrinsics, width, height, settings.frustum_near,
                              settings.frustum_far)
    footprint = region_footprint(corners, y_low, y_low + size * voxel)
    if len(footprint) == 0:
        return np.zeros((0, 3), np.int32)
    hull = convex_hull_2d(footprint)
    first = np.floor((hull.min(axis=0) - origin_xz) / voxel).astype(np.int64)  # voxel of the min x, z
    last = np.floor((hull.max(axis=0) - origin_xz) / voxel).astype(np.int64)
    stride = lattice_stride(settings, rule)
    if rule != "frustum":
        # Every lattice box whose square meets [first, last]: from the lattice point at or below first - size + 1.
        first = -((size - 1 - first) // stride) * stride
    anchors = []
    for tile_x in range(first[0], last[0] + 1, stride):
        for tile_z in range(first[1], last[1] + 1, stride):
            low = origin_xz + np.array([tile_x, tile_z]) * voxel
            if square_meets_polygon(low, low + size * voxel, hull):
                anchors.append((tile_x, bottom, tile_z))
    return np.array(anchors, np.int32).reshape(-1, 3)


def lattice_stride(settings: SubmapConfig, rule: str) -> int:
    """The step between neighbouring boxes of a covering rule, in voxels."""
    return int(settings.size) - (int(settings.lattice_overlap) if rule == "lattice" else 0)


# --- floor height --------------------------------------------------------------------------------


def upward_surface_histogram(occupancy_map: OccupancyMap, observed_weight: float) -> np.ndarray:
    """int64 (map y voxels,) count per layer of observed occupied voxels (depth weight at least
    observed_weight, sensor_model.observed_weight) with observed free space right above them (the
    tops of floors, tables, ...)."""
    counts = np.zeros(occupancy_map.shape[1], np.int32)
    kernels.count_upward_surfaces(occupancy_map, float(observed_weight), counts)
    return counts.astype(np.int64)


def estimate_floor_height(occupancy_map: OccupancyMap, camera_height: float, observed_weight: float) -> float | None:
    """Map-frame floor height estimated from the map (DESIGN.md section 2): the top face of the
    lowest well-supported layer of upward-facing surface voxels below the camera (map y), or None if
    no layer is well supported yet. A layer counts only voxels with observed free space right above:
    the sensor model puts occupied evidence about 0.2 m below a floor's surface, so the lowest
    occupied layer lies under the floor, while free-above-occupied is the surface itself (to half a
    voxel). Cost: one pass over every allocated voxel."""
    counts = upward_surface_histogram(occupancy_map, observed_weight)
    voxel = occupancy_map.voxel_size
    # Layer j's top face, origin + (j + 1) voxel, must lie below the camera.
    below = int(np.floor((float(camera_height) - occupancy_map.origin[1]) / voxel))
    counts = counts[: max(0, min(below, len(counts)))]
    if len(counts) == 0 or counts.max() < FLOOR_MIN_VOXELS:
        return None
    supported = np.flatnonzero(counts >= max(FLOOR_MIN_VOXELS, FLOOR_MIN_FRACTION * counts.max()))
    return float(occupancy_map.origin[1] + (supported[0] + 1) * voxel)


def resolve_floor_height(
    occupancy_map: OccupancyMap, configured_floor_height: float | None, reader_floor_height: float | None,
    camera_height: float, observed_weight: float,
) -> float | None:
    """The floor for sub-map bottoms: configured_floor_height (map.floor_height) if set, else the
    reader's (0 for ScanNet and the simulator), else `estimate_floor_height` (None until the map
    shows a floor)."""
    if configured_floor_height is not None:
        return float(configured_floor_height)
    if reader_floor_height is not None:
        return float(reader_floor_height)
    return estimate_floor_height(occupancy_map, camera_height, observed_weight)
