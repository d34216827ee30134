"""Parametric furniture built from boxes and cylinders, with plausible sizes.

Each builder returns a `Piece` in its own frame: the back at y = 0 (the side that goes
against a wall), the front towards +y, centred on x = 0, standing on z = 0. Composite
pieces (a bed with night stands, a table with chairs) are assembled with `combine`.
Parts of one piece may touch but never cut deeply into parts of another label.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from scfusion_ti import labels
from sim_sensor.primitives import Cylinder, Primitive, box_from_bounds, bounds_of

Rng = np.random.Generator


@dataclass(frozen=True)
class Piece:
    name: str
    parts: tuple[Primitive, ...]
    against_wall: bool = True  # False: free-standing, placed in the open (a dining table)

    def bounds(self) -> np.ndarray:
        return bounds_of(self.parts)

    @property
    def height(self) -> float:
        return float(self.bounds()[1, 2])


def combine(name: str, placed: list[tuple[Piece, float, float, float]], against_wall: bool = True) -> Piece:
    """One piece from several, each (piece, x, y, yaw) in the new piece's frame."""
    parts: list[Primitive] = []
    for piece, x, y, yaw in placed:
        offset = np.array([x, y, 0.0])
        parts.extend(part.moved(yaw, offset) for part in piece.parts)
    return Piece(name, tuple(parts), against_wall)


def facing_yaw(direction: np.ndarray) -> float:
    """The yaw that turns a piece's front (+y) towards `direction` (xy)."""
    return math.atan2(-float(direction[0]), float(direction[1]))


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, label: int) -> Primitive:
    return box_from_bounds((x0, y0, z0), (x1, y1, z1), label)


def cyl(x: float, y: float, z0: float, z1: float, radius: float, label: int) -> Primitive:
    return Cylinder(center_xy=(x, y), z_min=z0, z_max=z1, radius=radius, label=label)


def _legs(rng: Rng, x0: float, x1: float, y0: float, y1: float, z1: float, label: int, size: float) -> list[Primitive]:
    """Four legs under a rectangle, inset by their own size; round or square at random."""
    return leg_set("round" if rng.random() < 0.5 else "square", x0, x1, y0, y1, z1, label, size)


LEG_KINDS = ("square", "round", "panel")


def leg_set(kind: str, x0: float, x1: float, y0: float, y1: float, z1: float, label: int, size: float) -> list[Primitive]:
    """What holds up a rectangle from the floor to z1: four square or round legs inset by their own
    size, or (`panel`) two solid side panels `size` thick along its depth."""
    assert kind in LEG_KINDS, f"unknown leg kind {kind!r}"
    if kind == "panel":
        return [box(x0, x0 + size, y0, y1, 0.0, z1, label), box(x1 - size, x1, y0, y1, 0.0, z1, label)]
    legs: list[Primitive] = []
    for x in (x0 + size, x1 - size):
        for y in (y0 + size, y1 - size):
            if kind == "round":
                legs.append(cyl(x, y, 0.0, z1, 0.6 * size, label))
            else:
                legs.append(box(x - 0.5 * size, x + 0.5 * size, y - 0.5 * size, y + 0.5 * size, 0.0, z1, label))
    return legs


# --- small objects on surfaces -----------------------------------------------------------------


def _small_item(rng: Rng, max_height: float) -> tuple[str, float, float, float]:
    """(kind, width, depth, height) of a random tabletop object."""
    kind = str(rng.choice(["book", "cup", "vase", "bowl", "box", "laptop", "bottle"]))
    sizes = {
        "book": (rng.uniform(0.15, 0.25), rng.uniform(0.2, 0.3), rng.uniform(0.03, 0.08)),
        "cup": (0.09, 0.09, rng.uniform(0.08, 0.12)),
        "vase": (rng.uniform(0.1, 0.18),) * 2 + (rng.uniform(0.2, 0.4),),
        "bowl": (rng.uniform(0.15, 0.25),) * 2 + (rng.uniform(0.06, 0.1),),
        "box": (rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.3), rng.uniform(0.06, 0.2)),
        "laptop": (0.34, 0.24, 0.025),
        "bottle": (0.08, 0.08, rng.uniform(0.2, 0.32)),
    }[kind]
    width, depth, height = (float(v) for v in sizes)
    return kind, width, depth, min(height, max_height)


