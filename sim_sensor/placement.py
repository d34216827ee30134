"""Furnishing a basic room (generator v1): pick a room type, then place its pieces, biggest first.

Pieces go mostly against walls (back to the wall, a small gap), some in the open. A piece is
accepted only if it lies inside the footprint, its box does not touch any other piece's box,
it keeps doors clear, nothing tall stands in front of a window, and the room stays walkable
(one connected free area, reachable from the door, big enough to walk a loop in). `Placer` does the
fitting and the walkability test; the family rooms' placer (placement_family.py) builds on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage

from sim_sensor import furniture as fu
from sim_sensor.freespace import FloorRaster, add_footprints, clearance, floor_raster, in_band, outside_mask
from sim_sensor.furniture import Piece, facing_yaw
from sim_sensor.primitives import Primitive, bounds_of, with_group
from sim_sensor.rooms import Room, opening_zone

WALK_RADIUS = 0.35  # a walking person needs this much room around the body's centre
LOOP_CLEARANCE = 0.5  # the camera's loop keeps this far from everything ...
MIN_OPEN_SHARE, MIN_OPEN_AREA = 0.3, 3.0  # ... so this much floor (share, m^2) must be that open
PLACEMENT_CELL = 0.05
ATTEMPTS = 40
GAP = 0.03  # between the boxes of two pieces
FILL_TRIES = 12
SILL_CLEARANCE = 0.06  # what stands in front of a window stays this far below the sill (its board is 3 cm)
MAX_OF_A_KIND = 3  # fillers stop adding a kind of piece at this many (or the kind's own cap)
_MAX_OF = {"armchair": 2, "floor lamp": 2, "bin": 1, "side table": 2}

ROOM_TYPES = ("bedroom", "living room", "dining room", "office", "studio")
_TYPE_WEIGHTS = (0.3, 0.25, 0.15, 0.2, 0.1)

Maker = Callable[[np.random.Generator, Room], Piece]


@dataclass(frozen=True)
class PlacedPiece:
    name: str
    group: int
    box: tuple[tuple[float, float, float], tuple[float, float, float]]  # world AABB (min, max)
    yaw: float | None = None  # family rooms: how the piece is turned (its own +y towards world (-sin, cos)); basic: not kept

    @property
    def bounds(self) -> np.ndarray:
        return np.array(self.box)


def _catalogue(room_type: str, room: Room) -> tuple[list[tuple[float, Maker]], list[tuple[float, str, Maker]]]:
    """(probability, maker) in placement order, biggest pieces first; then the smaller pieces
    that fill the room up."""
    top = room.height - 0.1
    big = room.floor_area > 22.0

    def counter(rng: np.random.Generator, r: Room) -> Piece:
        longest = max(r.edge_length(i) for i in range(len(r.polygon)))
        return fu.kitchen_counter(rng, max_width=longest - 0.8, max_height=r.height)

    wardrobe: Maker = lambda rng, r: fu.wardrobe(rng, top)  # noqa: E731
    bookshelf: Maker = lambda rng, r: fu.bookshelf(rng, top)  # noqa: E731
    common = {
        "bed": lambda rng, r: fu.bed_group(rng),
        "sofa": lambda rng, r: fu.sofa_group(rng),
        "dining": lambda rng, r: fu.dining_group(rng),
        "desk": lambda rng, r: fu.desk_group(rng),
        "tv": lambda rng, r: fu.tv_unit(rng),
        "cabinet": lambda rng, r: fu.cabinet(rng, "cabinet"),
        "dresser": lambda rng, r: fu.cabinet(rng, "dresser"),
        "armchair": lambda rng, r: fu.chair(rng, "armchair"),
        "side table": lambda rng, r: fu.table(rng, "side"),
        "floor lamp": lambda rng, r: fu.floor_lamp(rng),
        "plant": lambda rng, r: fu.plant(rng),
        "boxes": lambda rng, r: fu.box_stack(rng),
        "bin": lambda rng, r: fu.trash_bin(rng),
        "wardrobe": wardrobe,
        "bookshelf": bookshelf,
        "counter": counter,
    }
    plans = {
        "bedroom": [
            (1.0, "bed"), (0.7, "wardrobe"), (0.5, "dresser"), (0.4, "desk"), (0.45, "tv"),
            (0.35, "bookshelf"), (0.25, "armchair"), (0.3, "floor lamp"), (0.3, "plant"),
            (0.5, "boxes"), (0.2, "bin"),
        ],
        "living room": [
            (1.0, "sofa"), (0.9, "tv"), (0.6, "bookshelf"), (0.6, "armchair"), (0.5, "cabinet"),
            (0.3 if big else 0.0, "dining"), (0.4, "side table"), (0.5, "floor lamp"), (0.6, "plant"),
            (0.2, "boxes"),
        ],
        "dining room": [
            (1.0, "dining"), (0.7, "counter"), (0.6, "cabinet"), (0.3, "bookshelf"), (0.35, "tv"),
            (0.25 if big else 0.0, "sofa"), (0.4, "plant"), (0.3, "boxes"), (0.4, "bin"),
        ],
        "office": [
            (1.0, "desk"), (0.6, "desk"), (0.3, "desk"), (0.8, "bookshelf"), (0.7, "cabinet"),
            (0.3 if big else 0.0, "dining"), (0.3, "sofa"), (0.35, "tv"), (0.5, "armchair"),
            (0.6, "boxes"), (0.4, "plant"), (0.5, "bin"),
        ],
        "studio": [
            (1.0, "bed"), (1.0, "sofa"), (0.8, "tv"), (0.6, "dining"), (0.5, "counter"),
            (0.5, "wardrobe"), (0.5, "bookshelf"), (0.4, "desk"), (0.4, "plant"), (0.4, "floor lamp"),
            (0.3, "boxes"),
        ],
    }
    # (weight, name): mostly storage along the walls, a few small things.
    fillers = [(3.0, "cabinet"), (3.0, "bookshelf"), (1.0, "plant"), (1.0, "boxes"), (0.5, "bin"), (0.5, "floor lamp")]
    fillers += {
        "bedroom": [(2.0, "dresser"), (0.5, "armchair")],
        "living room": [(1.5, "armchair"), (1.0, "side table"), (1.0, "dresser")],
        "dining room": [(1.0, "side table"), (2.0, "counter")],
        "office": [(1.0, "armchair"), (1.5, "desk")],
        "studio": [(1.0, "armchair"), (1.0, "dresser")],
    }[room_type]
    planned = [(p, common[name]) for p, name in plans[room_type] if p > 0]
    return planned, [(w, name, common[name]) for w, name in fillers]


def choose_room_type(room: Room, rng: np.random.Generator) -> str:
    room_type = str(rng.choice(ROOM_TYPES, p=_TYPE_WEIGHTS))
    if room_type == "studio" and room.floor_area < 30.0:
        room_type = "living room"
    return room_type


def furnish_basic_room(room: Room, rng: np.random.Generator) -> tuple[str, list[Primitive], list[PlacedPiece]]:
    """The room type, the furniture's primitives (group ids from 0) and what was placed where."""
    room_type = choose_room_type(room, rng)
    placer = Placer(room)
    planned, fillers = _catalogue(room_type, room)
    for probability, make in planned:
        if rng.random() < probability:
            placer.try_place(make(rng, room), rng)
    # Fill up to a share of the floor, as lived-in rooms are.
    target = float(rng.uniform(0.22, 0.35)) * room.floor_area
    weights = np.array([w for w, _, _ in fillers])
    for _ in range(FILL_TRIES):
        if placer.covered_area() >= target:
            break
        _, name, make = fillers[int(rng.choice(len(fillers), p=weights / weights.sum()))]
        if placer.count(name) < _MAX_OF.get(name, MAX_OF_A_KIND):
            placer.try_place(make(rng, room), rng)
    return room_type, placer.primitives, placer.placed


