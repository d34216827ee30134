"""A realistic map for the back-end benchmark, and numpy versions of the back-end operations on
its dense export (the references the benchmark compares against).

The room: a 4.2 x 3.6 m box room, 2.6 m high, with 0.2 m floor, walls and ceiling and four pieces
of furniture, in a z-up world with the floor at z = 0; depth is rendered exactly by ray-box
intersection and the camera sweeps a circle looking outward and slightly down, like a hand-held
scan. Importing this module imports Taichi (through the map): import it where it is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scfusion_ti.config import Config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.labels import CEILING, FLOOR, FURNITURE, OBJECTS, SOFA, TABLE, WALL
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.mapping.block_data import UNALLOCATED_VALUES

WIDTH, HEIGHT = 640, 480
INTRINSICS = intrinsics_matrix(577.87, 577.87, 319.5, 239.5)
_THICKNESS = 0.2
_INTERIOR = (np.array([-2.013, -1.788, 0.0]), np.array([2.187, 1.812, 2.6]))
_FURNITURE = (
    (np.array([-0.9, 0.4, 0.0]), np.array([0.3, 1.2, 0.75]), TABLE),
    (np.array([1.2, -1.4, 0.0]), np.array([1.85, -0.6, 1.9]), FURNITURE),
    (np.array([-1.6, -1.3, 0.0]), np.array([-1.1, -0.8, 0.45]), OBJECTS),
    (np.array([-1.9, -0.4, 0.0]), np.array([-1.1, 1.5, 0.8]), SOFA),
)


def room_solids() -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(low, high, label) boxes in world metres: the shell first, then the furniture."""
    low, high = _INTERIOR
    outer_low, outer_high = low - _THICKNESS, high + _THICKNESS
    solids = []
    for axis, labels in ((0, (WALL, WALL)), (1, (WALL, WALL)), (2, (FLOOR, CEILING))):
        below_high, above_low = outer_high.copy(), outer_low.copy()
        below_high[axis], above_low[axis] = low[axis], high[axis]
        solids += [(outer_low.copy(), below_high, labels[0]), (above_low, outer_high.copy(), labels[1])]
    return solids + list(_FURNITURE)


def render_depth(pose: np.ndarray) -> np.ndarray:
    """(H, W) float32 z-depth of the nearest solid seen from a camera-to-world pose (OpenCV axes)."""
    fx, fy, cx, cy = INTRINSICS[0, 0], INTRINSICS[1, 1], INTRINSICS[0, 2], INTRINSICS[1, 2]
    u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    directions = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1) @ pose[:3, :3].T
    origin = pose[:3, 3]
    nearest = np.full(u.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for low, high, _ in room_solids():
            t_low, t_high = (low - origin) / directions, (high - origin) / directions
            t_enter = np.nanmax(np.minimum(t_low, t_high), axis=-1)
            t_exit = np.nanmin(np.maximum(t_low, t_high), axis=-1)
            hit = (t_enter <= t_exit) & (t_enter > 0) & (t_enter < nearest)
            nearest = np.where(hit, t_enter, nearest)
    # The ray parameter is the camera z: the camera-frame direction has z = 1.
    return np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32)


def label_at(points: np.ndarray) -> np.ndarray:
    """uint8 label of the solid holding each world point (later solids win), 0 in the air."""
    labels = np.zeros(points.shape[:-1], np.uint8)
    for low, high, label in room_solids():
        labels[np.all((points >= low) & (points <= high), axis=-1)] = label
    return labels


def sweep_poses(frames: int) -> list[np.ndarray]:
    """Camera-to-world poses on a 0.5 m circle at 1.4 m, looking outward and slightly down."""
    poses = []
    for i in range(frames):
        angle = 2 * math.pi * i / frames
        eye = np.array([0.1 + 0.5 * math.cos(angle), 0.5 * math.sin(angle), 1.4])
        forward = np.array([math.cos(angle + 0.6), math.sin(angle + 0.6), -0.35])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, np.cross(forward, right), forward, eye
        poses.append(pose)
    return poses


@dataclass
class RoomScan:
    """The map after the sweep, the benchmark's box in it and a prediction for that box: the room's
    true labels on the box's grid with confidences drawn in [0.4, 1]."""

    occupancy_map: OccupancyMap
    anchor: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray
    last_pose: np.ndarray
    frames: int
    intrinsics: np.ndarray
    width: int
    height: int


def scan_room(config: Config, rng: np.random.Generator, frames: int = 10) -> RoomScan:
    """Integrate the sweep (Taichi must be initialised) and pick, among the boxes covering the last
    view, the one with the most allocated voxels."""
    from scfusion_ti.submap import cover_frustum, measure_staleness

    poses = sweep_poses(frames)
    occupancy_map = OccupancyMap.around_camera(config, poses[0], world_to_map_for_up("z"))
    for pose in poses:
        occupancy_map.integrate(render_depth(pose), INTRINSICS, pose)
    anchors = cover_frustum(occupancy_map, poses[-1], INTRINSICS, WIDTH, HEIGHT, floor_height=0.0)
    anchor = anchors[int(np.argmax(measure_staleness(occupancy_map, anchors).allocated))]
    size = config.submap.size
    grid = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1) + anchor
    centres_world = occupancy_map.voxel_centers(grid.reshape(-1, 3)) @ occupancy_map.world_to_map[:3, :3]
    labels = label_at(centres_world).reshape((size,) * 3)
    confidence = rng.uniform(0.4, 1.0, size=labels.shape).astype(np.float32)
    return RoomScan(occupancy_map, anchor, labels, confidence, poses[-1], frames, INTRINSICS, WIDTH, HEIGHT)