def items_on(
    rng: Rng,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
    z: float,
    count: int,
    max_height: float = 0.4,
    occupied: list[tuple[float, float, float, float]] | None = None,
) -> list[Primitive]:
    """Up to `count` objects standing on the rectangle at height z, clear of each other and of
    the `occupied` rectangles (x0, y0, x1, y1)."""
    placed: list[tuple[float, float, float, float]] = list(occupied or [])
    items: list[Primitive] = []
    for _ in range(count * 6):
        if len(items) >= count:
            break
        kind, width, depth, height = _small_item(rng, max_height)
        if x1 - x0 < width + 0.06 or y1 - y0 < depth + 0.06:
            continue
        cx = float(rng.uniform(x0 + 0.03 + width / 2, x1 - 0.03 - width / 2))
        cy = float(rng.uniform(y0 + 0.03 + depth / 2, y1 - 0.03 - depth / 2))
        rect = (cx - width / 2, cy - depth / 2, cx + width / 2, cy + depth / 2)
        if any(_rects_overlap(rect, other, 0.03) for other in placed):
            continue
        placed.append(rect)
        if kind in ("cup", "vase", "bowl", "bottle"):
            items.append(cyl(cx, cy, z, z + height, width / 2, labels.OBJECTS))
        else:
            items.append(box(rect[0], rect[2], rect[1], rect[3], z, z + height, labels.OBJECTS))
    return items


def _rects_overlap(a: tuple[float, ...], b: tuple[float, ...], gap: float) -> bool:
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


# --- chairs, tables ------------------------------------------------------------------------------


def chair(rng: Rng, kind: str = "dining") -> Piece:
    """Seat, back and legs; `kind` is dining, office or armchair. Back at y = 0, seat towards +y."""
    c = labels.CHAIR
    if kind == "armchair":
        width, depth, seat = rng.uniform(0.7, 0.9), rng.uniform(0.7, 0.85), rng.uniform(0.4, 0.45)
        arm, back_t = rng.uniform(0.08, 0.15), rng.uniform(0.12, 0.2)
        top = seat + rng.uniform(0.35, 0.5)
        parts = [
            box(-width / 2, width / 2, 0, depth, 0.1, seat, c),
            box(-width / 2, width / 2, 0, back_t, seat, top, c),
            box(-width / 2, -width / 2 + arm, back_t, depth, seat, seat + 0.2, c),
            box(width / 2 - arm, width / 2, back_t, depth, seat, seat + 0.2, c),
            *_legs(rng, -width / 2, width / 2, 0, depth, 0.1, c, 0.05),
        ]
        return Piece("armchair", tuple(parts))
    width, depth = rng.uniform(0.42, 0.52), rng.uniform(0.42, 0.5)
    seat, thick = rng.uniform(0.43, 0.48), 0.05
    back_top = seat + rng.uniform(0.35, 0.5)
    parts = [
        box(-width / 2, width / 2, 0, depth, seat - thick, seat, c),
        box(-width / 2, width / 2, 0, 0.05, seat, back_top, c),
    ]
    if kind == "office":
        parts += [
            cyl(0.0, depth / 2, 0.0, 0.06, 0.28, c),
            cyl(0.0, depth / 2, 0.06, seat - thick, 0.03, c),
        ]
    else:
        parts += _legs(rng, -width / 2, width / 2, 0, depth, seat - thick, c, 0.04)
    return Piece(f"{kind} chair", tuple(parts))


