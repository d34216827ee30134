"""Sub-map boxes of a fused simulated room (`scfusion gen-data`): candidates (the run-time covering
of each fused view and random boxes on the room's footprint, all on the floor), the paper's filter,
and the cut of a kept box into the network's input and the simulator's voxelized target."""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Callable, Sequence

import numpy as np

from scfusion_ti.completion.shards import SubmapBatch, make_batch
from scfusion_ti.config import Config
from scfusion_ti.geometry import transform_points
from scfusion_ti.labels import NUM_CLASSES
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.submap import cover_frustum, extract_submap, resolve_floor_height, submap_bottom_index
from sim_sensor.rooms import Room
from sim_sensor.scene import Scene
from sim_sensor.voxelize import voxelize

MAX_EMPTY_FRACTION = 0.95
MIN_NONEMPTY_LABELS = 2
SIMULATOR_UP = "z"  # the simulator's world: z up, floor surface at height 0
SIMULATOR_FLOOR_HEIGHT = 0.0

StageTimer = Callable[[str], AbstractContextManager]


def floor_bottom(occupancy_map: OccupancyMap, configured_floor_height: float | None,
                 floor_margin: int, observed_weight: float) -> tuple[float, int]:
    """The floor height that run time uses for simulator input (configured_floor_height,
    map.floor_height, if set, else 0) and the map-y voxel index of the sub-maps' bottom layer
    (floor_margin: submap.floor_margin)."""
    floor_height = resolve_floor_height(occupancy_map, configured_floor_height, SIMULATOR_FLOOR_HEIGHT,
                                        camera_height=0.0, observed_weight=observed_weight)
    assert floor_height is not None, "the reader's floor height is given, so it always resolves"
    return floor_height, submap_bottom_index(occupancy_map, floor_height, floor_margin)


def candidate_anchors(
    occupancy_map: OccupancyMap,
    poses: Sequence[np.ndarray],
    intrinsics: np.ndarray,
    width: int,
    height: int,
    room: Room,
    random_boxes: int,
    rng: np.random.Generator,
    config: Config,
) -> np.ndarray:
    """(N, 3) int32 distinct anchors in lexicographic order: the run-time covering of each pose
    (config.submap, its covering rule) and `random_boxes` boxes centred on random points of the
    room's footprint, all bottom-aligned to the floor (config.map.floor_height, else the simulator's)."""
    submap = config.submap
    floor_height, bottom = floor_bottom(occupancy_map, config.map.floor_height, submap.floor_margin,
                                        config.sensor_model.observed_weight)
    covering = [cover_frustum(occupancy_map, pose, intrinsics, width, height, floor_height, submap) for pose in poses]
    inside = random_anchors(occupancy_map, room, bottom, random_boxes, rng, submap.size)
    return np.unique(np.concatenate([*covering, inside]).astype(np.int32).reshape(-1, 3), axis=0)


def random_anchors(occupancy_map: OccupancyMap, room: Room, bottom: int, count: int,
                   rng: np.random.Generator, size: int) -> np.ndarray:
    """(count, 3) int32 anchors of boxes of size^3 voxels (submap.size) centred (in x and z) on
    uniform random points of the room's interior footprint (world x-y), with bottom layer `bottom`."""
    low, high = room.extent_xy
    centres = np.zeros((0, 2))
    while len(centres) < count:  # rejection sampling: an L-shaped room fills most of its bounding box
        draws = rng.uniform(low, high, size=(4 * count, 2))
        centres = np.concatenate([centres, draws[room.contains_xy(draws)]])
    world = np.c_[centres[:count], np.full(count, SIMULATOR_FLOOR_HEIGHT)]
    voxel = occupancy_map.voxel_index(transform_points(occupancy_map.world_to_map, world))
    anchors = np.c_[voxel[:, 0] - size // 2, np.full(count, bottom), voxel[:, 2] - size // 2]
    return anchors.astype(np.int32).reshape(-1, 3)


def submap_origins(occupancy_map: OccupancyMap, anchors: np.ndarray) -> np.ndarray:
    """(N, 3) map-frame min corners of the boxes at `anchors`."""
    return occupancy_map.origin + np.asarray(anchors, np.float64).reshape(-1, 3) * occupancy_map.voxel_size


def passes_filters(target: np.ndarray) -> bool:
    """At most MAX_EMPTY_FRACTION empty voxels and at least MIN_NONEMPTY_LABELS non-empty labels."""
    counts = np.bincount(target.ravel(), minlength=NUM_CLASSES)
    empty_fraction = counts[0] / target.size
    return bool(empty_fraction <= MAX_EMPTY_FRACTION and np.count_nonzero(counts[1:]) >= MIN_NONEMPTY_LABELS)


def sample_boxes(occupancy_map: OccupancyMap, scene: Scene, anchors: np.ndarray, limit: int, rng: np.random.Generator,
            clock: StageTimer, size: int, observed_weight: float,
            ) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray], int]:
    """Up to `limit` boxes of size^3 voxels (submap.size) that pass the filters, chosen at random:
    the candidates in a random order, the first `limit` that pass (a uniform choice among the
    passing ones that needs no voxelization of the rest). Returns kept anchors, inputs, targets and
    how many were examined."""
    kept, inputs, targets = [], [], []
    examined = 0
    for row in rng.permutation(len(anchors)):
        if len(kept) == limit:
            break
        examined += 1
        origin = submap_origins(occupancy_map, anchors[row])[0]
        with clock("voxelize"):
            target = voxelize(scene, origin, (size, size, size), occupancy_map.voxel_size, occupancy_map.world_to_map)
        if not passes_filters(target):
            continue
        with clock("extract"):
            inputs.append(extract_submap(occupancy_map, anchors[row], size, observed_weight).network_input)
        targets.append(target)
        kept.append(anchors[row])
    return np.array(kept, np.int32).reshape(-1, 3), inputs, targets, examined


def as_batch(inputs: list[np.ndarray], targets: list[np.ndarray], seed: int, origins: np.ndarray,
              size: int) -> SubmapBatch:
    if not inputs:
        empty = np.zeros((0, size, size, size), np.float32)
        return make_batch(empty, empty, empty.astype(np.uint8), np.zeros(0, np.int64), np.zeros((0, 3)))
    stacked = np.stack(inputs)
    return make_batch(stacked[:, 0], stacked[:, 1], np.stack(targets), np.full(len(inputs), seed, np.int64), origins)