class Placer:
    """Pieces placed one at a time in a room, each kept only where it fits and the room stays walkable."""

    def __init__(self, room: Room) -> None:
        self.room = room
        self.primitives: list[Primitive] = []
        self.placed: list[PlacedPiece] = []
        self.raster: FloorRaster = floor_raster(room, PLACEMENT_CELL, margin=0.2)
        self.blocked = outside_mask(self.raster, room)
        self.door_zones = [opening_zone(room, o, 1.0, 0.15) for o in room.openings if o.kind == "door"]
        self.door_points = [
            0.5 * (lo + hi) for lo, hi in (opening_zone(room, o, 1.2, 0.0) for o in room.openings if o.kind == "door")
        ]
        self.window_zones = [(opening_zone(room, o, 0.5, 0.1), o.z0) for o in room.openings if o.kind == "window"]
        self.min_open_share = MIN_OPEN_SHARE

    def count(self, name: str) -> int:
        return sum(p.name == name for p in self.placed)

    def covered_area(self) -> float:
        return float(sum(np.prod(p.bounds[1, :2] - p.bounds[0, :2]) for p in self.placed))

    def try_place(self, piece: Piece, rng: np.random.Generator) -> bool:
        local_bounds = piece.bounds()
        for _ in range(ATTEMPTS):
            where = self._candidate(piece, local_bounds, rng)
            if where is None:
                continue
            yaw, offset = where
            if not self._fits_at(local_bounds, yaw, offset):
                continue
            parts = [p.moved(yaw, offset) for p in piece.parts]
            blocked = self.blocked.copy()
            add_footprints(blocked, self.raster, [p for p in parts if in_band(p)])
            if not self._walkable(blocked):
                continue
            self.blocked = blocked
            self._accept(piece, parts, local_bounds, yaw, offset)
            return True
        return False

    def _fits_at(self, local_bounds: np.ndarray, yaw: float, offset: np.ndarray) -> bool:
        """Whether the piece with these local bounds fits, turned by `yaw` and moved by `offset`."""
        return self._fits(_turned_bounds(local_bounds, yaw, offset))

    def _accept(self, piece: Piece, parts: list[Primitive], local_bounds: np.ndarray, yaw: float, offset: np.ndarray) -> None:
        group = len(self.placed)
        self.primitives.extend(with_group(p, group) for p in parts)
        lo, hi = bounds_of(parts)
        self.placed.append(PlacedPiece(piece.name, group, (tuple(lo.tolist()), tuple(hi.tolist()))))

    def _candidate(self, piece: Piece, bounds: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray] | None:
        """A yaw (a multiple of 90 degrees) and an offset for the piece: back to a wall, or in the open."""
        lo, hi = bounds
        if not piece.against_wall:
            yaw = float(rng.integers(4)) * math.pi / 2
            area_lo, area_hi = self.room.extent_xy
            centre = rng.uniform(area_lo + 0.5, area_hi - 0.5)
            local_centre = 0.5 * (lo[:2] + hi[:2])
            c, s = math.cos(yaw), math.sin(yaw)
            rotated = np.array([c * local_centre[0] - s * local_centre[1], s * local_centre[0] + c * local_centre[1]])
            return yaw, np.array([*(centre - rotated), 0.0])
        edge = self._pick_edge(rng, float(hi[0] - lo[0]))
        if edge is None:
            return None
        start, direction = self.room.edge(edge)
        inward = self.room.inward_normal(edge)
        length = self.room.edge_length(edge)
        u_min, u_max = 0.02 - lo[0], length - 0.02 - hi[0]
        roll = rng.random()
        u = u_min if roll < 0.2 else u_max if roll < 0.4 else float(rng.uniform(u_min, u_max))
        w = float(rng.uniform(0.01, 0.04)) - lo[1]
        origin = start + direction * u + inward * w
        return facing_yaw(inward), np.array([origin[0], origin[1], 0.0])

    def _pick_edge(self, rng: np.random.Generator, width: float) -> int | None:
        lengths = np.array([self.room.edge_length(i) for i in range(len(self.room.polygon))])
        usable = np.where(lengths >= width + 0.04, lengths, 0.0)
        if usable.sum() == 0:
            return None
        return int(rng.choice(len(lengths), p=usable / usable.sum()))

    def _fits(self, bounds: np.ndarray) -> bool:
        if not self.room.contains_rect(bounds[0, :2], bounds[1, :2]):
            return False
        if any(_boxes_touch(bounds, other.bounds, GAP) for other in self.placed):
            return False
        if any(_rects_touch(bounds, zone) for zone in self.door_zones):
            return False
        return not any(
            bounds[1, 2] > sill - SILL_CLEARANCE and _rects_touch(bounds, zone) for zone, sill in self.window_zones
        )

    def _walkable(self, blocked: np.ndarray) -> bool:
        """One free area with no pockets cut off, reachable from every door, and room for a
        camera loop: enough floor at least LOOP_CLEARANCE from everything."""
        field = clearance(blocked, self.raster)
        free, count = ndimage.label(field >= WALK_RADIUS)
        if count == 0:
            return False
        sizes = np.bincount(free.ravel())[1:]
        if sizes.max() < 0.9 * sizes.sum():
            return False
        open_floor, count = ndimage.label(field >= LOOP_CLEARANCE)
        if count == 0:
            return False
        sizes = np.bincount(open_floor.ravel())[1:]
        largest = int(np.argmax(sizes)) + 1
        if sizes.max() * self.raster.cell**2 < max(self.min_open_share * self.room.floor_area, MIN_OPEN_AREA):
            return False
        for point in self.door_points:
            i, j = np.round(self.raster.to_cells(point)).astype(int)
            if open_floor[i, j] != largest:
                return False
        return True


def _turned_bounds(bounds: np.ndarray, yaw: float, offset: np.ndarray) -> np.ndarray:
    """The AABB of a local AABB turned by `yaw` about z and shifted (exact for multiples of 90 degrees)."""
    c, s = math.cos(yaw), math.sin(yaw)
    xs, ys = bounds[:, 0], bounds[:, 1]
    corners = np.array([[c * x - s * y, s * x + c * y] for x in xs for y in ys]) + offset[:2]
    return np.array([[*corners.min(axis=0), bounds[0, 2] + offset[2]], [*corners.max(axis=0), bounds[1, 2] + offset[2]]])


def _boxes_touch(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    return bool(np.all(a[0] < b[1] + gap) and np.all(b[0] < a[1] + gap))


def _rects_touch(bounds: np.ndarray, zone: tuple[np.ndarray, np.ndarray]) -> bool:
    lo, hi = zone
    return bool(np.all(bounds[0, :2] < hi) and np.all(lo < bounds[1, :2]))

