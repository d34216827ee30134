"""The SUNCG-11 label set plus empty (DESIGN.md section 3), names, colours and the NYU40 mapping."""

from __future__ import annotations

import numpy as np

EMPTY, CEILING, FLOOR, WALL, WINDOW, CHAIR, BED, SOFA, TABLE, TV, FURNITURE, OBJECTS = range(12)

NAMES: tuple[str, ...] = (
    "empty", "ceiling", "floor", "wall", "window", "chair",
    "bed", "sofa", "table", "tv", "furniture", "objects",
)
NUM_CLASSES = len(NAMES)  # including empty
NUM_SEMANTIC = NUM_CLASSES - 1  # the CRF's labels: all but empty

# SSCNet / ScanComplete palette (RGB, 0-255), index = label id.
COLORS = np.array(
    [
        [255, 255, 255],  # empty
        [214, 38, 40],  # ceiling
        [43, 160, 4],  # floor
        [158, 216, 229],  # wall
        [114, 158, 206],  # window
        [204, 204, 91],  # chair
        [255, 186, 119],  # bed
        [147, 102, 188],  # sofa
        [30, 119, 181],  # table
        [188, 188, 33],  # tv
        [255, 127, 12],  # furniture
        [196, 175, 214],  # objects
    ],
    dtype=np.uint8,
)

_NYU40_TO_OURS = {
    "wall": WALL, "floor": FLOOR, "bed": BED, "chair": CHAIR, "sofa": SOFA, "table": TABLE,
    "window": WINDOW, "ceiling": CEILING, "television": TV, "tv": TV,
    "door": WALL, "picture": WALL, "curtain": WALL, "whiteboard": WALL,
    "cabinet": FURNITURE, "bookshelf": FURNITURE, "counter": FURNITURE, "shelves": FURNITURE,
    "dresser": FURNITURE, "refridgerator": FURNITURE, "refrigerator": FURNITURE,
    "night stand": FURNITURE, "desk": TABLE, "floor mat": FLOOR,
    "pillow": OBJECTS, "books": OBJECTS, "towel": OBJECTS, "box": OBJECTS, "toilet": OBJECTS,
    "lamp": OBJECTS, "bag": OBJECTS, "otherfurniture": OBJECTS,
}


def from_nyu40_name(name: str) -> int:
    """Map an NYU40 class name to our label id (unlisted classes are empty)."""
    return _NYU40_TO_OURS.get(name.strip().lower(), EMPTY)


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB uint8 colours for an integer label array of any shape."""
    return COLORS[np.clip(labels, 0, NUM_CLASSES - 1)]
