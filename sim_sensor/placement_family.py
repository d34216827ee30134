"""Furnishing a family room (generator v2): the basic rooms' room types, filled with a family's
pieces that may turn any way.

Pieces stand against walls (some a little askew), across corners, or free in the room at any
yaw. Fitting stays exact for turned pieces: a piece's footprint is its own bounding box turned
with it, which must lie inside the room's footprint, keep GAP from every other piece's footprint
(a separating-axis test), keep doors clear and stay below the sills in front of windows; and the
room must stay walkable, tested as in the basic rooms (placement.py) on the rasterised solids.
"""

from __future__ import annotations

import collections
import math
from dataclasses import replace

import numpy as np
from scipy import ndimage

from scfusion_ti import labels
from sim_sensor import furniture as fu
from sim_sensor import furniture_family as fv
from sim_sensor.families import Family, pick
from sim_sensor.freespace import clearance
from sim_sensor.furniture import Piece, facing_yaw
from sim_sensor.placement import (
    FILL_TRIES,
    GAP,
    LOOP_CLEARANCE,
    MAX_OF_A_KIND,
    MIN_OPEN_SHARE,
    SILL_CLEARANCE,
    Maker,
    PlacedPiece,
    Placer,
    choose_room_type,
)
from sim_sensor.primitives import Box, Primitive, box_from_bounds
from sim_sensor.rooms import Room, is_convex, opening_zone

MAX_TILT = math.radians(15.0)  # pieces askew against a wall turn at most this far off it
OFF_WALL = (0.08, 0.3)  # pieces that need not be flush stand this far off the wall 30 % of the time
HANGING = 0.3  # a piece whose lowest part is higher than this hangs on a wall (a tv)
LOW_PIECE = 1.0  # pieces up to this tall may stand in front of a window, clear of its sill board
SILL_STRIP = 0.08  # ... which reaches this far into the room (4 cm, and a margin)
SPARSE_SHARE = 0.3  # rooms filled less than this get their optional pieces less often
FILLS = (0.08, 0.45)  # the emptiest and the fullest rooms' share of the floor under furniture (families.py)
OPEN_SHARE = (0.3, 0.2)  # ... the share of the floor they keep open for a camera loop (basic rooms: 0.3)
KEEP_OPEN = (0.85, 0.0)  # ... and the share of the open floor left by the main pieces that the rest keep
FULL_AFTER = 4  # a room that refused this many fillers in a row is full
MAIN_PIECE_TRIES = 4  # a room's main piece (a bedroom's bed) is made anew this often until one fits
_FLUSH = frozenset(  # never askew, never off the wall
    {"bed", "bunk bed", "wardrobe", "shelves", "cabinet", "sideboard", "tall cabinet", "drawers", "kitchen counter"}
)
_CORNERING = frozenset({"armchair", "plant", "floor lamp", "side table", "boxes", "bin", "tv"})  # may stand across a corner
_FREE = {  # the chance that a piece (which could go against a wall) stands free in the room instead
    "armchair": 0.25, "plant": 0.2, "floor lamp": 0.1, "side table": 0.25, "boxes": 0.2, "bin": 0.1,
    "clutter": 0.6, "stool": 0.7, "sofa": 0.15, "L-sofa": 0.15,
}
_MAX_OF = {"armchair": 2, "floor lamp": 2, "bin": 1, "side table": 2, "stool": 4}

