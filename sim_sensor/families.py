"""Families of the family rooms (generator v2): named styles that fix how a room is shaped and furnished.

A family sets the footprints and sizes a room may take, its ceiling heights and windows, how
full it gets, and which variants of each piece it prefers (legs, table tops, chairs, sofas, beds,
tv mountings, storage) and how freely pieces turn. The room type (bedroom, office, ...) is drawn
independently of the family, so every family holds every class: training can hold one family
out as a split that tests whether completion generalises to unseen styles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Weights = tuple[tuple[str, float], ...]  # (variant, weight) pairs


@dataclass(frozen=True)
class Family:
    name: str
    footprints: Weights  # rectangle, L, U
    side: tuple[float, float]  # sides of the footprint's bounding box (m)
    height: tuple[float, float]  # floor to ceiling (m)
    windows: tuple[int, int]  # how many windows are tried (inclusive)
    window_width: tuple[float, float]
    sill: tuple[float, float]  # window sill height above the floor (m)
    fill: tuple[float, float]  # share of the floor that the furniture's footprints cover
    floor_items: tuple[int, int]  # small things strewn over the floor (inclusive)
    legs: Weights  # square, round, panel
    tables: Weights  # rectangle, round, oval
    chairs: Weights  # dining, office, stool (what stands at tables and desks)
    sofas: Weights  # two, three, L
    beds: Weights  # single, double, bunk
    tvs: Weights  # stand, cabinet, wall
    storage: Weights  # shelves, cabinet, wardrobe, drawers (what fills a room up)
    free_yaw: float  # chance that a free-standing piece takes any yaw, not a multiple of 90 degrees
    tilt: float  # chance that a piece against a wall stands a little askew
    corner: float  # chance that a small piece (a plant, an armchair, a tv stand) stands across a corner


def pick(rng: np.random.Generator, weights: Weights) -> str:
    """One variant, drawn with the given weights."""
    names = [name for name, _ in weights]
    p = np.array([w for _, w in weights], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _even(*names: str) -> Weights:
    return tuple((name, 1.0) for name in names)


FAMILIES: dict[str, Family] = {
    family.name: family
    for family in (
        # Older houses: high ceilings, rectangular rooms, square legs, heavy storage, tv on cabinets.
        Family(
            name="classic", footprints=(("rectangle", 0.7), ("L", 0.3)), side=(3.2, 7.0), height=(2.6, 3.5),
            windows=(1, 3), window_width=(0.6, 1.6), sill=(0.5, 1.0), fill=(0.25, 0.4), floor_items=(0, 3),
            legs=(("square", 0.7), ("round", 0.2), ("panel", 0.1)),
            tables=(("rectangle", 0.55), ("round", 0.1), ("oval", 0.35)),
            chairs=(("dining", 0.8), ("office", 0.1), ("stool", 0.1)),
            sofas=(("two", 0.4), ("three", 0.6)), beds=(("single", 0.25), ("double", 0.75)),
            tvs=(("stand", 0.2), ("cabinet", 0.6), ("wall", 0.2)),
            storage=(("shelves", 3.0), ("cabinet", 2.0), ("wardrobe", 1.0), ("drawers", 3.0)),
            free_yaw=0.15, tilt=0.1, corner=0.2,
        ),
        # Flats of today: wide windows, slim round legs and panels, round and oval tops, L-sofas, wall tvs.
        Family(
            name="modern", footprints=(("rectangle", 0.45), ("L", 0.35), ("U", 0.2)), side=(3.5, 8.0),
            height=(2.4, 3.0), windows=(1, 4), window_width=(1.0, 2.6), sill=(0.25, 0.9), fill=(0.15, 0.3),
            floor_items=(0, 2), legs=(("square", 0.1), ("round", 0.6), ("panel", 0.3)),
            tables=(("rectangle", 0.3), ("round", 0.35), ("oval", 0.35)),
            chairs=(("dining", 0.5), ("office", 0.2), ("stool", 0.3)),
            sofas=(("two", 0.25), ("three", 0.25), ("L", 0.5)), beds=(("single", 0.15), ("double", 0.85)),
            tvs=(("stand", 0.25), ("cabinet", 0.15), ("wall", 0.6)),
            storage=(("shelves", 3.0), ("cabinet", 3.0), ("wardrobe", 1.0), ("drawers", 1.0)),
            free_yaw=0.6, tilt=0.2, corner=0.3,
        ),
        # Student rooms and small flats: small, low, cluttered; bunk beds, stools, things on the floor.
        Family(
            name="compact", footprints=(("rectangle", 0.8), ("L", 0.2)), side=(2.8, 4.8), height=(2.2, 2.6),
            windows=(1, 2), window_width=(0.5, 1.2), sill=(0.8, 1.5), fill=(0.3, 0.45), floor_items=(2, 6),
            legs=(("square", 0.4), ("round", 0.4), ("panel", 0.2)),
            tables=(("rectangle", 0.6), ("round", 0.4)),
            chairs=(("dining", 0.3), ("office", 0.2), ("stool", 0.5)),
            sofas=(("two", 1.0),), beds=(("single", 0.45), ("double", 0.1), ("bunk", 0.45)),
            tvs=(("stand", 0.4), ("cabinet", 0.2), ("wall", 0.4)),
            storage=(("shelves", 3.0), ("cabinet", 2.0), ("wardrobe", 1.0), ("drawers", 2.0)),
            free_yaw=0.4, tilt=0.25, corner=0.3,
        ),
        # Large open spaces: L- and U-shaped, high, sparse; big sofas and tables turned any way.
        Family(
            name="loft", footprints=(("rectangle", 0.3), ("L", 0.35), ("U", 0.35)), side=(5.0, 10.0),
            height=(2.8, 3.5), windows=(2, 5), window_width=(1.2, 2.8), sill=(0.3, 0.8), fill=(0.08, 0.2),
            floor_items=(0, 4), legs=(("square", 0.3), ("round", 0.4), ("panel", 0.3)),
            tables=(("rectangle", 0.4), ("round", 0.3), ("oval", 0.3)),
            chairs=(("dining", 0.4), ("office", 0.2), ("stool", 0.4)),
            sofas=(("two", 0.1), ("three", 0.3), ("L", 0.6)), beds=(("single", 0.1), ("double", 0.9)),
            tvs=(("stand", 0.5), ("cabinet", 0.2), ("wall", 0.3)),
            storage=(("shelves", 3.0), ("cabinet", 1.0), ("wardrobe", 1.0), ("drawers", 1.0)),
            free_yaw=0.8, tilt=0.25, corner=0.2,
        ),
        # Anything goes: every variant equally likely, the widest ranges.
        Family(
            name="eclectic", footprints=_even("rectangle", "L", "U"), side=(3.0, 9.0), height=(2.2, 3.5),
            windows=(1, 4), window_width=(0.4, 2.6), sill=(0.25, 1.6), fill=(0.1, 0.45), floor_items=(0, 5),
            legs=_even("square", "round", "panel"), tables=_even("rectangle", "round", "oval"),
            chairs=_even("dining", "office", "stool"), sofas=_even("two", "three", "L"),
            beds=_even("single", "double", "bunk"), tvs=_even("stand", "cabinet", "wall"),
            storage=_even("shelves", "cabinet", "wardrobe", "drawers"),
            free_yaw=0.5, tilt=0.3, corner=0.3,
        ),
    )
}
FAMILY_NAMES: tuple[str, ...] = tuple(FAMILIES)