def table(rng: Rng, kind: str = "dining", lamp: bool = False) -> Piece:
    """Top and legs; `kind` is dining, coffee, side or desk. Items (and maybe a lamp) stand on the top."""
    t = labels.TABLE
    sizes = {
        "dining": ((1.0, 1.8), (0.75, 1.0), (0.72, 0.77)),
        "coffee": ((0.8, 1.3), (0.45, 0.7), (0.38, 0.48)),
        "side": ((0.4, 0.6), (0.4, 0.6), (0.5, 0.65)),
        "desk": ((1.0, 1.6), (0.6, 0.75), (0.72, 0.76)),
    }[kind]
    width, depth, height = (float(rng.uniform(*r)) for r in sizes)
    top = float(rng.uniform(0.03, 0.05))
    parts: list[Primitive] = [box(-width / 2, width / 2, 0, depth, height - top, height, t)]
    if kind == "desk" and rng.random() < 0.5:  # side panels and a drawer unit instead of legs
        parts += [
            box(-width / 2, -width / 2 + 0.03, 0.02, depth - 0.02, 0, height - top, t),
            box(width / 2 - 0.03, width / 2, 0.02, depth - 0.02, 0, height - top, t),
            box(width / 2 - 0.45, width / 2 - 0.03, 0.02, depth - 0.05, height - top - 0.45, height - top, t),
        ]
    else:
        parts += _legs(rng, -width / 2, width / 2, 0, depth, height - top, t, float(rng.uniform(0.04, 0.07)))
    if kind == "coffee" and rng.random() < 0.5:  # a lower shelf
        parts.append(box(-width / 2 + 0.05, width / 2 - 0.05, 0.05, depth - 0.05, 0.1, 0.13, t))
    occupied: list[tuple[float, float, float, float]] = []
    if lamp:  # on the back right corner
        x, y = width / 2 - 0.17, 0.17
        parts += table_lamp(rng, x, y, height)
        occupied.append((x - 0.15, y - 0.15, x + 0.15, y + 0.15))
    count = {"dining": 4, "coffee": 3, "side": 2, "desk": 3}[kind]
    parts += items_on(rng, -width / 2, width / 2, 0, depth, height, int(rng.integers(1, count + 1)), occupied=occupied)
    return Piece(f"{kind} table", tuple(parts))


def round_table(rng: Rng) -> tuple[Piece, float]:
    """A pedestal table centred on the origin, and its radius."""
    t = labels.TABLE
    radius, height = float(rng.uniform(0.45, 0.6)), float(rng.uniform(0.72, 0.76))
    parts = [
        cyl(0, 0, height - 0.04, height, radius, t),
        cyl(0, 0, 0.03, height - 0.04, 0.05, t),
        cyl(0, 0, 0.0, 0.03, 0.3, t),
    ]
    half = radius / math.sqrt(2.0)
    parts += items_on(rng, -half, half, -half, half, height, int(rng.integers(1, 4)))
    return Piece("round table", tuple(parts), against_wall=False), radius


# --- beds, sofas ---------------------------------------------------------------------------------


def bed(rng: Rng) -> Piece:
    """Frame, mattress, headboard (at y = 0), maybe a footboard, pillows and a blanket."""
    b = labels.BED
    width = float(rng.uniform(0.9, 1.1) if rng.random() < 0.35 else rng.uniform(1.4, 1.8))
    length, frame_top = float(rng.uniform(1.95, 2.15)), float(rng.uniform(0.25, 0.35))
    head_t, head_h = float(rng.uniform(0.05, 0.1)), float(rng.uniform(0.9, 1.2))
    mattress_top = frame_top + float(rng.uniform(0.18, 0.25))
    parts: list[Primitive] = [
        box(-width / 2 - 0.02, width / 2 + 0.02, 0, head_t, 0, head_h, b),
        box(-width / 2, width / 2, head_t, length, 0, frame_top, b),
        box(-width / 2 + 0.02, width / 2 - 0.02, head_t + 0.02, length - 0.02, frame_top, mattress_top, b),
    ]
    if rng.random() < 0.4:
        parts.append(box(-width / 2 - 0.02, width / 2 + 0.02, length, length + 0.05, 0, frame_top + 0.25, b))
    if rng.random() < 0.6:  # a blanket over the lower part of the mattress
        parts.append(box(-width / 2 + 0.02, width / 2 - 0.02, length * 0.4, length - 0.02, mattress_top, mattress_top + 0.04, b))
    n_pillows = 1 if width < 1.2 else 2
    pillow_w = min(0.6, (width - 0.1) / n_pillows - 0.05)
    for i in range(n_pillows):
        cx = -width / 2 + (i + 0.5) * width / n_pillows
        y0 = head_t + 0.06
        parts.append(
            box(cx - pillow_w / 2, cx + pillow_w / 2, y0, y0 + float(rng.uniform(0.3, 0.4)),
                 mattress_top, mattress_top + float(rng.uniform(0.1, 0.15)), labels.OBJECTS)
        )
    return Piece("bed", tuple(parts))


