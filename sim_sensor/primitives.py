"""Labelled solid primitives in the world frame (z up): yaw-oriented boxes, vertical cylinders and
yaw-oriented vertical elliptic cylinders (ovals).

Every room surface and every piece of furniture is one of these, which makes exact
voxelization (point-in-solid tests) and exact clearance (point-to-solid distances) cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Union

import numpy as np
import trimesh

CYLINDER_SECTIONS = 20
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


@dataclass(frozen=True)
class Box:
    """A box rotated by `yaw` (radians) about world z; `half_size` along its own axes."""

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    label: int
    yaw: float = 0.0
    group: int = -1  # which furniture piece it belongs to; -1 for the room's shell

    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) in the box's own frame (centre at the origin)."""
        return (points - np.asarray(self.center)) @ self.rotation()

    def corners(self) -> np.ndarray:
        return (_CORNER_SIGNS * np.asarray(self.half_size)) @ self.rotation().T + np.asarray(self.center)

    def bounds(self) -> np.ndarray:
        """World AABB as [[xmin, ymin, zmin], [xmax, ymax, zmax]]."""
        corners = self.corners()
        return np.array([corners.min(axis=0), corners.max(axis=0)])

    def contains(self, points: np.ndarray, min_half: float = 0.0) -> np.ndarray:
        """Which points lie inside; half sizes below `min_half` are widened to it (thin parts)."""
        half = np.maximum(np.asarray(self.half_size), min_half)
        return np.all(np.abs(self.to_local(points)) <= half, axis=1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from each point to the solid (0 inside)."""
        outside = np.maximum(np.abs(self.to_local(points)) - np.asarray(self.half_size), 0.0)
        return np.linalg.norm(outside, axis=1)

    def footprint_polygon(self) -> np.ndarray:
        """The (4, 2) xy corners of the box seen from above, counter-clockwise."""
        hx, hy = self.half_size[0], self.half_size[1]
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return local @ self.rotation()[:2, :2].T + np.asarray(self.center[:2])

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        local = (xy - np.asarray(self.center[:2])) @ self.rotation()[:2, :2]
        return np.all(np.abs(local) <= np.asarray(self.half_size[:2]), axis=1)

    def to_mesh(self) -> trimesh.Trimesh:
        transform = np.eye(4)
        transform[:3, :3] = self.rotation()
        transform[:3, 3] = self.center
        return trimesh.creation.box(extents=2.0 * np.asarray(self.half_size), transform=transform)

    def moved(self, rotation_yaw: float, offset: np.ndarray) -> "Box":
        """This box rotated by `rotation_yaw` about the world z axis through the origin, then shifted."""
        x, y, z = self.center
        center = (*_turned_xy(x, y, rotation_yaw, offset), float(z + offset[2]))
        return replace(self, center=center, yaw=_wrap(self.yaw + rotation_yaw))

    @property
    def z_range(self) -> tuple[float, float]:
        return self.center[2] - self.half_size[2], self.center[2] + self.half_size[2]


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: axis through `center_xy`, from `z_min` to `z_max`."""

    center_xy: tuple[float, float]
    z_min: float
    z_max: float
    radius: float
    label: int
    group: int = -1

    def bounds(self) -> np.ndarray:
        x, y = self.center_xy
        r = self.radius
        return np.array([[x - r, y - r, self.z_min], [x + r, y + r, self.z_max]])

    def contains(self, points: np.ndarray, min_half: float = 0.0) -> np.ndarray:
        # A thin cylinder must still hold a voxel column: any point of a square lattice of
        # spacing v lies within v / sqrt(2) of a lattice point.
        radius = max(self.radius, min_half * math.sqrt(2.0))
        z_mid, z_half = 0.5 * (self.z_min + self.z_max), max(0.5 * (self.z_max - self.z_min), min_half)
        radial = np.hypot(points[:, 0] - self.center_xy[0], points[:, 1] - self.center_xy[1])
        return (radial <= radius) & (np.abs(points[:, 2] - z_mid) <= z_half)

    def distance(self, points: np.ndarray) -> np.ndarray:
        radial = np.hypot(points[:, 0] - self.center_xy[0], points[:, 1] - self.center_xy[1])
        d_radial = np.maximum(radial - self.radius, 0.0)
        d_z = np.maximum(np.maximum(self.z_min - points[:, 2], points[:, 2] - self.z_max), 0.0)
        return np.hypot(d_radial, d_z)

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        return np.hypot(xy[:, 0] - self.center_xy[0], xy[:, 1] - self.center_xy[1]) <= self.radius

    def to_mesh(self) -> trimesh.Trimesh:
        transform = np.eye(4)
        transform[:3, 3] = (*self.center_xy, 0.5 * (self.z_min + self.z_max))
        return trimesh.creation.cylinder(
            radius=self.radius, height=self.z_max - self.z_min, sections=CYLINDER_SECTIONS, transform=transform
        )

    def moved(self, rotation_yaw: float, offset: np.ndarray) -> "Cylinder":
        return _moved_vertical(self, rotation_yaw, offset)

    @property
    def z_range(self) -> tuple[float, float]:
        return self.z_min, self.z_max


@dataclass(frozen=True)
class Oval:
    """A vertical elliptic cylinder (an oval table top): semi-axes `radii` along its own x and y,
    turned by `yaw` about world z, from `z_min` to `z_max`."""

    center_xy: tuple[float, float]
    z_min: float
    z_max: float
    radii: tuple[float, float]
    label: int
    yaw: float = 0.0
    group: int = -1

    def to_local_xy(self, xy: np.ndarray) -> np.ndarray:
        """World xy (N, 2) in the oval's own frame (centre at the origin)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (xy - np.asarray(self.center_xy)) @ np.array([[c, -s], [s, c]])

    def bounds(self) -> np.ndarray:
        # The extent of a turned ellipse along x is sqrt((a cos)^2 + (b sin)^2), exactly.
        a, b = self.radii
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        half = np.array([math.hypot(a * c, b * s), math.hypot(a * s, b * c)])
        xy = np.asarray(self.center_xy)
        return np.array([[*(xy - half), self.z_min], [*(xy + half), self.z_max]])

    def contains(self, points: np.ndarray, min_half: float = 0.0) -> np.ndarray:
        # Widened as a cylinder is: both semi-axes at least a voxel's half diagonal.
        a, b = (max(r, min_half * math.sqrt(2.0)) for r in self.radii)
        z_mid, z_half = 0.5 * (self.z_min + self.z_max), max(0.5 * (self.z_max - self.z_min), min_half)
        local = self.to_local_xy(points[:, :2])
        return ((local[:, 0] / a) ** 2 + (local[:, 1] / b) ** 2 <= 1.0) & (np.abs(points[:, 2] - z_mid) <= z_half)

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        local = self.to_local_xy(xy)
        return (local[:, 0] / self.radii[0]) ** 2 + (local[:, 1] / self.radii[1]) ** 2 <= 1.0

    def distance_xy(self, xy: np.ndarray) -> np.ndarray:
        """Distance from each xy point (N, 2) to the filled ellipse (0 inside), to double precision."""
        return ellipse_distance(np.abs(self.to_local_xy(np.atleast_2d(xy))), *self.radii)

    def distance(self, points: np.ndarray) -> np.ndarray:
        d_radial = self.distance_xy(points[:, :2])
        d_z = np.maximum(np.maximum(self.z_min - points[:, 2], points[:, 2] - self.z_max), 0.0)
        return np.hypot(d_radial, d_z)

    def to_mesh(self) -> trimesh.Trimesh:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        transform = np.eye(4)
        transform[:2, :2] = np.array([[c, -s], [s, c]]) @ np.diag(self.radii)  # stretch a unit cylinder, then turn it
        transform[:3, 3] = (*self.center_xy, 0.5 * (self.z_min + self.z_max))
        return trimesh.creation.cylinder(
            radius=1.0, height=self.z_max - self.z_min, sections=OVAL_SECTIONS, transform=transform
        )

    def moved(self, rotation_yaw: float, offset: np.ndarray) -> "Oval":
        return _moved_vertical(self, rotation_yaw, offset, yaw=_wrap(self.yaw + rotation_yaw))

    @property
    def z_range(self) -> tuple[float, float]:
        return self.z_min, self.z_max


OVAL_SECTIONS = 32  # an oval's mesh is an inscribed polygon; it is bigger than a chair leg's
_BISECTIONS = 64  # halve the bracket this often: below a double's resolution for room-sized ellipses


def ellipse_distance(xy: np.ndarray, a: float, b: float) -> np.ndarray:
    """Distance from points (N, 2) in the first quadrant of an axis-aligned ellipse's frame to the
    filled ellipse with semi-axes a, b (0 inside).

    Outside, the nearest point is a^2 x / (t + a^2), b^2 y / (t + b^2) for the one root t > 0 of
    F(t) = (a x / (t + a^2))^2 + (b y / (t + b^2))^2 - 1, which falls monotonically and is <= 0
    at t = max(a, b) * |xy|; bisection finds it to full precision (no Newton steps to diverge).
    """
    x, y = xy[:, 0], xy[:, 1]
    outside = (x / a) ** 2 + (y / b) ** 2 > 1.0
    x, y = x[outside], y[outside]
    low, high = np.zeros(len(x)), max(a, b) * np.hypot(x, y)
    for _ in range(_BISECTIONS):
        t = 0.5 * (low + high)
        positive = (a * x / (t + a * a)) ** 2 + (b * y / (t + b * b)) ** 2 > 1.0
        low, high = np.where(positive, t, low), np.where(positive, high, t)
    t = 0.5 * (low + high)
    distance = np.zeros(len(xy))
    distance[outside] = np.hypot(x - a * a * x / (t + a * a), y - b * b * y / (t + b * b))
    return distance


Primitive = Union[Box, Cylinder, Oval]


def box_from_bounds(lo: tuple[float, float, float], hi: tuple[float, float, float], label: int) -> Box:
    """An axis-aligned box between two corners (local furniture coordinates or world)."""
    assert all(high > low for low, high in zip(lo, hi)), f"empty box {lo} .. {hi}"
    center = tuple(0.5 * (low + high) for low, high in zip(lo, hi))
    half = tuple(0.5 * (high - low) for low, high in zip(lo, hi))
    return Box(center=center, half_size=half, label=label)  # type: ignore[arg-type]


def with_group(primitive: Primitive, group: int) -> Primitive:
    return replace(primitive, group=group)


def distance_to_primitives(points: np.ndarray, primitives: list[Primitive] | tuple[Primitive, ...]) -> np.ndarray:
    """Distance from each point (N, 3) to the nearest solid."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    nearest = np.full(len(points), np.inf)
    for primitive in primitives:
        nearest = np.minimum(nearest, primitive.distance(points))
    return nearest


def bounds_of(primitives: list[Primitive] | tuple[Primitive, ...]) -> np.ndarray:
    """The world AABB [[min], [max]] of several primitives."""
    all_bounds = np.array([p.bounds() for p in primitives])
    return np.array([all_bounds[:, 0].min(axis=0), all_bounds[:, 1].max(axis=0)])


def _turned_xy(x: float, y: float, rotation_yaw: float, offset: np.ndarray) -> tuple[float, float]:
    """(x, y) rotated by `rotation_yaw` about the world z axis through the origin, then shifted by offset's xy."""
    c, s = math.cos(rotation_yaw), math.sin(rotation_yaw)
    return float(c * x - s * y + offset[0]), float(s * x + c * y + offset[1])


def _moved_vertical(primitive, rotation_yaw: float, offset: np.ndarray, **changes):
    """A vertical primitive (centre_xy, z_min, z_max: cylinder, oval) turned and shifted as `Box.moved`."""
    return replace(
        primitive,
        center_xy=_turned_xy(*primitive.center_xy, rotation_yaw, offset),
        z_min=float(primitive.z_min + offset[2]),
        z_max=float(primitive.z_max + offset[2]),
        **changes,
    )


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2.0 * math.pi) - math.pi)