_PLANS = {  # (probability, maker) in placement order, biggest pieces first; "big" ones only in big rooms
    "bedroom": [
        (1.0, "bed"), (0.7, "wardrobe"), (0.5, "drawers"), (0.4, "desk"), (0.45, "tv"), (0.4, "shelves"),
        (0.25, "armchair"), (0.3, "floor lamp"), (0.3, "plant"), (0.4, "boxes"), (0.2, "bin"),
    ],
    "living room": [
        (1.0, "sofa"), (0.9, "tv"), (0.6, "shelves"), (0.6, "armchair"), (0.5, "cabinet"), (0.3, "big dining"),
        (0.4, "side table"), (0.5, "floor lamp"), (0.6, "plant"), (0.2, "boxes"),
    ],
    "dining room": [
        (1.0, "dining"), (0.7, "counter"), (0.6, "cabinet"), (0.3, "shelves"), (0.35, "tv"), (0.25, "big sofa"),
        (0.4, "plant"), (0.3, "stool"), (0.3, "boxes"), (0.4, "bin"),
    ],
    "office": [
        (1.0, "desk"), (0.6, "desk"), (0.3, "desk"), (0.8, "shelves"), (0.7, "cabinet"), (0.5, "drawers"),
        (0.3, "big dining"), (0.3, "sofa"), (0.35, "tv"), (0.5, "armchair"), (0.5, "boxes"), (0.4, "plant"), (0.5, "bin"),
    ],
    "studio": [
        (1.0, "bed"), (1.0, "sofa"), (0.8, "tv"), (0.6, "dining"), (0.5, "counter"), (0.5, "wardrobe"),
        (0.5, "shelves"), (0.4, "desk"), (0.4, "plant"), (0.4, "floor lamp"), (0.3, "boxes"),
    ],
}
_SMALL_FILLERS = [(1.0, "plant"), (1.0, "boxes"), (0.5, "bin"), (0.5, "floor lamp")]
_ROOM_FILLERS = {
    "bedroom": [(1.0, "drawers"), (0.5, "armchair")],
    "living room": [(1.5, "armchair"), (1.0, "side table")],
    "dining room": [(1.0, "side table"), (1.0, "counter"), (1.0, "stool")],
    "office": [(1.0, "armchair"), (1.5, "desk")],
    "studio": [(1.0, "armchair"), (1.0, "drawers")],
}


def _makers(family: Family, room: Room) -> dict[str, Maker]:
    top = room.height - 0.1

    def counter(rng: np.random.Generator, r: Room) -> Piece:
        longest = max(r.edge_length(i) for i in range(len(r.polygon)))
        return fu.kitchen_counter(rng, max_width=longest - 0.8, max_height=r.height)

    def cabinet(rng: np.random.Generator, r: Room) -> Piece:
        return fv.cabinet(rng, family, str(rng.choice(["cabinet", "sideboard", "tall cabinet"])), top)

    return {
        "bed": lambda rng, r: fv.bed_group(rng, family, top),
        "sofa": lambda rng, r: fv.sofa_group(rng, family),
        "dining": lambda rng, r: fv.dining_group(rng, family),
        "desk": lambda rng, r: fv.desk_group(rng, family),
        "tv": lambda rng, r: fv.tv_unit(rng, family, top),
        "cabinet": cabinet,
        "drawers": lambda rng, r: fv.chest_of_drawers(rng, family, top),
        "wardrobe": lambda rng, r: fv.wardrobe(rng, family, top),
        "shelves": lambda rng, r: fv.shelves(rng, family, top),
        "armchair": lambda rng, r: fv.armchair(rng, family),
        "stool": lambda rng, r: fv.stool(rng, family),
        "side table": lambda rng, r: fv.table(rng, family, "side", pick(rng, family.tables)),
        "counter": counter,
        "floor lamp": lambda rng, r: fu.floor_lamp(rng),
        "plant": lambda rng, r: fv.plant(rng),
        "boxes": lambda rng, r: fu.box_stack(rng),
        "bin": lambda rng, r: fu.trash_bin(rng),
        "clutter": lambda rng, r: fv.floor_item(rng),
    }


def furnish_family_room(room: Room, rng: np.random.Generator, family: Family) -> tuple[str, list[Primitive], list[PlacedPiece]]:
    """The room type, the furniture's primitives (group ids from 0) and what was placed where."""
    room_type = choose_room_type(room, rng)
    furnishing = _Furnishing(room, family, rng, fill=float(rng.uniform(*family.fill)))
    furnishing.main_pieces(room_type)
    furnishing.more_pieces(room_type)
    furnishing.fill_up(room_type)
    for _ in range(int(rng.integers(family.floor_items[0], family.floor_items[1] + 1))):
        furnishing.place("clutter")
    return room_type, furnishing.placer.primitives, furnishing.placer.placed


