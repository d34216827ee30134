"""Semantic voxelization with solids filled, on any axis-aligned grid of the map frame.

A voxel takes the label of a solid that contains its centre. Solids thinner than a voxel
(a window pane, a shelf board, a chair leg) are widened to one voxel so that they never fall
between voxel centres. Where solids overlap, the label later in PRIORITY wins, so the
result does not depend on the order of the primitives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import ndimage

from scfusion_ti import labels
from sim_sensor.primitives import Primitive
from sim_sensor.scene import Scene

# Later wins: small things over the furniture they stand on, furniture over the shell.
PRIORITY = (
    labels.FLOOR, labels.CEILING, labels.WALL, labels.WINDOW, labels.FURNITURE, labels.BED,
    labels.SOFA, labels.TABLE, labels.CHAIR, labels.TV, labels.OBJECTS,
)
_RANK = {label: rank for rank, label in enumerate(PRIORITY)}


def voxelize(
    scene: Scene | Sequence[Primitive],
    origin: np.ndarray,
    shape: tuple[int, int, int],
    voxel_size: float,
    world_to_map: np.ndarray | None = None,
) -> np.ndarray:
    """uint8 labels indexed [x, y, z] of the map-frame grid whose voxel [0, 0, 0] has its min
    corner at `origin`; voxel centres at origin + (index + 0.5) * voxel_size, brought to the
    world by the inverse of `world_to_map` (4x4 rigid; identity if None)."""
    primitives = _primitives_of(scene)
    labels_of = [p.label for p in primitives]
    return _painted_grid(primitives, labels_of, np.uint8, 0, origin, shape, voxel_size, world_to_map)


def voxelize_sources(
    scene: Scene | Sequence[Primitive],
    origin: np.ndarray,
    shape: tuple[int, int, int],
    voxel_size: float,
    world_to_map: np.ndarray | None = None,
) -> np.ndarray:
    """int32 [x, y, z] on the grid of `voxelize` (same arguments): for each voxel the index, in the
    scene's primitives, of the solid whose label `voxelize` gives it; -1 where it gives 0. Painted in
    the same order, so np.where(index >= 0, label_of[index], 0) equals `voxelize`'s grid exactly."""
    primitives = _primitives_of(scene)
    return _painted_grid(primitives, range(len(primitives)), np.int32, -1, origin, shape, voxel_size, world_to_map)


@dataclass(frozen=True)
class ObjectVoxels:
    """The furniture of a scene split into object instances on a voxel grid (`voxelize_objects`)."""

    label: np.ndarray  # uint8 [x, y, z]: exactly `voxelize`'s labels
    instance: np.ndarray  # int32 [x, y, z]: the object each voxel belongs to, -1 for the shell and empty space
    classes: np.ndarray  # uint8 (n,): object k's class
    groups: np.ndarray  # int32 (n,): object k's placed piece (Scene.pieces[g].group == g)

    @property
    def count(self) -> int:
        return len(self.classes)


def voxelize_objects(
    scene: Scene,
    origin: np.ndarray,
    shape: tuple[int, int, int],
    voxel_size: float,
    world_to_map: np.ndarray | None = None,
) -> ObjectVoxels:
    """Object instances on the grid of `voxelize` (same arguments). The scene knows pieces, not
    objects: a placed piece (a primitive's `group`) may hold several (a dining table and its chairs,
    a bed and its night stands, a desk and its lamp). An object is a 26-connected set of voxels whose
    label comes from the same piece's solids of one class (the room's shell, group -1, holds none).
    Objects are numbered by (piece, class, scipy.ndimage.label's scan order)."""
    primitives = scene.primitives
    sources = voxelize_sources(primitives, origin, shape, voxel_size, world_to_map)
    label_of = np.array([p.label for p in primitives], dtype=np.uint8)
    group_of = np.array([p.group for p in primitives], dtype=np.int64)
    painted = sources >= 0
    label = np.zeros(sources.shape, dtype=np.uint8)
    label[painted] = label_of[sources[painted]]
    instance = np.full(sources.shape, -1, dtype=np.int32)
    classes: list[int] = []
    groups: list[int] = []
    group = np.full(sources.shape, -1, dtype=np.int64)
    group[painted] = group_of[sources[painted]]
    for piece, cls in sorted({(int(g), int(c)) for g, c in zip(group_of, label_of) if g >= 0}):
        components, count = ndimage.label((group == piece) & (label == cls), structure=np.ones((3, 3, 3), bool))
        if count == 0:
            continue
        inside = components > 0
        instance[inside] = components[inside] - 1 + len(classes)
        classes.extend([cls] * count)
        groups.extend([piece] * count)
    return ObjectVoxels(label, instance, np.array(classes, dtype=np.uint8), np.array(groups, dtype=np.int32))