def sofa(rng: Rng, seats: int | None = None) -> Piece:
    """Base, back (at y = 0), arms, short legs and a few cushions (objects)."""
    s = labels.SOFA
    seats = seats or int(rng.integers(2, 4))
    width = float(seats * rng.uniform(0.6, 0.75) + 0.3)
    depth, seat = float(rng.uniform(0.8, 0.95)), float(rng.uniform(0.4, 0.45))
    back_t, back_top = float(rng.uniform(0.15, 0.25)), float(rng.uniform(0.75, 0.9))
    arm_w, arm_top = float(rng.uniform(0.1, 0.2)), float(rng.uniform(0.55, 0.65))
    parts: list[Primitive] = [
        box(-width / 2, width / 2, 0, depth, 0.08, seat, s),
        box(-width / 2, width / 2, 0, back_t, seat, back_top, s),
        box(-width / 2, -width / 2 + arm_w, back_t, depth, seat, arm_top, s),
        box(width / 2 - arm_w, width / 2, back_t, depth, seat, arm_top, s),
        *_legs(rng, -width / 2, width / 2, 0, depth, 0.08, s, 0.05),
    ]
    inner = width - 2 * arm_w
    n_cushions = int(rng.integers(0, seats + 1))
    for i in range(n_cushions):
        cx = -inner / 2 + (i + 0.5) * inner / n_cushions
        half = min(0.2, inner / n_cushions / 2 - 0.03)
        parts.append(box(cx - half, cx + half, back_t, back_t + 0.13, seat, seat + 0.36, labels.OBJECTS))
    return Piece("sofa", tuple(parts))


# --- storage -------------------------------------------------------------------------------------


def cabinet(rng: Rng, kind: str = "cabinet") -> Piece:
    """A plinth, a body and a top slab (cabinet, dresser or night stand), with items on top."""
    f = labels.FURNITURE
    sizes = {
        "cabinet": ((0.6, 1.2), (0.4, 0.6), (0.7, 1.0)),
        "dresser": ((0.8, 1.4), (0.45, 0.55), (0.75, 1.05)),
        "night stand": ((0.4, 0.55), (0.35, 0.45), (0.45, 0.6)),
    }[kind]
    width, depth, height = (float(rng.uniform(*r)) for r in sizes)
    parts: list[Primitive] = [
        box(-width / 2 + 0.02, width / 2 - 0.02, 0, depth - 0.04, 0, 0.08, f),
        box(-width / 2, width / 2, 0, depth, 0.08, height - 0.03, f),
        box(-width / 2 - 0.01, width / 2 + 0.01, 0, depth + 0.02, height - 0.03, height, f),
    ]
    if kind == "night stand":
        parts += table_lamp(rng, 0.0, depth / 2, height)
    else:
        parts += items_on(rng, -width / 2, width / 2, 0, depth, height, int(rng.integers(0, 4)))
    return Piece(kind, tuple(parts))


def wardrobe(rng: Rng, max_height: float) -> Piece:
    f = labels.FURNITURE
    width, depth = float(rng.uniform(0.9, 2.0)), float(rng.uniform(0.55, 0.65))
    height = float(min(rng.uniform(1.9, 2.2), max_height))
    parts = [
        box(-width / 2 + 0.02, width / 2 - 0.02, 0, depth - 0.04, 0, 0.08, f),
        box(-width / 2, width / 2, 0, depth, 0.08, height, f),
    ]
    for x in np.linspace(-width / 2, width / 2, int(math.ceil(width / 0.5)) + 1)[1:-1]:  # door handles
        parts.append(box(x - 0.03, x - 0.01, depth, depth + 0.025, height * 0.45, height * 0.55, f))
    return Piece("wardrobe", tuple(parts))