class _Furnishing:
    """One room being furnished: what is placed, how often each kind, how full it is meant to get."""

    def __init__(self, room: Room, family: Family, rng: np.random.Generator, fill: float) -> None:
        self.room, self.family, self.rng, self.fill = room, family, rng, fill
        self.placer = _FamilyPlacer(room, family)
        self.makers = _makers(family, room)
        self.counts: collections.Counter[str] = collections.Counter()

    def place(self, name: str, tries: int = 1) -> bool:
        """Make a piece of kind `name` and place it; made anew up to `tries` times until one fits."""
        placed = any(self.placer.try_place(self.makers[name](self.rng, self.room), self.rng) for _ in range(tries))
        self.counts[name] += placed
        return placed

    def main_pieces(self, room_type: str) -> None:
        """The pieces the room type always has (a bedroom's bed), placed first and as in a basic room."""
        self.placer.min_open_share = min(MIN_OPEN_SHARE, float(np.interp(self.fill, FILLS, OPEN_SHARE)))
        for probability, name in _PLANS[room_type]:
            if probability >= 1.0:
                self.place(name, tries=MAIN_PIECE_TRIES)

    def more_pieces(self, room_type: str) -> None:
        """The room type's other pieces, fewer in sparse rooms. From here on sparse rooms stay about
        as open as the main pieces left them and cluttered ones may fill up more than basic rooms: every
        piece must leave that much open floor for a camera loop."""
        least_open, keep = (float(np.interp(self.fill, FILLS, shares)) for shares in (OPEN_SHARE, KEEP_OPEN))
        self.placer.min_open_share = max(least_open, keep * self.placer.open_share())
        sparse = min(1.0, self.fill / SPARSE_SHARE)
        for probability, name in _PLANS[room_type]:
            if probability >= 1.0 or name.startswith("big ") and self.room.floor_area <= 22.0:
                continue
            if self.rng.random() < probability * sparse:
                self.place(name.removeprefix("big "))

    def fill_up(self, room_type: str) -> None:
        """Storage and small things until the furniture covers the room's share of the floor, or
        the room refuses FULL_AFTER pieces in a row."""
        fillers = [(w, name) for name, w in self.family.storage] + _SMALL_FILLERS + _ROOM_FILLERS[room_type]
        weights = np.array([w for w, _ in fillers])
        refused = 0
        for _ in range(2 * FILL_TRIES):
            if self.placer.covered_area() >= self.fill * self.room.floor_area or refused >= FULL_AFTER:
                break
            name = fillers[int(self.rng.choice(len(fillers), p=weights / weights.sum()))][1]
            if self.counts[name] < _MAX_OF.get(name, MAX_OF_A_KIND):
                refused = 0 if self.place(name) else refused + 1


