"""Where a person can walk: a top-down raster of the room's obstacles and the clearance to them.

Placement uses it to keep the room walkable; the trajectory planner follows its contours.
Obstacles are grown by half a cell diagonal when rasterised, so the clearance computed from
the raster never overstates the true distance to a solid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim_sensor.primitives import Box, Cylinder, Oval, Primitive
from sim_sensor.rooms import Room

# Everything between these heights is in a walking person's way (the floor and ceiling are not).
OBSTACLE_BAND = (0.01, 2.1)


@dataclass(frozen=True)
class FloorRaster:
    """Square cells over the room's footprint; cell (i, j) has its centre at origin + (i + 0.5, j + 0.5) * cell."""

    origin: tuple[float, float]
    cell: float
    shape: tuple[int, int]

    def centres(self) -> np.ndarray:
        """(nx, ny, 2) xy of the cell centres."""
        xs = self.origin[0] + (np.arange(self.shape[0]) + 0.5) * self.cell
        ys = self.origin[1] + (np.arange(self.shape[1]) + 0.5) * self.cell
        return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)

    def index_range(self, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice]:
        """Cells whose centres may fall in the xy rectangle [lo, hi]."""
        first = np.floor((np.asarray(lo) - self.origin) / self.cell - 0.5).astype(int)
        last = np.ceil((np.asarray(hi) - self.origin) / self.cell - 0.5).astype(int) + 1
        first = np.clip(first, 0, self.shape)
        last = np.clip(last, 0, self.shape)
        return slice(first[0], last[0]), slice(first[1], last[1])

    def to_cells(self, xy: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates (row = x, column = y) of points; cell centres at integers."""
        return (np.asarray(xy) - self.origin) / self.cell - 0.5


def floor_raster(room: Room, cell: float, margin: float = 0.5) -> FloorRaster:
    extent = room.extent_xy
    origin = extent[0] - margin
    shape = np.ceil((extent[1] - extent[0] + 2 * margin) / cell).astype(int)
    return FloorRaster(origin=(float(origin[0]), float(origin[1])), cell=cell, shape=(int(shape[0]), int(shape[1])))


def outside_mask(raster: FloorRaster, room: Room) -> np.ndarray:
    """Cells whose centres are outside the room's interior footprint."""
    centres = raster.centres().reshape(-1, 2)
    return ~room.contains_xy(centres).reshape(raster.shape)


def in_band(primitive: Primitive, band: tuple[float, float] = OBSTACLE_BAND) -> bool:
    z0, z1 = primitive.z_range
    return z1 > band[0] and z0 < band[1]


def add_footprints(mask: np.ndarray, raster: FloorRaster, primitives: list[Primitive] | tuple[Primitive, ...]) -> None:
    """Mark, in place, every cell that a primitive's footprint (grown by half a cell diagonal) touches."""
    grow = raster.cell * math.sqrt(0.5)
    centres = raster.centres()
    for primitive in primitives:
        bounds = primitive.bounds()
        rows, cols = raster.index_range(bounds[0, :2] - grow, bounds[1, :2] + grow)
        block = centres[rows, cols].reshape(-1, 2)
        if block.size == 0:
            continue
        mask[rows, cols] |= _covers(primitive, block, grow).reshape(mask[rows, cols].shape)


def _covers(primitive: Primitive, xy: np.ndarray, grow: float) -> np.ndarray:
    if isinstance(primitive, Cylinder):
        return np.hypot(xy[:, 0] - primitive.center_xy[0], xy[:, 1] - primitive.center_xy[1]) <= primitive.radius + grow
    if isinstance(primitive, Oval):  # an ellipse grown by a distance is no ellipse: use the exact distance
        return primitive.distance_xy(xy) <= grow
    assert isinstance(primitive, Box)
    local = (xy - np.asarray(primitive.center[:2])) @ primitive.rotation()[:2, :2]
    return np.all(np.abs(local) <= np.asarray(primitive.half_size[:2]) + grow, axis=1)


def clearance(blocked: np.ndarray, raster: FloorRaster) -> np.ndarray:
    """A lower bound of the distance (m) from each cell centre to the nearest obstacle (0 where blocked)."""
    distance = ndimage.distance_transform_edt(~blocked) * raster.cell - raster.cell * math.sqrt(0.5)
    return np.maximum(distance, 0.0)


def obstacle_mask(room: Room, raster: FloorRaster, primitives: list[Primitive] | tuple[Primitive, ...]) -> np.ndarray:
    """Cells a walking person cannot stand in: outside the room, or under a solid in the obstacle band."""
    blocked = outside_mask(raster, room)
    add_footprints(blocked, raster, [p for p in primitives if in_band(p)])
    return blocked


def sample(field: np.ndarray, raster: FloorRaster, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a raster field at points (N, 2)."""
    cells = raster.to_cells(xy)
    return ndimage.map_coordinates(field, [cells[:, 0], cells[:, 1]], order=1, mode="nearest")