def bookshelf(rng: Rng, max_height: float) -> Piece:
    """Side panels, top, bottom, back and shelves (furniture) holding rows of books (objects)."""
    f = labels.FURNITURE
    width, depth = float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.28, 0.4))
    height = float(min(rng.uniform(1.2, 2.0), max_height))
    board = 0.025
    parts: list[Primitive] = [
        box(-width / 2, -width / 2 + board, 0, depth, 0, height, f),
        box(width / 2 - board, width / 2, 0, depth, 0, height, f),
        box(-width / 2 + board, width / 2 - board, 0, 0.015, 0, height, f),
        box(-width / 2 + board, width / 2 - board, 0, depth, 0, 0.06, f),
        box(-width / 2 + board, width / 2 - board, 0, depth, height - board, height, f),
    ]
    n_gaps = max(2, int(round((height - 0.06) / 0.36)))
    levels = np.linspace(0.06, height - board, n_gaps + 1)
    for z in levels[1:-1]:
        parts.append(box(-width / 2 + board, width / 2 - board, 0.015, depth, z - board, z, f))
    for z0, z1 in zip(levels[:-1], levels[1:]):
        parts += book_rows(rng, -width / 2 + board, width / 2 - board, 0.015, depth, z0, z1 - board - z0 - 0.02)
    return Piece("bookshelf", tuple(parts))


def book_rows(rng: Rng, x0: float, x1: float, y0: float, y1: float, z: float, clear: float) -> list[Primitive]:
    """Blocks of upright books along a shelf, with gaps between them."""
    rows: list[Primitive] = []
    x = x0 + float(rng.uniform(0.0, 0.1))
    while x < x1 - 0.1:
        length = float(min(rng.uniform(0.1, 0.45), x1 - x))
        if rng.random() < 0.75 and clear > 0.1:
            height = float(min(rng.uniform(0.16, 0.3), clear))
            depth = float(min(rng.uniform(0.15, 0.25), y1 - y0 - 0.01))
            rows.append(box(x, x + length, y0 + 0.005, y0 + 0.005 + depth, z, z + height, labels.OBJECTS))
        x += length + float(rng.uniform(0.02, 0.15))
    return rows


def kitchen_counter(rng: Rng, max_width: float, max_height: float) -> Piece:
    """Base cabinets with a worktop, wall cabinets above, items on the worktop, maybe a fridge."""
    f = labels.FURNITURE
    width = float(min(rng.uniform(1.5, 3.0), max_width))
    top, depth = 0.9, 0.6
    parts: list[Primitive] = [
        box(-width / 2, width / 2, 0, depth - 0.06, 0, 0.1, f),
        box(-width / 2, width / 2, 0, depth, 0.1, top - 0.04, f),
        box(-width / 2, width / 2, 0, depth + 0.02, top - 0.04, top, f),
    ]
    upper_top = min(1.45 + float(rng.uniform(0.6, 0.75)), max_height - 0.05)
    if upper_top > 1.9:
        parts.append(box(-width / 2, width / 2, 0, 0.35, 1.45, upper_top, f))
    parts += items_on(rng, -width / 2, width / 2, 0.38, depth, top, int(rng.integers(1, 4)), max_height=0.45)
    if rng.random() < 0.5 and width + 0.75 <= max_width:
        fridge_h = min(float(rng.uniform(1.7, 1.95)), max_height - 0.05)
        parts.append(box(width / 2 + 0.03, width / 2 + 0.73, 0, 0.66, 0, fridge_h, f))
    return Piece("kitchen counter", tuple(parts))


# --- tv, lamps, small things ---------------------------------------------------------------------


