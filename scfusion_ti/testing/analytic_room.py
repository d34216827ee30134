"""An analytic box room: axis-aligned solid boxes in a z-up world (floor top at z = 0), each with a
label, depth rendered exactly by ray-box intersection in numpy, and exact geometric queries.

Independent of the map code: ground truth for what the map should contain (the mapping tests) and
the room the back-end benchmark scans (scfusion_ti.bench.room_scan).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scfusion_ti.geometry import look_at
from scfusion_ti.labels import CEILING, FLOOR, FURNITURE, OBJECTS, SOFA, TABLE, WALL

WALL_THICKNESS = 0.2
WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Box:
    low: np.ndarray  # (3,) world min corner
    high: np.ndarray  # (3,) world max corner
    label: int = 0  # what the box is made of (scfusion_ti.labels); 0: unlabelled

    def contains(self, points: np.ndarray) -> np.ndarray:
        return np.all((points >= self.low) & (points <= self.high), axis=-1)

    def distance_outside(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from points to the box (0 inside)."""
        gap = np.maximum(np.maximum(self.low - points, points - self.high), 0.0)
        return np.linalg.norm(gap, axis=-1)

    def depth_inside(self, points: np.ndarray) -> np.ndarray:
        """Distance from points inside the box to its boundary (0 outside)."""
        margin = np.minimum(points - self.low, self.high - points).min(axis=-1)
        return np.maximum(margin, 0.0)


@dataclass(frozen=True)
class Room:
    """interior: the air box; solids: 0.2 m thick floor, ceiling and walls around it, plus objects
    standing in it (objects do not touch the walls)."""

    interior: Box
    objects: tuple[Box, ...]

    @property
    def shell(self) -> tuple[Box, ...]:
        """Six slabs, per axis the one below the interior then the one above: walls across x and y,
        floor and ceiling across z."""
        low, high, t = self.interior.low, self.interior.high, WALL_THICKNESS
        outer_low, outer_high = low - t, high + t
        slabs = []
        for axis, (below_label, above_label) in enumerate(((WALL, WALL), (WALL, WALL), (FLOOR, CEILING))):
            below_high = outer_high.copy()
            below_high[axis] = low[axis]
            above_low = outer_low.copy()
            above_low[axis] = high[axis]
            slabs += [Box(outer_low.copy(), below_high, below_label), Box(above_low, outer_high.copy(), above_label)]
        return tuple(slabs)

    @property
    def solids(self) -> tuple[Box, ...]:
        return self.shell + self.objects

    def is_solid(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, np.float64)
        inside = np.zeros(points.shape[:-1], bool)
        for box in self.solids:
            inside |= box.contains(points)
        return inside

    def label_at(self, points: np.ndarray) -> np.ndarray:
        """uint8 label of the solid holding each point (where solids meet, the later one in `solids`
        wins), 0 in the air."""
        points = np.asarray(points, np.float64)
        labels = np.zeros(points.shape[:-1], np.uint8)
        for box in self.solids:
            labels[box.contains(points)] = box.label
        return labels

    def distance_to_solid(self, points: np.ndarray) -> np.ndarray:
        """Exact distance from points to the nearest solid (0 inside one)."""
        points = np.asarray(points, np.float64)
        return np.min([box.distance_outside(points) for box in self.solids], axis=0)

    def distance_to_air(self, points: np.ndarray) -> np.ndarray:
        """Distance from solid points to the room's air (0 in the air). Exact in the shell and in
        objects away from contacts; at contacts (an object's base on the floor) it is a lower bound."""
        points = np.asarray(points, np.float64)
        in_interior = self.interior.contains(points)
        shell_depth = np.where(in_interior, 0.0, self.interior.distance_outside(points))
        object_depth = np.zeros(points.shape[:-1])
        for box in self.objects:
            object_depth = np.maximum(object_depth, box.depth_inside(points))
        return np.where(in_interior, object_depth, shell_depth)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance to the air/solid boundary."""
        return np.where(self.is_solid(points), self.distance_to_air(points), self.distance_to_solid(points))

    def render_depth(self, pose: np.ndarray, intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
        """(H, W) float32 z-depth of the nearest solid along each pixel's ray (pixel centres at integer
        coordinates); pose is camera-to-world, OpenCV axes. The camera must be in the air."""
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        rays_camera = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)  # z = 1
        directions = rays_camera @ pose[:3, :3].T
        origin = pose[:3, 3]
        nearest = np.full(u.shape, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for box in self.solids:
                t_low = (box.low - origin) / directions
                t_high = (box.high - origin) / directions
                t_enter = np.nanmax(np.minimum(t_low, t_high), axis=-1)
                t_exit = np.nanmin(np.maximum(t_low, t_high), axis=-1)
                hit = (t_enter <= t_exit) & (t_enter > 0)
                nearest = np.where(hit & (t_enter < nearest), t_enter, nearest)
        # The ray parameter is the camera z because the camera-frame direction has z = 1.
        return np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32)


def box_room() -> Room:
    """4.2 x 3.6 m, 2.6 m high, with a table-like block, a cabinet and a box; surfaces placed off the
    5 cm voxel grid so that no voxel centre lies exactly on a face."""
    interior = Box(np.array([-2.013, -1.788, 0.0]), np.array([2.187, 1.812, 2.6]))
    objects = (
        Box(np.array([-0.9, 0.4, 0.0]), np.array([0.3, 1.2, 0.75]), TABLE),
        Box(np.array([1.2, -1.4, 0.0]), np.array([1.85, -0.6, 1.9]), FURNITURE),
        Box(np.array([-1.6, -1.3, 0.0]), np.array([-1.1, -0.8, 0.45]), OBJECTS),
    )
    return Room(interior, objects)


def furnished_room() -> Room:
    """The box room plus a sofa along the low-x wall (not touching it): the room of the back-end
    benchmark, five labels besides the shell's."""
    room = box_room()
    sofa = Box(np.array([-1.9, -0.4, 0.0]), np.array([-1.1, 1.5, 0.8]), SOFA)
    return Room(room.interior, room.objects + (sofa,))


def orbit_trajectory(frames: int, radius: float = 0.5, height: float = 1.4) -> list[np.ndarray]:
    """A short hand-held-like sweep: the camera circles near the room's centre, looking outward and
    slightly down, turning a full circle."""
    poses = []
    for i in range(frames):
        angle = 2 * np.pi * i / frames
        eye = np.array([0.1 + radius * np.cos(angle), 0.0 + radius * np.sin(angle), height])
        direction = np.array([np.cos(angle + 0.6), np.sin(angle + 0.6), -0.35])
        poses.append(look_at(eye, eye + direction, WORLD_UP))
    return poses
