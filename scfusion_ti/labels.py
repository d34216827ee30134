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

# NYU40 (ScanNet's nyu40id, 1-40): name and our class. Doors, pictures, curtains, whiteboards and
# mirrors are part of the wall shell; other structure too; desks are tables, counters furniture.
NYU40: dict[int, tuple[str, int]] = {
    1: ("wall", WALL), 2: ("floor", FLOOR), 3: ("cabinet", FURNITURE), 4: ("bed", BED), 5: ("chair", CHAIR),
    6: ("sofa", SOFA), 7: ("table", TABLE), 8: ("door", WALL), 9: ("window", WINDOW),
    10: ("bookshelf", FURNITURE), 11: ("picture", WALL), 12: ("counter", FURNITURE), 13: ("blinds", WINDOW),
    14: ("desk", TABLE), 15: ("shelves", FURNITURE), 16: ("curtain", WALL), 17: ("dresser", FURNITURE),
    18: ("pillow", OBJECTS), 19: ("mirror", WALL), 20: ("floor mat", FLOOR), 21: ("clothes", OBJECTS),
    22: ("ceiling", CEILING), 23: ("books", OBJECTS), 24: ("refridgerator", FURNITURE), 25: ("television", TV),
    26: ("paper", OBJECTS), 27: ("towel", OBJECTS), 28: ("shower curtain", WALL), 29: ("box", OBJECTS),
    30: ("whiteboard", WALL), 31: ("person", OBJECTS), 32: ("night stand", FURNITURE), 33: ("toilet", OBJECTS),
    34: ("sink", OBJECTS), 35: ("lamp", OBJECTS), 36: ("bathtub", FURNITURE), 37: ("bag", OBJECTS),
    38: ("otherstructure", WALL), 39: ("otherfurniture", OBJECTS), 40: ("otherprop", OBJECTS),
}
_NYU40_TO_OURS = {name: ours for name, ours in NYU40.values()} | {"tv": TV, "refrigerator": FURNITURE}
# Index = NYU40 id (0: unannotated, and anything above 40): our label id.
NYU40_ID_TO_OURS = np.zeros(256, np.uint8)
for _nyu_id, (_, _ours) in NYU40.items():
    NYU40_ID_TO_OURS[_nyu_id] = _ours


def from_nyu40_ids(ids: np.ndarray) -> np.ndarray:
    """Our label ids (uint8) of NYU40 ids (0 or unknown ids: 0, unlabelled)."""
    ids = np.asarray(ids).astype(np.int64)
    return np.where((ids >= 0) & (ids < len(NYU40_ID_TO_OURS)), NYU40_ID_TO_OURS[np.clip(ids, 0, 255)], 0).astype(np.uint8)


def from_nyu40_name(name: str) -> int:
    """Map an NYU40 class name to our label id (unlisted classes are empty)."""
    return _NYU40_TO_OURS.get(name.strip().lower(), EMPTY)


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB uint8 colours for an integer label array of any shape."""
    return COLORS[np.clip(labels, 0, NUM_CLASSES - 1)]
