"""The family rooms' furniture (generator v2): more kinds of each class, proportions sampled
widely, parts in a family's style.

The builders follow furniture.py's conventions (a piece in its own frame: back at y = 0, front
towards +y, centred on x = 0, standing on z = 0; composites through `combine`) and reuse its
parts and helpers. The basic rooms' builders (furniture.py) are left exactly as they were, so
basic (v1) rooms do not change.
"""

from __future__ import annotations

import math

import numpy as np

from scfusion_ti import labels
from sim_sensor import furniture as fu
from sim_sensor.families import Family, pick
from sim_sensor.furniture import Piece, book_rows, box, chair_facing, combine, cyl, items_on, leg_set, table_lamp
from sim_sensor.primitives import Box, Oval, Primitive

Rng = np.random.Generator
FRONT = 0.015  # door and drawer fronts stand this far proud of a carcass
SEAM = 0.004  # the gap between two fronts


def _u(rng: Rng, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _supports(rng: Rng, family: Family, x0: float, x1: float, y0: float, y1: float, z1: float, label: int) -> list[Primitive]:
    """What a carcass stands on from the floor to z1: legs in the family's style, or a plinth."""
    kind = pick(rng, family.legs)
    if kind == "panel":  # carcasses on panels stand on a recessed plinth instead
        return [box(x0 + 0.02, x1 - 0.02, y0, y1 - 0.03, 0.0, z1, label)]
    return leg_set(kind, x0, x1, y0, y1, z1, label, _u(rng, 0.03, 0.06))


def _fronts(x0: float, x1: float, z0: float, z1: float, columns: int, rows: int, y: float, label: int) -> list[Primitive]:
    """A grid of door or drawer fronts on a carcass face at y, each with a small handle."""
    parts: list[Primitive] = []
    xs, zs = np.linspace(x0, x1, columns + 1), np.linspace(z0, z1, rows + 1)
    for a, b in zip(xs, xs[1:]):
        for c, d in zip(zs, zs[1:]):
            parts.append(box(a + SEAM, b - SEAM, y, y + FRONT, c + SEAM, d - SEAM, label))
            x, z = 0.5 * (a + b), (0.5 * (c + d) if rows > 1 else c + 0.6 * (d - c))  # doors: handles at hand height
            parts.append(box(x - 0.04, x + 0.04, y + FRONT, y + FRONT + 0.02, z - 0.01, z + 0.01, label))
    return parts


# --- tables ----------------------------------------------------------------------------------------

TABLE_SIZES = {  # (width, depth, height) ranges, wider than the basic rooms'
    "dining": ((0.8, 2.4), (0.7, 1.1), (0.7, 0.78)),
    "coffee": ((0.6, 1.5), (0.4, 0.85), (0.3, 0.5)),
    "side": ((0.35, 0.7), (0.35, 0.7), (0.45, 0.7)),
    "desk": ((0.8, 1.9), (0.5, 0.85), (0.7, 0.78)),
}
ROUND_RADIUS = {"dining": (0.4, 0.75), "coffee": (0.3, 0.6), "side": (0.2, 0.35)}  # or an oval's long half axis
_MOST_ITEMS = {"dining": 4, "coffee": 3, "side": 2, "desk": 3}


def table(rng: Rng, family: Family, kind: str = "dining", shape: str = "rectangle") -> Piece:
    """A table of `kind` (dining, coffee, side, desk) with a rectangular, round or oval top
    (desks are rectangles), items on it; round and oval ones are centred on the origin."""
    if shape == "rectangle" or kind == "desk":
        return _rectangular_table(rng, family, kind)
    return _curved_table(rng, family, kind, shape)


def _rectangular_table(rng: Rng, family: Family, kind: str) -> Piece:
    t = labels.TABLE
    width, depth, height = (_u(rng, *r) for r in TABLE_SIZES[kind])
    top, inset, leg = _u(rng, 0.02, 0.07), _u(rng, 0.0, 0.08), _u(rng, 0.03, 0.08)
    parts: list[Primitive] = [box(-width / 2, width / 2, 0, depth, height - top, height, t)]
    parts += leg_set(pick(rng, family.legs), -width / 2 + inset, width / 2 - inset, inset, depth - inset, height - top, t, leg)
    occupied: list[tuple[float, float, float, float]] = []
    if kind == "desk":
        parts += _desk_pedestals(rng, width, depth, height - top)
        if rng.random() < 0.4:  # a lamp on the back corner
            x, y = width / 2 - 0.17, 0.17
            parts += table_lamp(rng, x, y, height)
            occupied.append((x - 0.15, y - 0.15, x + 0.15, y + 0.15))
    if kind == "coffee" and rng.random() < 0.4:  # a lower shelf between the legs
        x, y = width / 2 - inset - leg, depth - inset - leg
        parts.append(box(-x, x, inset + leg, y, 0.08, 0.11, t))
    count = int(rng.integers(0, _MOST_ITEMS[kind] + 1))
    parts += items_on(rng, -width / 2, width / 2, 0, depth, height, count, occupied=occupied)
    return Piece("desk" if kind == "desk" else f"{kind} table", tuple(parts), against_wall=kind in ("desk", "side"))


def _desk_pedestals(rng: Rng, width: float, depth: float, under: float) -> list[Primitive]:
    """None, one or two drawer pedestals under a desk top (from the floor to `under`)."""
    sides = {0: (), 1: (-1,), 2: (1,), 3: (-1, 1)}[int(rng.integers(4))]
    pedestal = min(_u(rng, 0.35, 0.5), width / 2 - 0.05)
    parts: list[Primitive] = []
    for side in sides:
        x0, x1 = sorted((side * (width / 2 - 0.02), side * (width / 2 - 0.02 - pedestal)))
        parts.append(box(x0, x1, 0.02, depth - 0.05, 0.0, under, labels.TABLE))
        parts += _fronts(x0, x1, 0.05, under, 1, int(rng.integers(2, 5)), depth - 0.05, labels.TABLE)
    return parts


def _curved_table(rng: Rng, family: Family, kind: str, shape: str) -> Piece:
    t = labels.TABLE
    a = _u(rng, *ROUND_RADIUS[kind])
    b = a if shape == "round" else a * _u(rng, 0.5, 0.8)
    height, top = _u(rng, *TABLE_SIZES[kind][2]), _u(rng, 0.02, 0.06)
    parts: list[Primitive] = [
        cyl(0, 0, height - top, height, a, t) if shape == "round" else Oval((0.0, 0.0), height - top, height, (a, b), t)
    ]
    legs = pick(rng, family.legs)
    if legs == "panel":  # one pedestal, or two under a long oval
        centres = [-0.45 * a, 0.45 * a] if a > 0.8 else [0.0]
        foot = min(_u(rng, 0.18, 0.3), 0.8 * b)
        for x in centres:
            parts += [cyl(x, 0, 0.03, height - top, _u(rng, 0.04, 0.07), t), cyl(x, 0, 0.0, 0.03, foot, t)]
    else:
        count, start, size = int(rng.integers(3, 5)), _u(rng, 0, 2 * math.pi), _u(rng, 0.025, 0.05)
        for k in range(count):
            angle = start + 2 * math.pi * k / count
            x, y = 0.75 * a * math.cos(angle), 0.75 * b * math.sin(angle)
            if legs == "round":
                parts.append(cyl(x, y, 0.0, height - top, size, t))
            else:
                parts.append(box(x - size, x + size, y - size, y + size, 0.0, height - top, t))
    half_a, half_b = a / math.sqrt(2.0), b / math.sqrt(2.0)  # the biggest rectangle on the top
    parts += items_on(rng, -half_a, half_a, -half_b, half_b, height, int(rng.integers(0, _MOST_ITEMS[kind] + 1)))
    return Piece(f"{kind} table", tuple(parts), against_wall=False)


# --- chairs ----------------------------------------------------------------------------------------


def dining_chair(rng: Rng, family: Family) -> Piece:
    """Seat, a solid or a railed back, sometimes arms, legs in the family's style."""
    c = labels.CHAIR
    width, depth = _u(rng, 0.38, 0.58), _u(rng, 0.38, 0.55)
    seat, thick, back_t = _u(rng, 0.42, 0.5), _u(rng, 0.03, 0.07), _u(rng, 0.03, 0.06)
    back_top = seat + _u(rng, 0.25, 0.6)
    parts: list[Primitive] = [box(-width / 2, width / 2, 0, depth, seat - thick, seat, c)]
    if rng.random() < 0.5:
        parts.append(box(-width / 2, width / 2, 0, back_t, seat, back_top, c))
    else:  # two posts, a top rail and some slats between them
        post, rail = _u(rng, 0.03, 0.045), _u(rng, 0.05, 0.12)
        parts += [
            box(-width / 2, -width / 2 + post, 0, back_t, seat, back_top, c),
            box(width / 2 - post, width / 2, 0, back_t, seat, back_top, c),
            box(-width / 2 + post, width / 2 - post, 0, back_t, back_top - rail, back_top, c),
        ]
        slats = int(rng.integers(0, 4))
        for x in np.linspace(-width / 2, width / 2, slats + 2)[1:-1]:
            parts.append(box(x - 0.012, x + 0.012, 0.005, back_t - 0.005, seat, back_top - rail, c))
    if rng.random() < 0.15:  # arms on posts
        for side in (-1, 1):
            x0, x1 = sorted((side * width / 2, side * (width / 2 - 0.04)))
            parts += [
                box(x0, x1, back_t, depth - 0.02, seat + 0.18, seat + 0.21, c),
                box(x0, x1, depth - 0.06, depth - 0.02, seat, seat + 0.18, c),
            ]
    parts += leg_set(pick(rng, family.legs), -width / 2, width / 2, 0, depth, seat - thick, c, _u(rng, 0.03, 0.05))
    return Piece("dining chair", tuple(parts))


def office_chair(rng: Rng, family: Family) -> Piece:
    """A seat on a gas column over a five-spoke base on casters, a back on a stem, maybe arms."""
    c = labels.CHAIR
    width, depth = _u(rng, 0.45, 0.6), _u(rng, 0.42, 0.55)
    seat, thick = _u(rng, 0.42, 0.55), _u(rng, 0.06, 0.1)
    back_bottom, back_top = seat + _u(rng, 0.05, 0.15), seat + _u(rng, 0.45, 0.75)
    cy, spoke = depth / 2, _u(rng, 0.25, 0.33)
    parts: list[Primitive] = [
        box(-width / 2, width / 2, 0, depth, seat - thick, seat, c),
        box(-0.45 * width, 0.45 * width, 0, 0.06, back_bottom, back_top, c),
        box(-0.03, 0.03, 0.01, 0.05, seat, back_bottom, c),
        cyl(0, cy, 0.1, seat - thick, _u(rng, 0.02, 0.035), c),
        cyl(0, cy, 0.04, 0.1, 0.05, c),
    ]
    start = _u(rng, 0, 2 * math.pi / 5)
    for k in range(5):  # spokes turned any way: yawed boxes
        angle = start + 2 * math.pi * k / 5
        x, y = math.cos(angle), math.sin(angle)
        parts.append(Box((0.5 * spoke * x, cy + 0.5 * spoke * y, 0.06), (0.5 * spoke, 0.02, 0.02), c, yaw=angle))
        parts.append(cyl(spoke * x, cy + spoke * y, 0.0, 0.04, 0.025, c))
    if rng.random() < 0.6:  # arms
        for side in (-1, 1):
            x0, x1 = sorted((side * width / 2, side * (width / 2 - 0.05)))
            parts += [box(x0, x1, 0.1, depth - 0.05, seat + 0.2, seat + 0.23, c), box(x0, x1, 0.2, 0.25, seat, seat + 0.2, c)]
    return Piece("office chair", tuple(parts))


def stool(rng: Rng, family: Family) -> Piece:
    """A round or square seat, low or bar height, on a pedestal or three or four legs (tall ones
    with a foot rest)."""
    c = labels.CHAIR
    height = _u(rng, 0.42, 0.5) if rng.random() < 0.5 else _u(rng, 0.6, 0.8)
    radius, thick = _u(rng, 0.15, 0.22), _u(rng, 0.03, 0.06)
    parts: list[Primitive] = [
        cyl(0, radius, height - thick, height, radius, c)
        if rng.random() < 0.7
        else box(-radius, radius, 0, 2 * radius, height - thick, height, c)
    ]
    legs = pick(rng, family.legs)
    if legs == "panel":
        parts += [cyl(0, radius, 0.02, height - thick, 0.035, c), cyl(0, radius, 0.0, 0.02, 0.8 * radius, c)]
        return Piece("stool", tuple(parts))
    count, size = int(rng.integers(3, 5)), _u(rng, 0.012, 0.02)
    angles = 2 * math.pi * np.arange(count) / count
    feet = [(0.75 * radius * math.cos(t), radius + 0.75 * radius * math.sin(t)) for t in angles]
    for x, y in feet:
        if legs == "round":
            parts.append(cyl(x, y, 0.0, height - thick, size, c))
        else:
            parts.append(box(x - size, x + size, y - size, y + size, 0.0, height - thick, c))
    if height > 0.6:  # a foot rest: a bar between each pair of neighbouring legs
        z = _u(rng, 0.22, 0.32)
        for (xa, ya), (xb, yb) in zip(feet, feet[1:] + feet[:1]):
            length = math.hypot(xb - xa, yb - ya)
            yaw = math.atan2(yb - ya, xb - xa)
            parts.append(Box((0.5 * (xa + xb), 0.5 * (ya + yb), z), (0.5 * length, 0.01, 0.01), c, yaw=yaw))
    return Piece("stool", tuple(parts))


def armchair(rng: Rng, family: Family) -> Piece:
    """A padded seat, back and arms (wings on some), on short legs, maybe a cushion."""
    c = labels.CHAIR
    width, depth, seat = _u(rng, 0.65, 1.0), _u(rng, 0.65, 0.95), _u(rng, 0.36, 0.48)
    arm, back_t, arm_h = _u(rng, 0.06, 0.2), _u(rng, 0.1, 0.25), _u(rng, 0.12, 0.3)
    top, base = seat + _u(rng, 0.3, 0.65), _u(rng, 0.05, 0.2)
    parts: list[Primitive] = [
        box(-width / 2, width / 2, 0, depth, base, seat, c),
        box(-width / 2, width / 2, 0, back_t, seat, top, c),
        box(-width / 2, -width / 2 + arm, back_t, depth, seat, seat + arm_h, c),
        box(width / 2 - arm, width / 2, back_t, depth, seat, seat + arm_h, c),
        *leg_set(pick(rng, family.legs), -width / 2, width / 2, 0, depth, base, c, _u(rng, 0.03, 0.06)),
    ]
    if top > seat + arm_h + 0.25 and rng.random() < 0.3:  # wings beside the head
        for x0 in (-width / 2, width / 2 - arm):
            parts.append(box(x0, x0 + arm, back_t, back_t + 0.2, seat + arm_h, top - 0.05, c))
    if rng.random() < 0.4:
        parts.append(box(-0.18, 0.18, back_t, back_t + 0.12, seat, seat + min(0.32, top - seat), labels.OBJECTS))
    return Piece("armchair", tuple(parts))


def seat_for(rng: Rng, family: Family) -> Piece:
    """What one sits on at a table or desk in this family: a dining chair, an office chair or a stool."""
    kind = pick(rng, family.chairs)
    return {"dining": dining_chair, "office": office_chair, "stool": stool}[kind](rng, family)


# --- sofas, beds -----------------------------------------------------------------------------------


def sofa(rng: Rng, family: Family, kind: str = "three") -> Piece:
    """A two- or three-seat sofa, or (`L`) one with a chaise along one end; back at y = 0."""
    s = labels.SOFA
    seats = 2 if kind == "two" else 3
    seat_w, arm_w = _u(rng, 0.5, 0.8), _u(rng, 0.06, 0.3)
    width = seats * seat_w + 2 * arm_w
    depth, seat, back_t = _u(rng, 0.75, 1.05), _u(rng, 0.35, 0.48), _u(rng, 0.12, 0.3)
    back_top, arm_top, base = _u(rng, max(seat + 0.25, 0.65), 1.0), seat + _u(rng, 0.08, 0.3), _u(rng, 0.03, 0.18)
    legs, leg = pick(rng, family.legs), _u(rng, 0.03, 0.05)
    parts: list[Primitive] = [
        box(-width / 2, width / 2, 0, depth, base, seat, s),
        box(-width / 2, width / 2, 0, back_t, seat, back_top, s),
        *leg_set(legs, -width / 2, width / 2, 0, depth, base, s, leg),
    ]
    side, reach = (1 if rng.random() < 0.5 else -1), depth
    if kind == "L":  # the chaise: seat and legs in front of one end, the arm running along it
        chaise, reach = min(_u(rng, 0.7, 1.0), width / 2), depth + _u(rng, 0.6, 1.1)
        x0, x1 = sorted((side * width / 2, side * (width / 2 - chaise)))
        parts += [box(x0, x1, depth, reach, base, seat, s), *leg_set(legs, x0, x1, depth, reach, base, s, leg)]
    for end in (-1, 1):
        x0, x1 = sorted((end * width / 2, end * (width / 2 - arm_w)))
        parts.append(box(x0, x1, back_t, reach if end == side else depth, seat, arm_top, s))
    inner = width - 2 * arm_w
    cushions = int(rng.integers(0, seats + 1))
    for i in range(cushions):
        cx, half = -inner / 2 + (i + 0.5) * inner / cushions, min(0.2, inner / cushions / 2 - 0.03)
        parts.append(box(cx - half, cx + half, back_t, back_t + 0.13, seat, seat + min(0.36, back_top - seat), labels.OBJECTS))
    return Piece("L-sofa" if kind == "L" else "sofa", tuple(parts))


def bed(rng: Rng, family: Family, kind: str = "double") -> Piece:
    """A single or double bed: headboard (most) at y = 0, frame on legs or a base, mattress,
    maybe a footboard and a blanket, pillows, and sometimes books or a laptop on it."""
    b = labels.BED
    width = _u(rng, 0.8, 1.05) if kind == "single" else _u(rng, 1.3, 2.0)
    length, frame_top = _u(rng, 1.9, 2.2), _u(rng, 0.15, 0.4)
    mattress_top = frame_top + _u(rng, 0.15, 0.3)
    head_t = _u(rng, 0.04, 0.12) if rng.random() < 0.85 else 0.0
    parts: list[Primitive] = []
    if head_t > 0:
        parts.append(box(-width / 2 - 0.02, width / 2 + 0.02, 0, head_t, 0, _u(rng, max(mattress_top + 0.15, 0.6), 1.4), b))
    frame_bottom = min(_u(rng, 0.08, 0.2), frame_top - 0.08) if rng.random() < 0.4 else 0.0
    parts.append(box(-width / 2, width / 2, head_t, length, frame_bottom, frame_top, b))
    if frame_bottom > 0:
        parts += leg_set(pick(rng, family.legs), -width / 2, width / 2, head_t, length, frame_bottom, b, 0.06)
    parts.append(box(-width / 2 + 0.02, width / 2 - 0.02, head_t + 0.02, length - 0.02, frame_top, mattress_top, b))
    if rng.random() < 0.3:
        parts.append(box(-width / 2 - 0.02, width / 2 + 0.02, length, length + 0.05, 0, mattress_top + _u(rng, 0.0, 0.3), b))
    surface = mattress_top
    if rng.random() < 0.7:  # a blanket over the lower part of the mattress
        surface = mattress_top + 0.04
        folded = length * _u(rng, 0.3, 0.5)
        parts.append(box(-width / 2 + 0.02, width / 2 - 0.02, folded, length - 0.02, mattress_top, surface, b))
    parts += _pillows(rng, -width / 2, width / 2, head_t + 0.06, mattress_top)
    if rng.random() < 0.35:  # things left on the bed
        count = int(rng.integers(1, 3))
        parts += items_on(rng, -width / 2 + 0.1, width / 2 - 0.1, length * 0.55, length - 0.1, surface, count, max_height=0.12)
    return Piece("bed", tuple(parts))


def _pillows(rng: Rng, x0: float, x1: float, y0: float, z: float) -> list[Primitive]:
    """One or two pillows (three on a wide bed) side by side from y0, lying at height z."""
    width = x1 - x0
    count = 1 if width < 1.2 else 3 if width > 1.75 and rng.random() < 0.3 else 2
    pillow_w = min(0.65, (width - 0.1) / count - 0.05)
    parts: list[Primitive] = []
    for i in range(count):
        cx = x0 + (i + 0.5) * width / count
        y1, top = y0 + _u(rng, 0.3, 0.42), z + _u(rng, 0.1, 0.16)
        parts.append(box(cx - pillow_w / 2, cx + pillow_w / 2, y0, y1, z, top, labels.OBJECTS))
    return parts


def bunk_bed(rng: Rng, family: Family, max_height: float) -> Piece:
    """Two beds one above the other between four posts, its long side against the wall (y = 0),
    a guard rail round the top bunk and a ladder at the front."""
    b = labels.BED
    length, width, post = _u(rng, 1.9, 2.1), _u(rng, 0.8, 1.0), _u(rng, 0.04, 0.08)
    low, upper, mattress = _u(rng, 0.2, 0.35), _u(rng, 1.15, 1.4), _u(rng, 0.12, 0.18)
    upper_top = upper + _u(rng, 0.06, 0.12)
    top = min(upper_top + mattress + _u(rng, 0.2, 0.3), max_height - 0.05)
    x0, x1 = -length / 2, length / 2
    parts: list[Primitive] = []
    for x in (x0 - post, x1):
        for y in (0.0, width - post):
            parts.append(box(x, x + post, y, y + post, 0.0, top, b))
    for z0, z1 in ((0.08, low), (upper, upper_top)):
        parts.append(box(x0, x1, 0.0, width, z0, z1, b))
        parts.append(box(x0 + 0.02, x1 - 0.02, 0.02, width - 0.02, z1, z1 + mattress, b))
        parts += _pillows_along(rng, x0 + 0.06, 0.05, width - 0.05, z1 + mattress)
    rail = (upper_top + mattress + 0.03, top)
    ladder_x = x1 - _u(rng, 0.45, 0.6)
    parts += [
        box(x0, x1, 0.0, 0.03, *rail, b),  # against the wall
        box(x0, ladder_x - 0.02, width - 0.03, width, *rail, b),  # at the front, open above the ladder
    ]
    rung_top = upper_top + mattress
    for x in (ladder_x - 0.02, ladder_x + 0.38):
        parts.append(box(x, x + 0.03, width, width + 0.04, 0.0, rung_top + 0.1, b))
    for z in np.arange(0.3, rung_top, 0.28):
        parts.append(box(ladder_x + 0.01, ladder_x + 0.38, width + 0.01, width + 0.03, z - 0.015, z + 0.015, b))
    return Piece("bunk bed", tuple(parts))


def _pillows_along(rng: Rng, x0: float, y0: float, y1: float, z: float) -> list[Primitive]:
    """A pillow across a bunk at its head end (x0)."""
    depth = _u(rng, 0.3, 0.4)
    return [box(x0, x0 + depth, y0, y1, z, z + _u(rng, 0.08, 0.14), labels.OBJECTS)]


# --- storage ---------------------------------------------------------------------------------------

CABINET_SIZES = {  # (width, depth, height) ranges
    "cabinet": ((0.5, 1.3), (0.35, 0.6), (0.6, 1.1)),
    "sideboard": ((1.2, 2.2), (0.4, 0.55), (0.6, 0.95)),
    "tall cabinet": ((0.4, 1.2), (0.35, 0.6), (1.5, 2.2)),
    "night stand": ((0.35, 0.6), (0.3, 0.5), (0.4, 0.7)),
}


def cabinet(rng: Rng, family: Family, kind: str, max_height: float) -> Piece:
    """A carcass on legs or a plinth with doors (a night stand with a drawer), a top slab, and a
    lamp or items on top where there is room above it."""
    f = labels.FURNITURE
    width, depth, height = (_u(rng, *r) for r in CABINET_SIZES[kind])
    height = min(height, max_height - 0.05)
    base, top_t, overhang = _u(rng, 0.05, 0.15), _u(rng, 0.02, 0.04), _u(rng, 0.0, 0.02)
    parts: list[Primitive] = [
        *_supports(rng, family, -width / 2, width / 2, 0, depth, base, f),
        box(-width / 2, width / 2, 0, depth, base, height - top_t, f),
        box(-width / 2 - overhang, width / 2 + overhang, 0, depth + overhang, height - top_t, height, f),
    ]
    doors = max(1, int(round(width / _u(rng, 0.4, 0.65))))
    rows = 1 if kind != "night stand" else int(rng.integers(1, 3))
    parts += _fronts(-width / 2, width / 2, base, height - top_t, doors, rows, depth, f)
    room_above = max_height - height - 0.05
    if kind == "night stand" and rng.random() < 0.6 and room_above > 0.6:
        parts += table_lamp(rng, 0.0, depth / 2, height)
    elif room_above > 0.2:
        parts += items_on(rng, -width / 2, width / 2, 0, depth, height, int(rng.integers(0, 4)), max_height=min(0.4, room_above))
    return Piece(kind, tuple(parts))


def chest_of_drawers(rng: Rng, family: Family, max_height: float) -> Piece:
    """Rows of drawers (two columns on wide chests) in a carcass, items on top."""
    f = labels.FURNITURE
    width, depth = _u(rng, 0.4, 1.6), _u(rng, 0.35, 0.55)
    height, base = min(_u(rng, 0.5, 1.4), max_height - 0.3), _u(rng, 0.03, 0.15)
    rows = int(np.clip(round((height - base) / _u(rng, 0.15, 0.3)), 2, 7))
    columns = 2 if width > 0.9 and rng.random() < 0.6 else 1
    parts: list[Primitive] = [
        *_supports(rng, family, -width / 2, width / 2, 0, depth, base, f),
        box(-width / 2, width / 2, 0, depth, base, height, f),
        *_fronts(-width / 2 + 0.02, width / 2 - 0.02, base + 0.02, height - 0.02, columns, rows, depth, f),
    ]
    room_above = max_height - height - 0.05
    parts += items_on(rng, -width / 2, width / 2, 0, depth, height, int(rng.integers(0, 4)), max_height=min(0.4, room_above))
    return Piece("drawers", tuple(parts))


def wardrobe(rng: Rng, family: Family, max_height: float) -> Piece:
    """A tall carcass on a plinth or legs, doors with handles, maybe a cornice and boxes on top."""
    f = labels.FURNITURE
    width, depth = _u(rng, 0.6, 2.6), _u(rng, 0.45, 0.7)
    height, base = min(_u(rng, 1.7, 2.4), max_height - 0.05), _u(rng, 0.05, 0.12)
    body_top = height - (0.05 if rng.random() < 0.3 else 0.0)
    parts: list[Primitive] = [
        *_supports(rng, family, -width / 2, width / 2, 0, depth, base, f),
        box(-width / 2, width / 2, 0, depth, base, body_top, f),
        *_fronts(-width / 2, width / 2, base, body_top, max(1, int(math.ceil(width / _u(rng, 0.45, 0.65)))), 1, depth, f),
    ]
    if body_top < height:  # a cornice
        parts.append(box(-width / 2 - 0.03, width / 2 + 0.03, 0, depth + 0.04, body_top, height, f))
    room_above = max_height - height - 0.05
    if room_above > 0.25 and rng.random() < 0.4:
        parts += items_on(rng, -width / 2, width / 2, 0, depth, height, int(rng.integers(1, 3)), max_height=min(0.4, room_above))
    return Piece("wardrobe", tuple(parts))


def shelves(rng: Rng, family: Family, max_height: float) -> Piece:
    """Open shelves: a bookcase with a back, or a cube shelf with dividers and none; each
    compartment holds books, other objects, or nothing."""
    f = labels.FURNITURE
    width, depth = _u(rng, 0.4, 1.8), _u(rng, 0.25, 0.45)
    height, board = min(_u(rng, 0.8, 2.2), max_height - 0.05), _u(rng, 0.015, 0.035)
    back = 0.012 if rng.random() < 0.6 else 0.0
    base = _u(rng, 0.0, 0.08)
    parts: list[Primitive] = [
        box(-width / 2, -width / 2 + board, 0, depth, 0, height, f),
        box(width / 2 - board, width / 2, 0, depth, 0, height, f),
        box(-width / 2 + board, width / 2 - board, 0, depth, 0, base + board, f),
        box(-width / 2 + board, width / 2 - board, 0, depth, height - board, height, f),
    ]
    if back:
        parts.append(box(-width / 2 + board, width / 2 - board, 0, back, base + board, height - board, f))
    columns = max(1, int(round((width - 2 * board) / _u(rng, 0.35, 0.8))))
    levels = np.linspace(base + board, height - board, max(1, int(round((height - base) / _u(rng, 0.25, 0.45)))) + 1)
    xs = np.linspace(-width / 2 + board, width / 2 - board, columns + 1)
    for x in xs[1:-1]:
        parts.append(box(x - board / 2, x + board / 2, back, depth, base + board, height - board, f))
    for z in levels[1:-1]:
        parts.append(box(-width / 2 + board, width / 2 - board, back, depth, z - board, z, f))
    for z0, z1 in zip(levels[:-1], levels[1:]):
        clear = z1 - board - z0 - 0.02
        for xa, xb in zip(xs, xs[1:]):
            x0, x1 = xa + (board / 2 if xa > xs[0] else 0.0), xb - (board / 2 if xb < xs[-1] else 0.0)
            roll = rng.random()
            if roll < 0.55:
                parts += book_rows(rng, x0, x1, back, depth, z0, clear)
            elif roll < 0.8 and clear > 0.1:
                parts += items_on(rng, x0, x1, back, depth, z0, int(rng.integers(1, 3)), max_height=clear)
    return Piece("shelves", tuple(parts))


# --- tv, small things ------------------------------------------------------------------------------


def tv_unit(rng: Rng, family: Family, max_height: float) -> Piece:
    """A tv on a floor stand, on its foot on a low cabinet, or hung on the wall (over a low
    cabinet or alone)."""
    tv = labels.TV
    kind = pick(rng, family.tvs)
    screen_w, aspect = _u(rng, 0.6, 1.9), _u(rng, 0.5, 0.62)
    screen_h, screen_d = screen_w * aspect, _u(rng, 0.03, 0.1)
    if kind == "stand":
        foot_w, foot_d = _u(rng, 0.4, 0.8), _u(rng, 0.3, 0.45)
        bottom, y = min(_u(rng, 0.5, 1.0), max_height - 0.05 - screen_h), foot_d / 2
        parts = [
            box(-foot_w / 2, foot_w / 2, 0, foot_d, 0, 0.03, tv),
            box(-0.04, 0.04, y - 0.06, y, 0.03, bottom + 0.5 * screen_h, tv),
            box(-screen_w / 2, screen_w / 2, y, y + screen_d, bottom, bottom + screen_h, tv),
        ]
        return Piece("tv", tuple(parts))
    parts: list[Primitive] = []
    cab_top = cab_d = 0.0
    if kind == "cabinet" or rng.random() < 0.5:  # a low cabinet (always under a tv that stands)
        cab_w, cab_d, cab_top = max(screen_w + 0.1, _u(rng, 1.0, 2.2)), _u(rng, 0.35, 0.5), _u(rng, 0.35, 0.7)
        base = _u(rng, 0.04, 0.12)
        parts += [
            *_supports(rng, family, -cab_w / 2, cab_w / 2, 0, cab_d, base, labels.FURNITURE),
            box(-cab_w / 2, cab_w / 2, 0, cab_d, base, cab_top, labels.FURNITURE),
        ]
        if cab_w / 2 - screen_w / 2 > 0.25:
            parts += items_on(rng, screen_w / 2 + 0.02, cab_w / 2, 0, cab_d, cab_top, 1)
    if kind == "cabinet":
        y, bottom = 0.5 * cab_d, cab_top + 0.08
        parts += [
            box(-0.2, 0.2, y - 0.1, y + 0.1, cab_top, cab_top + 0.02, tv),
            box(-0.04, 0.04, y - 0.02, y + 0.02, cab_top + 0.02, bottom, tv),
            box(-screen_w / 2, screen_w / 2, y - screen_d / 2, y + screen_d / 2, bottom, bottom + screen_h, tv),
        ]
    else:  # on the wall, on a bracket
        bottom = max(cab_top + 0.25, _u(rng, 0.9, 1.5))
        if bottom + screen_h > max_height - 0.05:  # a smaller screen under a low ceiling
            screen_h = max_height - 0.05 - bottom
            screen_w = screen_h / aspect
        parts += [
            box(-0.15, 0.15, 0.0, 0.03, bottom + 0.3 * screen_h, bottom + 0.7 * screen_h, tv),
            box(-screen_w / 2, screen_w / 2, 0.03, 0.03 + screen_d, bottom, bottom + screen_h, tv),
        ]
    return Piece("tv", tuple(parts))


def plant(rng: Rng) -> Piece:
    """The basic rooms' potted plant, or a small tree: a pot, a trunk and a crown."""
    if rng.random() < 0.5:
        return fu.plant(rng)
    o = labels.OBJECTS
    pot_r, pot_h = _u(rng, 0.15, 0.25), _u(rng, 0.25, 0.45)
    crown_r, crown_z = pot_r * _u(rng, 1.5, 2.2), pot_h + _u(rng, 0.3, 0.8)
    parts = (
        cyl(0, crown_r, 0.0, pot_h, pot_r, o),
        cyl(0, crown_r, pot_h, crown_z, 0.025, o),
        cyl(0, crown_r, crown_z, crown_z + _u(rng, 0.4, 0.8), crown_r, o),
    )
    return Piece("plant", parts)


def floor_item(rng: Rng) -> Piece:
    """One small thing left on the floor: a bag, shoes, a ball, a basket, a pile of books, a toy
    box or a floor cushion."""
    o = labels.OBJECTS
    kind = str(rng.choice(["bag", "shoes", "ball", "basket", "books", "toy box", "cushion"]))
    if kind in ("bag", "toy box"):
        sizes = ((0.25, 0.5), (0.12, 0.3), (0.2, 0.45)) if kind == "bag" else ((0.4, 0.7), (0.3, 0.45), (0.3, 0.45))
        w, d, h = (_u(rng, *r) for r in sizes)
        parts: list[Primitive] = [box(-w / 2, w / 2, 0, d, 0, h, o)]
    elif kind == "shoes":
        length, h = _u(rng, 0.24, 0.3), _u(rng, 0.08, 0.12)
        parts = [box(-0.13, -0.03, 0, length, 0, h, o), box(0.03, 0.13, 0, length, 0, h, o)]
    elif kind == "books":  # a pile, each book turned a little
        parts, z = [], 0.0
        for _ in range(int(rng.integers(2, 7))):
            h = _u(rng, 0.02, 0.06)
            parts.append(Box((0.0, 0.15, z + h / 2), (_u(rng, 0.08, 0.14), _u(rng, 0.1, 0.15), h / 2), o, yaw=_u(rng, -0.4, 0.4)))
            z += h
    else:
        r = {"ball": (0.08, 0.15), "basket": (0.15, 0.3), "cushion": (0.25, 0.35)}[kind]
        radius = _u(rng, *r)
        h = {"ball": 2 * radius, "basket": _u(rng, 0.2, 0.5), "cushion": _u(rng, 0.15, 0.4)}[kind]
        parts = [cyl(0, radius, 0.0, h, radius, o)]
    return Piece("clutter", tuple(parts))


# --- groups ----------------------------------------------------------------------------------------


def bed_group(rng: Rng, family: Family, max_height: float) -> Piece:
    """A bed of the family's kinds; a single or double one with zero to two night stands."""
    kind = pick(rng, family.beds)
    if kind == "bunk":
        return bunk_bed(rng, family, max_height)
    the_bed = bed(rng, family, kind)
    half_width = float(the_bed.bounds()[1, 0])
    placed = [(the_bed, 0.0, 0.0, 0.0)]
    for side in (-1, 1):
        if rng.random() < 0.6:
            stand = cabinet(rng, family, "night stand", max_height)
            placed.append((stand, side * (half_width + _u(rng, 0.03, 0.15) + float(stand.bounds()[1, 0])), 0.0, 0.0))
    return combine("bed", placed)


def sofa_group(rng: Rng, family: Family) -> Piece:
    """A sofa of the family's kinds, often with a coffee table in front of its seats."""
    the_sofa = sofa(rng, family, pick(rng, family.sofas))
    placed = [(the_sofa, 0.0, 0.0, 0.0)]
    if rng.random() < 0.7:
        coffee = table(rng, family, "coffee", pick(rng, family.tables))
        lo, hi = coffee.bounds()
        seats_lo, seats_hi, front = _seating_front(the_sofa)
        x = 0.5 * (seats_lo + seats_hi) - 0.5 * (lo[0] + hi[0])
        if hi[0] - lo[0] < seats_hi - seats_lo:
            placed.append((coffee, x, front + _u(rng, 0.3, 0.5) - lo[1], 0.0))
    return combine(the_sofa.name, placed)


def _seating_front(the_sofa: Piece) -> tuple[float, float, float]:
    """(x from, x to, y) of the free floor in front of a sofa's seats: between its arms and, for an
    L-sofa, beside the chaise (the part reaching furthest forward)."""
    lo, hi = the_sofa.bounds()
    depth = float(the_sofa.parts[0].bounds()[1, 1])  # the base comes first
    forward = [p.bounds() for p in the_sofa.parts if p.bounds()[1, 1] > depth + 1e-6]
    x0, x1 = float(lo[0]), float(hi[0])
    if forward:
        chaise_lo, chaise_hi = min(b[0, 0] for b in forward), max(b[1, 0] for b in forward)
        x0, x1 = (x0, chaise_lo - 0.1) if chaise_hi >= x1 - 1e-6 else (chaise_hi + 0.1, x1)
    return x0, x1, depth


def desk_group(rng: Rng, family: Family) -> Piece:
    """A desk against the wall and a chair or stool in front of it, facing it."""
    desk = table(rng, family, "desk")
    seat = seat_for(rng, family)
    lo, hi = seat.bounds()
    y = float(desk.bounds()[1, 1]) + _u(rng, 0.05, 0.3) + float(hi[1])
    placed = [(desk, 0.0, 0.0, 0.0), (seat, _u(rng, -0.2, 0.2), y, math.pi + _u(rng, -0.3, 0.3))]
    return combine("desk", placed)


def dining_group(rng: Rng, family: Family) -> Piece:
    """A rectangular, round or oval table with chairs or stools around it, centred on the origin."""
    shape = pick(rng, family.tables)
    kind = pick(rng, family.chairs)
    make = (lambda r: stool(r, family)) if kind == "stool" else (lambda r: dining_chair(r, family))
    top = table(rng, family, "dining", shape)
    lo, hi = top.bounds()
    placed: list[tuple[Piece, float, float, float]] = []
    if shape == "rectangle":
        width, depth = float(hi[0] - lo[0]), float(hi[1])
        placed.append((top, 0.0, -depth / 2, 0.0))
        per_side = max(1, min(4, int((width - 0.1) // 0.6)))
        for side in (-1, 1):
            for k in range(per_side):
                if rng.random() < 0.85:
                    x = -width / 2 + (k + 0.5) * width / per_side
                    placed.append(chair_facing(rng, np.array([x, side * depth / 2]), np.array([0.0, -side]), make))
        for side in (-1, 1):
            if rng.random() < 0.3 and depth > 0.8:
                placed.append(chair_facing(rng, np.array([side * width / 2, 0.0]), np.array([-side, 0.0]), make))
    else:
        placed.append((top, 0.0, 0.0, 0.0))
        a, b = float(hi[0]), float(hi[1])  # the top's half axes: it is the widest part
        perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))
        count, start = int(np.clip(perimeter // 0.75, 2, 8)), _u(rng, 0, 2 * math.pi)
        for k in range(count):
            t = start + 2 * math.pi * k / count
            normal = np.array([math.cos(t) / a, math.sin(t) / b])
            edge = np.array([a * math.cos(t), b * math.sin(t)])
            placed.append(chair_facing(rng, edge, -normal / np.linalg.norm(normal), make))
    return combine("dining table", placed, against_wall=False)
