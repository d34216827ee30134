"""OctoMap (through pyoctomap, the optional `bench` extra) as the log-odds occupancy reference of
`scfusion speed frontend`: an OcTree at our voxel size fed one depth frame at a time as a point
cloud with its sensor origin, so that free space is cast along every ray, as ours carves it.

Two insert modes, as OctoMap itself offers: `discretised` casts one ray per end-point voxel (OctoMap's
discretize=true; the issue quotes about 106 ms per frame), `rays` casts every pixel's ray (about 490 ms).
pyoctomap's own liboctomap is built without OpenMP: OctoMap runs on one thread whatever --threads says.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.frame import Frame

OCTOMAP_HINT = (
    "pyoctomap is not installed (the optional bench extra): .venv/bin/pip install -c constraints.txt -e '.[bench]'"
)
OCTOMAP_RESOLUTION = 0.05  # our voxel and Open3D's
OCTOMAP_DEPTH_MAX = 5.0  # as Open3D's depth_max: pixels farther than this are not inserted
DISCRETISED, RAYS = "discretised", "rays"
OCTOMAP_MODES = {
    DISCRETISED: "one ray per end-point voxel, OctoMap's discretize",
    RAYS: "one ray per valid pixel",
}
# Keys wider than OctoMap's 16 bits, packed three to an int64 for a one-dimensional np.unique.
_KEY_BITS = 21


def import_octomap() -> ModuleType:
    """pyoctomap, or a UserError with the one-line install hint."""
    try:
        import pyoctomap  # optional: the bench extra
    except (ImportError, OSError) as error:
        raise UserError(f"{OCTOMAP_HINT} ({type(error).__name__}: {error})") from None
    return pyoctomap


def check_mode(mode: str) -> str:
    """An insert mode's name, or a one-line UserError naming both."""
    if mode not in OCTOMAP_MODES:
        raise UserError(f"--octomap-mode: expected {' or '.join(OCTOMAP_MODES)} (got '{mode}')")
    return mode


def world_points(frame: Frame, depth_max: float = OCTOMAP_DEPTH_MAX) -> np.ndarray:
    """(N, 3) float64 world points of the frame's valid pixels (0 < depth <= depth_max), back-projected
    through its pinhole intrinsics (pixel centres at integer coordinates) and camera-to-world pose."""
    rows, columns = np.nonzero((frame.depth > 0) & (frame.depth <= depth_max))
    z = frame.depth[rows, columns].astype(np.float64)
    k = frame.intrinsics
    camera = np.stack([(columns - k[0, 2]) * z / k[0, 0], (rows - k[1, 2]) * z / k[1, 1], z], axis=1)
    return camera @ frame.pose[:3, :3].T + frame.pose[:3, 3]


def one_point_per_voxel(points: np.ndarray, resolution: float) -> np.ndarray:
    """The first point of each voxel OctoMap would put it in, in the order given. OctoMap's keys are
    floor(coordinate / resolution) of the coordinate as a float (its point3d), so the keys are taken
    from float32-rounded coordinates: the same voxels as pyoctomap's own per-point set, in numpy."""
    keys = np.floor(points.astype(np.float32).astype(np.float64) * (1.0 / resolution)).astype(np.int64)
    keys += 1 << (_KEY_BITS - 1)
    packed = (keys[:, 0] << (2 * _KEY_BITS)) | (keys[:, 1] << _KEY_BITS) | keys[:, 2]
    _, first = np.unique(packed, return_index=True)
    return points[np.sort(first)]


class OctoMapIntegrator:
    """A pyoctomap OcTree fed one frame at a time (log-odds hits and misses, OctoMap's defaults)."""

    def __init__(self, octomap: ModuleType, mode: str = DISCRETISED, resolution: float = OCTOMAP_RESOLUTION,
                 depth_max: float = OCTOMAP_DEPTH_MAX) -> None:
        self.octomap = octomap
        self.mode = check_mode(mode)
        self.resolution = resolution
        self.depth_max = depth_max
        self.tree = octomap.OcTree(resolution)

    def integrate(self, frame: Frame) -> int:
        """Inserts the frame's points, each with a free ray from the camera; returns the rays cast."""
        points = world_points(frame, self.depth_max)
        discretise = self.mode == DISCRETISED
        if discretise:
            # pyoctomap deduplicates the points again in a per-point Cython loop before OctoMap's own
            # discretisation; doing it in numpy first leaves it few points and the same map.
            points = one_point_per_voxel(points, self.resolution)
        origin = np.ascontiguousarray(frame.pose[:3, 3], np.float64)
        # max_range -1: no cut beyond the depth_max above. lazy_eval off: OctoMap keeps its inner
        # nodes (and pruning) up to date per insert, as a map queried between frames must.
        self.tree.insertPointCloud(np.ascontiguousarray(points), origin, -1.0, False, discretise)
        return int(points.shape[0])

    def warm_up(self, frame: Frame) -> None:
        """One insert into a scratch tree: first allocations, and the code paths paged in."""
        scratch, self.tree = self.tree, self.octomap.OcTree(self.resolution)
        self.integrate(frame)
        self.tree = scratch

    def leaf_nodes(self) -> int:
        """Leaves of the tree (pruned subtrees count as one)."""
        return int(self.tree.getNumLeafNodes())

    def memory_bytes(self) -> int:
        """OctoMap's own estimate of the tree's memory."""
        return int(self.tree.memoryUsage())

    def state_at(self, point: np.ndarray) -> str:
        """'occupied', 'free' or 'unknown' (never observed) at a world point."""
        node = self.tree.search(np.asarray(point, np.float64))
        if node is None:
            return "unknown"
        return "occupied" if self.tree.isNodeOccupied(node) else "free"