def _primitives_of(scene: Scene | Sequence[Primitive]) -> tuple[Primitive, ...]:
    return scene.primitives if isinstance(scene, Scene) else tuple(scene)


def _painted_grid(
    primitives: Sequence[Primitive],
    values: Sequence[int],
    dtype: type,
    fill: int,
    origin: np.ndarray,
    shape: tuple[int, int, int],
    voxel_size: float,
    world_to_map: np.ndarray | None,
) -> np.ndarray:
    """A grid of `fill` where each primitive, in PRIORITY order (ties: in the given order), writes
    its value into the voxels whose centres it contains."""
    origin = np.asarray(origin, dtype=np.float64)
    assert origin.shape == (3,), "origin must be float[3]"
    shape = tuple(int(n) for n in shape)  # type: ignore[assignment]
    assert len(shape) == 3 and min(shape) > 0, "shape must be three positive ints"
    assert voxel_size > 0, "voxel_size must be positive"
    world_to_map = np.eye(4) if world_to_map is None else np.asarray(world_to_map, dtype=np.float64)
    assert world_to_map.shape == (4, 4), "world_to_map must be 4x4"
    map_to_world = np.linalg.inv(world_to_map)
    grid = np.full(shape, fill, dtype=dtype)
    values = list(values)
    # sorted() is stable: within a rank the primitives keep their order, as voxelize always had it.
    for index in sorted(range(len(primitives)), key=lambda i: _RANK[primitives[i].label]):
        _paint(grid, primitives[index], values[index], origin, voxel_size, world_to_map, map_to_world)
    return grid


def _paint(
    grid: np.ndarray, primitive: Primitive, value: int, origin: np.ndarray, voxel: float, world_to_map: np.ndarray,
    map_to_world: np.ndarray,
) -> None:
    """Write `value` into the voxels whose centres the primitive contains (only its bounding box is tested)."""
    bounds = primitive.bounds()
    grow = voxel * math.sqrt(0.5)  # covers widening thin parts to a voxel
    corners = np.array([[x, y, z] for x in bounds[:, 0] for y in bounds[:, 1] for z in bounds[:, 2]])
    corners = corners + np.sign(corners - bounds.mean(axis=0)) * grow
    corners_map = corners @ world_to_map[:3, :3].T + world_to_map[:3, 3]
    first = np.ceil((corners_map.min(axis=0) - origin) / voxel - 0.5).astype(int)
    last = np.floor((corners_map.max(axis=0) - origin) / voxel - 0.5).astype(int)
    first = np.maximum(first, 0)
    last = np.minimum(last, np.array(grid.shape) - 1)
    if np.any(last < first):
        return
    axes = [origin[k] + (np.arange(first[k], last[k] + 1) + 0.5) * voxel for k in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    world = centres @ map_to_world[:3, :3].T + map_to_world[:3, 3]
    inside = primitive.contains(world, min_half=0.5 * voxel).reshape(tuple(last - first + 1))
    block = grid[first[0] : last[0] + 1, first[1] : last[1] + 1, first[2] : last[2] + 1]
    block[inside] = value


def room_grid(scene: Scene, voxel_size: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The world-frame grid (origin on multiples of the voxel size, shape) that holds the whole scene."""
    bounds = scene.bounds()
    origin = np.floor(bounds[0] / voxel_size - 1e-9) * voxel_size
    shape = np.ceil((bounds[1] - origin) / voxel_size - 1e-9).astype(int)
    return origin, (int(shape[0]), int(shape[1]), int(shape[2]))


def voxelize_room(scene: Scene, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The whole scene in the world frame: (labels [x, y, z], origin)."""
    origin, shape = room_grid(scene, voxel_size)
    return voxelize(scene, origin, shape, voxel_size), origin