class _FamilyPlacer(Placer):
    def __init__(self, room: Room, family: Family) -> None:
        super().__init__(room)
        self.family = family
        self.footprints: list[Box] = []  # each placed piece's own bounding box, turned with it
        self.boxes: list[np.ndarray] = []  # ... its world AABB
        self.outlines: list[np.ndarray] = []  # ... and its outline seen from above
        self.door_polygons = [_rectangle(lo, hi) for lo, hi in self.door_zones]
        windows = [o for o in room.openings if o.kind == "window"]
        self.window_polygons = [(_rectangle(lo, hi), sill) for (lo, hi), sill in self.window_zones]
        self.sill_polygons = [(_rectangle(*opening_zone(room, o, SILL_STRIP, 0.1)), o.z0) for o in windows]
        n = len(room.polygon)
        self.corners = [  # (vertex, inward normals of its two walls) of every convex corner
            (np.asarray(room.polygon[i]), room.inward_normal((i - 1) % n), room.inward_normal(i))
            for i in range(n)
            if is_convex(room, i)
        ]

    def covered_area(self) -> float:
        return float(sum(4.0 * f.half_size[0] * f.half_size[1] for f in self.footprints))

    def open_share(self) -> float:
        """The share of the floor in the biggest region LOOP_CLEARANCE from everything (as `_walkable` measures it)."""
        open_floor, count = ndimage.label(clearance(self.blocked, self.raster) >= LOOP_CLEARANCE)
        if count == 0:
            return 0.0
        return float(np.bincount(open_floor.ravel())[1:].max() * self.raster.cell**2 / self.room.floor_area)

    # --- where to try ----------------------------------------------------------------------------

    def _candidate(self, piece: Piece, bounds: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray] | None:
        if bounds[0, 2] > HANGING:
            return self._on_wall(bounds, rng, askew=False)
        if not piece.against_wall:
            return self._free(bounds, rng)
        if piece.name in _CORNERING and rng.random() < self.family.corner:
            return self._in_corner(bounds, rng)
        if rng.random() < _FREE.get(piece.name, 0.0):
            return self._free(bounds, rng)
        return self._on_wall(bounds, rng, askew=piece.name not in _FLUSH)

    def _on_wall(self, bounds: np.ndarray, rng: np.random.Generator, askew: bool) -> tuple[float, np.ndarray] | None:
        """Back to a wall (a few cm off it), maybe turned up to MAX_TILT; 20 % each at either end."""
        tilt = float(rng.uniform(-MAX_TILT, MAX_TILT)) if askew and rng.random() < self.family.tilt else 0.0
        corners = _turned(_corners_xy(bounds), tilt)  # in the wall's frame: x along it, y into the room
        edge = self._pick_edge(rng, float(np.ptp(corners[:, 0])))
        if edge is None:
            return None
        start, direction = self.room.edge(edge)
        inward = self.room.inward_normal(edge)
        u_min, u_max = 0.02 - corners[:, 0].min(), self.room.edge_length(edge) - 0.02 - corners[:, 0].max()
        roll = rng.random()
        u = u_min if roll < 0.2 else u_max if roll < 0.4 else float(rng.uniform(u_min, u_max))
        off = rng.uniform(*OFF_WALL) if askew and rng.random() < 0.3 else rng.uniform(0.01, 0.04)
        w = float(off) - corners[:, 1].min()
        origin = start + direction * u + inward * w
        return facing_yaw(inward) + tilt, np.array([origin[0], origin[1], 0.0])

    def _in_corner(self, bounds: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray] | None:
        """Across a convex corner, facing along its diagonal, a few cm off both walls."""
        if not self.corners:
            return None
        vertex, a, b = self.corners[int(rng.integers(len(self.corners)))]
        yaw = facing_yaw(a + b)
        corners = _turned(_corners_xy(bounds), yaw)
        # The normals are perpendicular: moving by s (a + b) moves s away from each wall.
        s = float(rng.uniform(0.01, 0.05)) - min(float((corners @ a).min()), float((corners @ b).min()))
        origin = vertex + s * (a + b)
        return yaw, np.array([origin[0], origin[1], 0.0])

    def _free(self, bounds: np.ndarray, rng: np.random.Generator) -> tuple[float, np.ndarray]:
        """Anywhere in the room, at any yaw (or at a multiple of 90 degrees)."""
        if rng.random() < self.family.free_yaw:
            yaw = float(rng.uniform(-math.pi, math.pi))
        else:
            yaw = float(rng.integers(4)) * math.pi / 2
        areas = np.array([(x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.room.rects])
        x0, y0, x1, y1 = self.room.rects[int(rng.choice(len(areas), p=areas / areas.sum()))]
        centre = rng.uniform([x0, y0], [x1, y1])
        local_centre = 0.5 * (bounds[0, :2] + bounds[1, :2])
        return yaw, np.array([*(centre - _turned(local_centre[None], yaw)[0]), 0.0])

    # --- whether it fits ---------------------------------------------------------------------------

    def _fits_at(self, local_bounds: np.ndarray, yaw: float, offset: np.ndarray) -> bool:
        footprint = _footprint(local_bounds, yaw, offset)
        outline = footprint.footprint_polygon()
        if not _inside(self.room, outline):
            return False
        box = footprint.bounds()
        for _other, other_box, other_outline in zip(self.footprints, self.boxes, self.outlines):
            # Only footprints whose bounding boxes come within GAP can come within GAP.
            near = np.all(box[0] < other_box[1] + GAP) and np.all(other_box[0] < box[1] + GAP)
            if near and _overlap(outline, other_outline, GAP):
                return False
        if any(_overlap(outline, zone, 0.0) for zone in self.door_polygons):
            return False
        top = box[1, 2]
        windows, sills = self.window_polygons, self.sill_polygons
        if any(top > max(sill - SILL_CLEARANCE, LOW_PIECE) and _overlap(outline, zone, 0.0) for zone, sill in windows):
            return False  # nothing tall in front of a window ...
        # ... nor anything above the sill within reach of the sill board.
        return not any(top > sill - SILL_CLEARANCE and _overlap(outline, zone, 0.0) for zone, sill in sills)

    def _accept(self, piece: Piece, parts: list[Primitive], local_bounds: np.ndarray, yaw: float, offset: np.ndarray) -> None:
        super()._accept(piece, parts, local_bounds, yaw, offset)
        footprint = _footprint(local_bounds, yaw, offset)
        self.placed[-1] = replace(self.placed[-1], yaw=footprint.yaw)
        self.footprints.append(footprint)
        self.boxes.append(footprint.bounds())
        self.outlines.append(footprint.footprint_polygon())


def _footprint(local_bounds: np.ndarray, yaw: float, offset: np.ndarray) -> Box:
    """A piece's own bounding box, turned by `yaw` and moved by `offset` with it."""
    return box_from_bounds(tuple(local_bounds[0]), tuple(local_bounds[1]), labels.EMPTY).moved(yaw, offset)


def _corners_xy(bounds: np.ndarray) -> np.ndarray:
    (x0, y0), (x1, y1) = bounds[0, :2], bounds[1, :2]
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def _turned(xy: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return xy @ np.array([[c, s], [-s, c]])


def _rectangle(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return _corners_xy(np.array([lo, hi]))


def _overlap(p: np.ndarray, q: np.ndarray, gap: float) -> bool:
    """Whether two convex counter-clockwise polygons come within `gap` of each other along each of
    their edge normals (the separating-axis test: False means they are at least `gap` apart)."""
    for polygon in (p, q):
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        on_p, on_q = p @ normals.T, q @ normals.T
        if np.any((on_p.max(axis=0) + gap <= on_q.min(axis=0)) | (on_q.max(axis=0) + gap <= on_p.min(axis=0))):
            return False
    return True


def _inside(room: Room, outline: np.ndarray) -> bool:
    """Whether a convex polygon lies inside the room's footprint, exactly: the footprint is simply
    connected, so it is enough that the outline is; and along an edge of the outline, being in the
    footprint's rectangles changes only where the edge crosses one of their sides."""
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    if any(x0 <= lo[0] and y0 <= lo[1] and hi[0] <= x1 and hi[1] <= y1 for x0, y0, x1, y1 in room.rects):
        return True  # within one of the rectangles: the common case, and a quick one
    xs = sorted({r[0] for r in room.rects} | {r[2] for r in room.rects})
    ys = sorted({r[1] for r in room.rects} | {r[3] for r in room.rects})
    points = []
    for a, b in zip(outline, np.roll(outline, -1, axis=0)):
        d = b - a
        ts = [0.0, 1.0]
        for axis, lines in ((0, xs), (1, ys)):
            if abs(d[axis]) > 1e-12:
                ts += [(v - a[axis]) / d[axis] for v in lines]
        ts = np.unique(np.clip(ts, 0.0, 1.0))
        points.append(a + np.concatenate([ts, 0.5 * (ts[1:] + ts[:-1])])[:, None] * d)
    return bool(room.contains_xy(np.concatenate(points)).all())