def tv_unit(rng: Rng) -> Piece:
    """A tv on a stand on a low cabinet, or hung on the wall above it (or alone)."""
    tv, f = labels.TV, labels.FURNITURE
    screen_w = float(rng.uniform(0.8, 1.4))
    screen_h, screen_d = screen_w * 0.58, float(rng.uniform(0.05, 0.08))
    style = str(rng.choice(["stand", "wall", "wall alone"], p=[0.55, 0.3, 0.15]))
    parts: list[Primitive] = []
    cab_top = 0.0
    if style != "wall alone":
        cab_w = float(max(screen_w + 0.1, rng.uniform(1.2, 1.8)))
        cab_d, cab_top = float(rng.uniform(0.4, 0.5)), float(rng.uniform(0.4, 0.6))
        parts += [
            box(-cab_w / 2, cab_w / 2, 0, cab_d, 0.05, cab_top, f),
            *_legs(rng, -cab_w / 2, cab_w / 2, 0, cab_d, 0.05, f, 0.04),
        ]
    if style == "stand":
        y = 0.5 * cab_d
        bottom = cab_top + 0.1
        parts += [
            box(-0.18, 0.18, y - 0.12, y + 0.12, cab_top, cab_top + 0.02, tv),
            box(-0.04, 0.04, y - 0.02, y + 0.02, cab_top + 0.02, bottom, tv),
            box(-screen_w / 2, screen_w / 2, y - screen_d / 2, y + screen_d / 2, bottom, bottom + screen_h, tv),
        ]
        free = cab_w / 2 - 0.2
        parts += items_on(rng, screen_w / 2 + 0.02, cab_w / 2, 0, cab_d, cab_top, 1) if free > screen_w / 2 else []
    else:
        bottom = max(cab_top + 0.2, float(rng.uniform(0.9, 1.2)))
        parts.append(box(-screen_w / 2, screen_w / 2, 0.02, 0.02 + screen_d, bottom, bottom + screen_h, tv))
    return Piece("tv", tuple(parts))


def table_lamp(rng: Rng, x: float, y: float, z: float) -> list[Primitive]:
    o = labels.OBJECTS
    stem = z + float(rng.uniform(0.2, 0.3))
    shade_r = float(rng.uniform(0.1, 0.14))
    return [
        cyl(x, y, z, z + 0.03, 0.07, o),
        cyl(x, y, z + 0.03, stem, 0.012, o),
        cyl(x, y, stem, stem + float(rng.uniform(0.15, 0.2)), shade_r, o),
    ]


def floor_lamp(rng: Rng) -> Piece:
    o = labels.OBJECTS
    shade_r = float(rng.uniform(0.15, 0.25))
    pole_top = float(rng.uniform(1.3, 1.55))
    parts = (
        cyl(0, shade_r, 0.0, 0.03, 0.15, o),
        cyl(0, shade_r, 0.03, pole_top, 0.015, o),
        cyl(0, shade_r, pole_top, pole_top + float(rng.uniform(0.25, 0.35)), shade_r, o),
    )
    return Piece("floor lamp", parts)


def plant(rng: Rng) -> Piece:
    o = labels.OBJECTS
    pot_r, pot_h = float(rng.uniform(0.12, 0.2)), float(rng.uniform(0.25, 0.4))
    leaves_r = pot_r * float(rng.uniform(1.3, 1.8))
    parts = (
        cyl(0, leaves_r, 0.0, pot_h, pot_r, o),
        cyl(0, leaves_r, pot_h, pot_h + float(rng.uniform(0.4, 0.8)), leaves_r, o),
    )
    return Piece("plant", parts)


def box_stack(rng: Rng) -> Piece:
    """One to three cardboard boxes, smaller ones on top."""
    o = labels.OBJECTS
    parts: list[Primitive] = []
    width, depth, z = float(rng.uniform(0.35, 0.6)), float(rng.uniform(0.3, 0.5)), 0.0
    for _ in range(int(rng.integers(1, 4))):
        height = float(rng.uniform(0.2, 0.45))
        parts.append(box(-width / 2, width / 2, 0, depth, z, z + height, o))
        z += height
        width, depth = width * float(rng.uniform(0.7, 0.95)), depth * float(rng.uniform(0.7, 0.95))
    return Piece("boxes", tuple(parts))


def trash_bin(rng: Rng) -> Piece:
    radius = float(rng.uniform(0.12, 0.18))
    return Piece("bin", (cyl(0, radius, 0.0, float(rng.uniform(0.3, 0.45)), radius, labels.OBJECTS),))