class DenseRegion:
    """Dense numpy copies of every map field over the boxes of some anchors (from the map's export;
    unallocated voxels as UNALLOCATED_VALUES, plus a voxel mask of the allocated blocks), and the
    back-end operations on them in numpy."""

    def __init__(self, occupancy_map: OccupancyMap, anchors: np.ndarray) -> None:
        anchors = np.asarray(anchors, np.int64).reshape(-1, 3)
        self.size = occupancy_map.config.submap.size
        self.low = anchors.min(axis=0)
        shape = tuple(anchors.max(axis=0) + self.size - self.low)
        exported = occupancy_map.export()
        crop_low = np.round((exported["origin"] - occupancy_map.origin) / occupancy_map.voxel_size).astype(np.int64)
        target, source = _overlap(self.low, shape, crop_low, exported["state"].shape)
        self.fields: dict[str, np.ndarray] = {}
        for name, fill in UNALLOCATED_VALUES.items():
            array = np.full(shape, fill, exported[name].dtype)
            array[target] = exported[name][source]
            self.fields[name] = array
        self.allocated = np.zeros(shape, bool)
        block = occupancy_map.block_size
        for b in occupancy_map.active_blocks().astype(np.int64) * block - self.low:
            slices = tuple(slice(max(int(a), 0), max(int(a) + block, 0)) for a in b)
            self.allocated[slices] = True

    def box(self, anchor: np.ndarray) -> tuple[tuple[slice, ...], dict[str, np.ndarray]]:
        """(slices of the box, field views of it)."""
        slices = tuple(slice(int(a - l), int(a - l) + self.size) for a, l in zip(anchor, self.low))
        return slices, {name: array[slices] for name, array in self.fields.items()}

    def extraction(self, anchor: np.ndarray, observed_weight: float) -> np.ndarray:
        _, box = self.box(anchor)
        observed = box["depth_weight"] >= observed_weight
        out = np.empty((2,) + observed.shape, np.float32)
        out[0] = np.where(observed, np.clip(np.tanh(box["log_odds"] * (math.log(2) / 2)), -1, 1), 0)
        out[1] = ~observed
        return out

    def fuse_gated(self, anchor: np.ndarray, labels: np.ndarray, confidence: np.ndarray, frame: int,
                   config: Config) -> int:
        """The state-gated rules in place on the allocated voxels (blocks already allocated)."""
        slices, box = self.box(anchor)
        allocated = self.allocated[slices]
        box["completion_stamp"][allocated] = frame
        w, log_odds, label, weight = box["depth_weight"], box["log_odds"], box["label"], box["label_weight"]
        fuse = allocated & (labels != 0) & ~((w > 0) & (log_odds <= 0))
        unknown = fuse & (w == 0)
        same = fuse & (label == labels)
        switch = fuse & ~same & (weight < confidence)
        keep = fuse & ~same & ~switch
        p = config.fusion.completion_probability
        log_odds[unknown] += np.float32(math.log2(p / (1 - p)))
        w[unknown] = config.fusion.completion_weight
        weight[same] += confidence[same]
        weight[keep] -= confidence[keep]
        weight[switch] = confidence[switch] - weight[switch]
        label[switch] = labels[switch]
        np.minimum(weight, np.float32(config.fusion.label_weight_max), out=weight, where=fuse)
        return int(fuse.sum())

    def fuse_naive(self, anchor: np.ndarray, labels: np.ndarray, frame: int) -> int:
        slices, box = self.box(anchor)
        allocated = self.allocated[slices]
        box["naive_label"][allocated] = labels[allocated]
        box["completion_stamp"][allocated] = frame
        return int((allocated & (labels != 0)).sum())

    def crf_snapshot(self, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        slices, box = self.box(anchor)
        nodes = self.allocated[slices] & (box["depth_weight"] > 0) & (box["log_odds"] > 0)  # labelled or not
        return box["label"].copy(), box["label_weight"].copy(), nodes

    def upward_surfaces(self, observed_weight: float) -> np.ndarray:
        """Per map-y layer of the region: observed occupied voxels with observed free space above."""
        w, log_odds = self.fields["depth_weight"], self.fields["log_odds"]
        surface = (w[:, :-1] >= observed_weight) & (log_odds[:, :-1] > 0) & (w[:, 1:] > 0) & (log_odds[:, 1:] <= 0)
        return surface.sum(axis=(0, 2))

    def staleness(self, anchors: np.ndarray, frame_count: int, tau_t: int) -> np.ndarray:
        """(N, 2) allocated and stale voxel counts per box."""
        counts = []
        for anchor in anchors:
            slices, box = self.box(anchor)
            allocated = self.allocated[slices]
            stamp = box["completion_stamp"]
            stale = allocated & ((stamp == -1) | (frame_count - stamp > tau_t))
            counts.append((int(allocated.sum()), int(stale.sum())))
        return np.array(counts, np.int64).reshape(-1, 2)


def _overlap(low: np.ndarray, shape, other_low: np.ndarray, other_shape) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Slices into a region (low, shape) and into another (other_low, other_shape) of their overlap."""
    here, there = [], []
    for a, n, b, m in zip(low, shape, other_low, other_shape):
        start, stop = max(a, b), min(a + n, b + m)
        stop = max(stop, start)
        here.append(slice(int(start - a), int(stop - a)))
        there.append(slice(int(start - b), int(stop - b)))
    return tuple(here), tuple(there)
