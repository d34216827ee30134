"""Room shells from a seed: a rectangular, L- or (family rooms only) U-shaped footprint, solid floor,
ceiling and walls, windows (recessed pane and frame) and doors (a recessed or protruding panel with a
casing). Basic rooms (generator v1): `make_basic_room`; family rooms (v2, families.py): `make_family_room`.

World frame: z up, floor surface at z = 0, the interior footprint's bounding box starts at (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scfusion_ti import labels
from sim_sensor.families import Family, pick
from sim_sensor.primitives import Box, Primitive, box_from_bounds

CORNER_MARGIN = 0.3  # openings keep this far (plus the wall thickness) from a wall's ends
DOUBLE_DOOR = 1.1  # doors wider than this (family rooms only) have two leaves, split by a stile


@dataclass(frozen=True)
class Opening:
    """A window or a door in one wall, in that wall's coordinates.

    u0, u1: along the wall from its start vertex (m); z0, z1: heights above the floor.
    depth: windows: the pane's distance behind the wall's inner face; doors: the panel's
    (positive: recessed, negative: protruding into the room).
    frame: width of the window frame or the door casing.
    """

    kind: str  # "window" or "door"
    edge: int
    u0: float
    u1: float
    z0: float
    z1: float
    depth: float
    frame: float


@dataclass(frozen=True)
class Room:
    polygon: tuple[tuple[float, float], ...]  # interior footprint, counter-clockwise
    rects: tuple[tuple[float, float, float, float], ...]  # the same footprint as a union of (x0, y0, x1, y1)
    height: float
    wall_thickness: float
    floor_thickness: float
    ceiling_thickness: float
    openings: tuple[Opening, ...]

    @property
    def shape(self) -> str:
        return {4: "rectangle", 6: "L"}.get(len(self.polygon), "U")

    def edge(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Start vertex and unit direction of wall `index` (the interior is on its left)."""
        start = np.asarray(self.polygon[index], dtype=np.float64)
        end = np.asarray(self.polygon[(index + 1) % len(self.polygon)], dtype=np.float64)
        return start, (end - start) / np.linalg.norm(end - start)

    def edge_length(self, index: int) -> float:
        start = np.asarray(self.polygon[index])
        end = np.asarray(self.polygon[(index + 1) % len(self.polygon)])
        return float(np.linalg.norm(end - start))

    def inward_normal(self, index: int) -> np.ndarray:
        _, direction = self.edge(index)
        return np.array([-direction[1], direction[0]])

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        """Which (N, 2) points lie inside the interior footprint."""
        xy = np.atleast_2d(xy)
        inside = np.zeros(len(xy), dtype=bool)
        for x0, y0, x1, y1 in self.rects:
            inside |= (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        return inside

    def contains_rect(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether the axis-aligned rectangle [lo, hi] lies inside the footprint (exactly)."""
        xs = sorted({lo[0], hi[0], *[r[0] for r in self.rects], *[r[2] for r in self.rects]})
        ys = sorted({lo[1], hi[1], *[r[1] for r in self.rects], *[r[3] for r in self.rects]})
        xs = [x for x in xs if lo[0] <= x <= hi[0]]
        ys = [y for y in ys if lo[1] <= y <= hi[1]]
        centres = np.array(
            [[0.5 * (a + b), 0.5 * (c + d)] for a, b in zip(xs, xs[1:]) for c, d in zip(ys, ys[1:])]
        )
        return len(centres) > 0 and bool(self.contains_xy(centres).all())

    @property
    def floor_area(self) -> float:
        return float(sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.rects))

    @property
    def extent_xy(self) -> np.ndarray:
        """Interior bounding box [[xmin, ymin], [xmax, ymax]]."""
        points = np.asarray(self.polygon)
        return np.stack([points.min(axis=0), points.max(axis=0)])

    def centroid_xy(self) -> np.ndarray:
        areas = np.array([(x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.rects])
        centres = np.array([[0.5 * (x0 + x1), 0.5 * (y0 + y1)] for x0, y0, x1, y1 in self.rects])
        return (centres * areas[:, None]).sum(axis=0) / areas.sum()

    def to_json(self) -> dict:
        return {
            "shape": self.shape,
            "polygon": [list(p) for p in self.polygon],
            "height": self.height,
            "wall_thickness": self.wall_thickness,
            "floor_thickness": self.floor_thickness,
            "ceiling_thickness": self.ceiling_thickness,
            "openings": [vars(o) for o in self.openings],
        }


def make_basic_room(rng: np.random.Generator) -> Room:
    """A random basic (v1) room shell: footprint, height, thicknesses, a door or two, one to three windows."""
    polygon, rects = _footprint(rng)
    height = float(rng.uniform(2.4, 3.0))
    wall = float(rng.uniform(0.1, 0.3))
    room = Room(
        polygon=polygon,
        rects=rects,
        height=height,
        wall_thickness=wall,
        floor_thickness=float(rng.uniform(0.1, 0.3)),
        ceiling_thickness=float(rng.uniform(0.1, 0.3)),
        openings=(),
    )
    openings: list[Opening] = []
    for _ in range(1 if rng.random() < 0.8 else 2):
        _try_add_opening(room, openings, _door_template(rng, room), rng)
    for _ in range(int(rng.integers(1, 4))):
        _try_add_opening(room, openings, _window_template(rng, room), rng)
    if not any(o.kind == "window" for o in openings):  # every room gets a window
        for _ in range(50):
            if _try_add_opening(room, openings, _window_template(rng, room, narrow=True), rng):
                break
    return Room(**{**vars(room), "openings": tuple(openings)})


def _footprint(rng: np.random.Generator) -> tuple[tuple[tuple[float, float], ...], tuple]:
    if rng.random() < 0.65:
        width, depth = (float(v) for v in rng.uniform(3.0, 8.0, size=2))
        polygon = ((0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth))
        return polygon, ((0.0, 0.0, width, depth),)
    # L-shape: a rectangle with one corner cut away; both arms at least 2.2 m wide.
    width, depth = (float(v) for v in rng.uniform(4.5, 8.0, size=2))
    cut_x = float(rng.uniform(1.5, width - 2.2))
    cut_y = float(rng.uniform(1.5, depth - 2.2))
    keep_x, keep_y = width - cut_x, depth - cut_y
    # Canonical: the corner at (width, depth) is cut away.
    polygon = [(0.0, 0.0), (width, 0.0), (width, keep_y), (keep_x, keep_y), (keep_x, depth), (0.0, depth)]
    rects = [(0.0, 0.0, width, keep_y), (0.0, keep_y, keep_x, depth)]
    flip_x, flip_y = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
    if flip_x:
        polygon = [(width - x, y) for x, y in polygon][::-1]
        rects = [(width - x1, y0, width - x0, y1) for x0, y0, x1, y1 in rects]
    if flip_y:
        polygon = [(x, depth - y) for x, y in polygon][::-1]
        rects = [(x0, depth - y1, x1, depth - y0) for x0, y0, x1, y1 in rects]
    return tuple(polygon), tuple(rects)


def _door_template(
    rng: np.random.Generator,
    room: Room,
    widths: tuple[float, float] = (0.8, 1.0),
    heights: tuple[float, float] = (2.0, 2.15),
    frames: tuple[float, float] = (0.05, 0.09),
    headroom: float = 0.2,
) -> Opening:
    """A door not yet on a wall (the defaults are the basic rooms' ranges)."""
    width = float(rng.uniform(*widths))
    recessed = rng.random() < 0.6
    return Opening(
        kind="door",
        edge=-1,
        u0=0.0,
        u1=width,
        z0=0.0,
        z1=float(min(rng.uniform(*heights), room.height - headroom)),
        depth=float(rng.uniform(0.02, 0.05) if recessed else -rng.uniform(0.01, 0.03)),
        frame=float(rng.uniform(*frames)),
    )


def _window_template(
    rng: np.random.Generator,
    room: Room,
    narrow: bool = False,
    widths: tuple[float, float] = (0.6, 2.0),
    sills: tuple[float, float] = (0.6, 1.0),
    tall: tuple[float, float] = (0.8, 1.6),
    headroom: float = 0.2,
) -> Opening:
    """A window not yet on a wall (the defaults are the basic rooms' ranges); the sill stays low enough to
    leave a window at least 0.35 m tall under a low ceiling."""
    width = float(rng.uniform(0.5, 0.9) if narrow else rng.uniform(*widths))
    sill = float(min(rng.uniform(*sills), room.height - headroom - 0.35))
    top = float(min(sill + rng.uniform(*tall), room.height - headroom))
    return Opening(
        kind="window",
        edge=-1,
        u0=0.0,
        u1=width,
        z0=sill,
        z1=top,
        depth=float(room.wall_thickness * rng.uniform(0.35, 0.65)),
        frame=float(rng.uniform(0.04, 0.08)),
    )


def _try_add_opening(room: Room, openings: list[Opening], template: Opening, rng: np.random.Generator) -> bool:
    """Put `template` on a random wall where it fits, keeping 0.3 m from corners and other openings."""
    width = template.u1 - template.u0
    margin = CORNER_MARGIN + room.wall_thickness + template.frame
    for _ in range(30):
        edge = int(rng.integers(len(room.polygon)))
        length = room.edge_length(edge)
        if length - 2 * margin < width:
            continue
        u0 = float(rng.uniform(margin, length - margin - width))
        candidate = Opening(**{**vars(template), "edge": edge, "u0": u0, "u1": u0 + width})
        if all(not _too_close(candidate, other) for other in openings):
            openings.append(candidate)
            return True
    return False


def _too_close(a: Opening, b: Opening) -> bool:
    gap = 0.3 + a.frame + b.frame
    return a.edge == b.edge and a.u0 < b.u1 + gap and b.u0 < a.u1 + gap


# --- family shells (generator v2; the basic ones above are left exactly as they were) ----------

MIN_ARM = 2.0  # the arms of family rooms' L- and U-shaped footprints are at least this wide, to walk through


def make_family_room(rng: np.random.Generator, family: Family) -> Room:
    """A random family (v2) shell in `family`'s style: a rectangular, L- or U-shaped footprint, a ceiling
    2.2-3.5 m high, one to three doors (some double), windows of varied width and sill height."""
    polygon, rects = _family_footprint(rng, family)
    room = Room(
        polygon=polygon,
        rects=rects,
        height=float(rng.uniform(*family.height)),
        wall_thickness=float(rng.uniform(0.08, 0.35)),
        floor_thickness=float(rng.uniform(0.1, 0.3)),
        ceiling_thickness=float(rng.uniform(0.1, 0.3)),
        openings=(),
    )
    openings: list[Opening] = []
    doors = 1 + int(rng.random() < 0.3) + int(room.floor_area > 40.0 and rng.random() < 0.4)
    for _ in range(doors):
        double = rng.random() < 0.2
        door = _door_template(rng, room, (1.2, 1.6) if double else (0.7, 1.0), (1.95, 2.3), (0.04, 0.12), 0.15)
        _try_add_opening(room, openings, door, rng)
    for _ in range(int(rng.integers(family.windows[0], family.windows[1] + 1))):
        window = _window_template(rng, room, False, family.window_width, family.sill, (0.35, 2.2), 0.15)
        _try_add_opening(room, openings, window, rng)
    # Every room gets a door and a window: narrow ones where the wide ones found no wall.
    fallbacks = {
        "door": lambda: _door_template(rng, room, widths=(0.7, 0.8)),
        "window": lambda: _window_template(rng, room, narrow=True),
    }
    for kind, template in fallbacks.items():
        for _ in range(50):
            if any(o.kind == kind for o in openings):
                break
            _try_add_opening(room, openings, template(), rng)
    return Room(**{**vars(room), "openings": tuple(openings)})


def _family_footprint(rng: np.random.Generator, family: Family) -> tuple[tuple[tuple[float, float], ...], tuple]:
    """A rectangle, an L (one corner cut away) or a U (a notch cut into one side), turned and
    mirrored at random; every arm at least MIN_ARM wide."""
    shape = pick(rng, family.footprints)
    lo, hi = family.side
    if shape == "rectangle":
        width, depth = (float(v) for v in rng.uniform(lo, hi, size=2))
        polygon = [(0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth)]
        rects = [(0.0, 0.0, width, depth)]
    elif shape == "L":
        width, depth = (float(v) for v in rng.uniform(max(lo, MIN_ARM + 1.4), max(hi, MIN_ARM + 2.0), size=2))
        keep_x, keep_y = (float(rng.uniform(MIN_ARM, side - 1.2)) for side in (width, depth))
        polygon = [(0.0, 0.0), (width, 0.0), (width, keep_y), (keep_x, keep_y), (keep_x, depth), (0.0, depth)]
        rects = [(0.0, 0.0, width, keep_y), (0.0, keep_y, keep_x, depth)]
    else:  # U: the notch is cut into the top side, between two arms
        width = float(rng.uniform(max(lo, 2 * MIN_ARM + 1.2), max(hi, 2 * MIN_ARM + 2.0)))
        depth = float(rng.uniform(max(lo, MIN_ARM + 1.4), max(hi, MIN_ARM + 2.0)))
        notch = float(rng.uniform(1.0, min(3.5, width - 2 * MIN_ARM)))
        x0 = float(rng.uniform(MIN_ARM, width - MIN_ARM - notch))
        x1, base = x0 + notch, float(rng.uniform(MIN_ARM, depth - 1.0))
        polygon = [(0.0, 0.0), (width, 0.0), (width, depth), (x1, depth), (x1, base), (x0, base), (x0, depth), (0.0, depth)]
        rects = [(0.0, 0.0, width, base), (0.0, base, x0, depth), (x1, base, width, depth)]
    return _oriented(polygon, rects, width, depth, rng)


def _oriented(polygon: list, rects: list, width: float, depth: float, rng: np.random.Generator) -> tuple[tuple, tuple]:
    """The footprint mirrored in x and y and transposed at random (all eight turns and mirror
    images of the rectangle it fills), the polygon kept counter-clockwise."""
    flip_x, flip_y, swap = (bool(rng.random() < 0.5) for _ in range(3))

    def moved(x: float, y: float) -> tuple[float, float]:
        x, y = (width - x if flip_x else x), (depth - y if flip_y else y)
        return (y, x) if swap else (x, y)

    points = [moved(x, y) for x, y in polygon]
    if flip_x ^ flip_y ^ swap:  # an odd number of mirrorings reverses the winding
        points = points[::-1]
    boxes = []
    for x0, y0, x1, y1 in rects:
        (ax, ay), (bx, by) = moved(x0, y0), moved(x1, y1)
        boxes.append((min(ax, bx), min(ay, by), max(ax, bx), max(ay, by)))
    return tuple(points), tuple(boxes)


# --- solids ----------------------------------------------------------------------------------


def shell_primitives(room: Room) -> list[Primitive]:
    """Floor and ceiling slabs, the walls with their openings cut out, window panes and frames,
    door panels and casings."""
    solids: list[Primitive] = []
    t = room.wall_thickness
    for x0, y0, x1, y1 in room.rects:
        # The slabs cover the footprint grown by the wall thickness, so that corners close.
        solids.append(box_from_bounds((x0 - t, y0 - t, -room.floor_thickness), (x1 + t, y1 + t, 0.0), labels.FLOOR))
        solids.append(
            box_from_bounds((x0 - t, y0 - t, room.height), (x1 + t, y1 + t, room.height + room.ceiling_thickness), labels.CEILING)
        )
    for edge in range(len(room.polygon)):
        solids.extend(_wall(room, edge))
    return solids


def _wall_box(room: Room, edge: int, u: tuple[float, float], w: tuple[float, float], z: tuple[float, float], label: int) -> Box:
    """A box in wall coordinates: u along the wall, w outward from its inner face, z up."""
    start, direction = room.edge(edge)
    outward = -room.inward_normal(edge)
    center_xy = start + direction * 0.5 * (u[0] + u[1]) + outward * 0.5 * (w[0] + w[1])
    return Box(
        center=(float(center_xy[0]), float(center_xy[1]), 0.5 * (z[0] + z[1])),
        half_size=(0.5 * (u[1] - u[0]), 0.5 * (w[1] - w[0]), 0.5 * (z[1] - z[0])),
        label=label,
        yaw=math.atan2(direction[1], direction[0]),
    )


def is_convex(room: Room, vertex: int) -> bool:
    n = len(room.polygon)
    a, b, c = (np.asarray(room.polygon[(vertex + k) % n]) for k in (-1, 0, 1))
    return float(np.cross(b - a, c - b)) > 0


def _wall(room: Room, edge: int) -> list[Primitive]:
    t, height, length = room.wall_thickness, room.height, room.edge_length(edge)
    n = len(room.polygon)
    # Grow the wall by its thickness at convex corners so they close; never at the L's
    # inner corner, where growing would cut into the room.
    u_start = -t if is_convex(room, edge) else 0.0
    u_end = length + t if is_convex(room, (edge + 1) % n) else length
    openings = sorted((o for o in room.openings if o.edge == edge), key=lambda o: o.u0)
    solids: list[Primitive] = []
    cursor = u_start
    for opening in openings:
        solids.append(_wall_box(room, edge, (cursor, opening.u0), (0.0, t), (0.0, height), labels.WALL))
        if opening.z0 > 0:
            solids.append(_wall_box(room, edge, (opening.u0, opening.u1), (0.0, t), (0.0, opening.z0), labels.WALL))
        solids.append(_wall_box(room, edge, (opening.u0, opening.u1), (0.0, t), (opening.z1, height), labels.WALL))
        solids.extend(_window_solids(room, opening) if opening.kind == "window" else _door_solids(room, opening))
        cursor = opening.u1
    solids.append(_wall_box(room, edge, (cursor, u_end), (0.0, t), (0.0, height), labels.WALL))
    return solids


def _window_solids(room: Room, o: Opening) -> list[Primitive]:
    """A pane recessed `o.depth` into the wall, a frame around it, and a sill board in the room."""
    e, f, win = o.edge, o.frame, labels.WINDOW
    pane = (o.depth - 0.01, o.depth + 0.01)
    frame_w = (o.depth - 0.03, o.depth + 0.03)
    parts = [
        _wall_box(room, e, (o.u0, o.u1), pane, (o.z0, o.z1), win),
        _wall_box(room, e, (o.u0, o.u0 + f), frame_w, (o.z0, o.z1), win),
        _wall_box(room, e, (o.u1 - f, o.u1), frame_w, (o.z0, o.z1), win),
        _wall_box(room, e, (o.u0 + f, o.u1 - f), frame_w, (o.z0, o.z0 + f), win),
        _wall_box(room, e, (o.u0 + f, o.u1 - f), frame_w, (o.z1 - f, o.z1), win),
    ]
    if o.u1 - o.u0 > 1.2:  # a mullion splits wide windows
        mid = 0.5 * (o.u0 + o.u1)
        parts.append(_wall_box(room, e, (mid - 0.5 * f, mid + 0.5 * f), frame_w, (o.z0 + f, o.z1 - f), win))
    sill_out = 0.04
    parts.append(_wall_box(room, e, (o.u0 - 0.05, o.u1 + 0.05), (-sill_out, frame_w[0]), (o.z0 - 0.03, o.z0), win))
    return parts


def _door_solids(room: Room, o: Opening) -> list[Primitive]:
    """A closed door: a panel filling the opening from `o.depth` to the wall's outer face, and a
    casing; a double door (wider than DOUBLE_DOOR, family rooms only) also has a stile between its leaves."""
    e, t, f, wall = o.edge, room.wall_thickness, o.frame, labels.WALL
    casing = (-0.015, 0.0)
    parts = [
        _wall_box(room, e, (o.u0, o.u1), (o.depth, t), (0.0, o.z1), wall),
        _wall_box(room, e, (o.u0 - f, o.u0), casing, (0.0, o.z1 + f), wall),
        _wall_box(room, e, (o.u1, o.u1 + f), casing, (0.0, o.z1 + f), wall),
        _wall_box(room, e, (o.u0, o.u1), casing, (o.z1, o.z1 + f), wall),
    ]
    if o.u1 - o.u0 > DOUBLE_DOOR:
        mid = 0.5 * (o.u0 + o.u1)
        parts.append(_wall_box(room, e, (mid - 0.02, mid + 0.02), (min(o.depth, 0.0) - 0.015, o.depth), (0.0, o.z1), wall))
    return parts


def opening_zone(room: Room, opening: Opening, depth: float, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned floor rectangle in front of an opening: `pad` wider on each side, `depth` deep."""
    start, direction = room.edge(opening.edge)
    inward = room.inward_normal(opening.edge)
    corners = np.array(
        [
            start + direction * u + inward * w
            for u in (opening.u0 - opening.frame - pad, opening.u1 + opening.frame + pad)
            for w in (0.0, depth)
        ]
    )
    return corners.min(axis=0), corners.max(axis=0)