# --- groups --------------------------------------------------------------------------------------


def bed_group(rng: Rng) -> Piece:
    """A bed with zero, one or two night stands beside its headboard."""
    the_bed = bed(rng)
    half_width = float(the_bed.bounds()[1, 0])
    placed = [(the_bed, 0.0, 0.0, 0.0)]
    for side in (-1, 1):
        if rng.random() < 0.65:
            stand = cabinet(rng, "night stand")
            stand_half = float(stand.bounds()[1, 0])
            placed.append((stand, side * (half_width + 0.05 + stand_half), 0.0, 0.0))
    return combine("bed", placed)


def sofa_group(rng: Rng) -> Piece:
    """A sofa, often with a coffee table in front of it."""
    the_sofa = sofa(rng)
    placed = [(the_sofa, 0.0, 0.0, 0.0)]
    if rng.random() < 0.75:
        depth = float(the_sofa.bounds()[1, 1])
        placed.append((table(rng, "coffee"), 0.0, depth + float(rng.uniform(0.35, 0.5)), 0.0))
    return combine("sofa", placed)


def desk_group(rng: Rng) -> Piece:
    """A desk against the wall with a chair in front of it, facing the wall."""
    desk = table(rng, "desk", lamp=rng.random() < 0.5)
    the_chair = chair(rng, "office" if rng.random() < 0.6 else "dining")
    desk_depth = float(desk.bounds()[1, 1])
    chair_depth = float(the_chair.bounds()[1, 1])
    y = desk_depth + float(rng.uniform(0.08, 0.3)) + chair_depth
    placed = [(desk, 0.0, 0.0, 0.0), (the_chair, float(rng.uniform(-0.2, 0.2)), y, math.pi)]
    return combine("desk", placed)


def dining_group(rng: Rng) -> Piece:
    """A rectangular or round table with two to six chairs around it, centred on the origin."""
    placed: list[tuple[Piece, float, float, float]] = []
    if rng.random() < 0.3:
        top, radius = round_table(rng)
        placed.append((top, 0.0, 0.0, 0.0))
        n_chairs = int(rng.integers(2, 5 if radius < 0.55 else 6))
        start = float(rng.uniform(0, 2 * math.pi))
        for k in range(n_chairs):
            angle = start + 2 * math.pi * k / n_chairs
            outward = np.array([math.cos(angle), math.sin(angle)])
            placed.append(chair_facing(rng, outward * radius, -outward))
    else:
        top = table(rng, "dining")
        lo, hi = top.bounds()[0], top.bounds()[1]
        width, depth = float(hi[0] - lo[0]), float(hi[1])
        placed.append((top, 0.0, -depth / 2, 0.0))
        per_side = max(1, min(3, int((width - 0.1) // 0.6)))
        for side in (-1, 1):
            for k in range(per_side):
                if rng.random() < 0.85:
                    x = -width / 2 + (k + 0.5) * width / per_side
                    placed.append(chair_facing(rng, np.array([x, side * depth / 2]), np.array([0.0, -side])))
        for side in (-1, 1):
            if rng.random() < 0.3 and depth > 0.8:
                placed.append(chair_facing(rng, np.array([side * width / 2, 0.0]), np.array([-side, 0.0])))
    return combine("dining table", placed, against_wall=False)


def chair_facing(
    rng: Rng, edge_point: np.ndarray, towards: np.ndarray, make: Callable[[Rng], Piece] | None = None
) -> tuple[Piece, float, float, float]:
    """A chair (a dining chair, or what `make` builds) pulled out a little from the table edge at
    `edge_point`, its seat facing `towards`."""
    the_chair = chair(rng, "dining") if make is None else make(rng)
    depth = float(the_chair.bounds()[1, 1])
    jitter = float(rng.uniform(-0.12, 0.12))
    origin = edge_point - towards * (float(rng.uniform(0.08, 0.25)) + depth)
    return the_chair, float(origin[0]), float(origin[1]), facing_yaw(towards) + jitter
