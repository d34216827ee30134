"""Label-trust metrics of a finished map, as plain numpy (issue 29, "labels a user can believe").

Two questions a user asks of a labelled map, beside its IoU:

- Does one object carry one label? `object_trust`: for each ground-truth object instance, among the
  map's occupied voxels on that object's ground-truth voxels, the share that carries the object's most
  common predicted label (its *majority share*; 1.0: one object, one label), averaged over the objects
  with at least `min_voxels` such voxels; and the share of those objects whose majority label is
  their true class.
- Does the map invent space beyond the room? `outside_room`: the share of the map's occupied voxels
  whose centres lie more than `margin` beyond the room's shell (the outer faces of its walls, floor
  and ceiling), and the same for the voxels depth mapping alone made occupied.

Layer 0, like `metrics.py`: numpy and `scfusion_ti.labels` only. What an object is and where a room's
shell lies come from the caller (for simulated rooms `sim_sensor.room_truth`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scfusion_ti.labels import NAMES, NUM_CLASSES

OUTSIDE_MARGIN = 0.15  # m beyond the shell before an occupied voxel counts as outside the room
MIN_OBJECT_VOXELS = 20  # occupied map voxels an object needs on it for its majority share to count


@dataclass(frozen=True)
class ObjectTrust:
    """`object_trust`'s result. Per-object arrays are indexed by instance id (0..objects-1)."""

    min_voxels: int
    classes: np.ndarray  # uint8 (n,): each object's true class
    voxels: np.ndarray  # int64 (n,): occupied map voxels on the object
    majority_label: np.ndarray  # int64 (n,): most common predicted label there (ties: lowest id), -1 if none
    majority_share: np.ndarray  # float64 (n,): its share of `voxels`, NaN if none

    @property
    def objects(self) -> int:
        """Object instances in the ground truth."""
        return len(self.classes)

    @property
    def scored(self) -> np.ndarray:
        """bool (n,): the objects with at least `min_voxels` occupied map voxels on them."""
        return self.voxels >= self.min_voxels

    @property
    def mean_majority_share(self) -> float | None:
        """Mean majority share over the scored objects (None when none is scored)."""
        return _mean(self.majority_share[self.scored])

    @property
    def majority_correct(self) -> float | None:
        """Share of the scored objects whose majority label is their true class (None when none)."""
        return _mean((self.majority_label == self.classes)[self.scored])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary, with the same numbers per true class (classes with a scored object)."""
        scored = self.scored
        per_class = {}
        for cls in np.unique(self.classes[scored]):
            mine = scored & (self.classes == cls)
            per_class[NAMES[int(cls)]] = {
                "objects": int(mine.sum()),
                "mean_majority_share": _mean(self.majority_share[mine]),
                "majority_correct": _mean((self.majority_label == cls)[mine]),
            }
        return {
            "min_voxels": self.min_voxels,
            "objects": self.objects,
            "scored": int(scored.sum()),
            "mean_majority_share": self.mean_majority_share,
            "majority_correct": self.majority_correct,
            "per_class": per_class,
        }


def object_trust(
    instance: np.ndarray,
    classes: np.ndarray,
    predicted_label: np.ndarray,
    predicted_occupied: np.ndarray,
    min_voxels: int = MIN_OBJECT_VOXELS,
) -> ObjectTrust:
    """Majority shares of the objects of `instance` (int [x, y, z], the object id of each voxel, -1
    for none; object k's true class `classes[k]`) under a prediction on the SAME grid: its labels
    (uint8, 0..NUM_CLASSES-1) and occupancy (bool), e.g. `evaluation.scene.sample_on_grid` of a map on
    the ground truth's grid. Every occupied voxel counts, an unlabelled one (label 0) as label 0: a
    map without labels has majority share 1 and no object right."""
    instance = np.asarray(instance)
    predicted_label = np.asarray(predicted_label)
    predicted_occupied = np.asarray(predicted_occupied, dtype=bool)
    classes = np.asarray(classes, dtype=np.uint8).reshape(-1)
    if not (instance.shape == predicted_label.shape == predicted_occupied.shape):
        raise ValueError(f"instance {instance.shape}, labels {predicted_label.shape} and occupancy "
                         f"{predicted_occupied.shape} must share one grid")
    if min_voxels < 1:
        raise ValueError(f"min_voxels must be >= 1 (got {min_voxels})")
    count = len(classes)
    if instance.size and (instance.min() < -1 or instance.max() >= count):
        raise ValueError(f"instance ids must lie in -1..{count - 1} (got {instance.min()}..{instance.max()})")
    on_object = (instance >= 0) & predicted_occupied
    ids = instance[on_object].astype(np.int64)
    label = predicted_label[on_object].astype(np.int64)
    if label.size and (label.min() < 0 or label.max() >= NUM_CLASSES):
        raise ValueError(f"predicted labels must lie in 0..{NUM_CLASSES - 1}")
    histogram = np.bincount(ids * NUM_CLASSES + label, minlength=count * NUM_CLASSES).reshape(count, NUM_CLASSES)
    voxels = histogram.sum(axis=1)
    seen = voxels > 0
    majority = np.where(seen, histogram.argmax(axis=1), -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(seen, histogram.max(axis=1) / np.maximum(voxels, 1), np.nan)
    return ObjectTrust(int(min_voxels), classes, voxels.astype(np.int64), majority.astype(np.int64),
                       share.astype(np.float64))


@dataclass(frozen=True)
class OutsideRoom:
    """`outside_room`'s result: occupied voxels and those more than `margin` beyond the room's shell."""

    margin: float
    occupied: int
    outside: int
    farthest: float  # m beyond the shell of the farthest occupied voxel centre (0 when none is beyond)
    mapping_occupied: int | None = None  # the same for the mapping-only voxels, when given
    mapping_outside: int | None = None

    @property
    def share(self) -> float | None:
        return _ratio(self.outside, self.occupied)

    @property
    def mapping_share(self) -> float | None:
        return None if self.mapping_occupied is None else _ratio(self.mapping_outside or 0, self.mapping_occupied)

    def as_dict(self) -> dict[str, Any]:
        return {
            "margin_m": self.margin,
            "occupied": self.occupied,
            "outside": self.outside,
            "share": self.share,
            "farthest_m": self.farthest,
            "mapping_only": None if self.mapping_occupied is None else {
                "occupied": self.mapping_occupied, "outside": self.mapping_outside, "share": self.mapping_share,
            },
        }


def distance_beyond_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) distance of each point beyond the union of axis-aligned boxes (B, 2, 3) [[min], [max]],
    per axis: for one box the largest over the axes of how far the point lies beyond that axis's
    faces (0 inside), for the union the smallest over the boxes."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
    if len(boxes) == 0:
        raise ValueError("need at least one box")
    if np.any(boxes[:, 0] > boxes[:, 1]):
        raise ValueError("a box's min corner lies above its max corner")
    beyond = np.full(len(points), np.inf)
    for lo, hi in boxes:
        per_axis = np.maximum(np.maximum(lo - points, points - hi), 0.0)
        beyond = np.minimum(beyond, per_axis.max(axis=1))
    return beyond


def occupied_centres_world(occupied: np.ndarray, origin: np.ndarray, voxel_size: float,
                           world_to_map: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) world-frame centres of the occupied voxels of a map-frame grid (DESIGN.md section 2:
    voxel i's centre is origin + (i + 1/2) v; world = world_to_map^-1 p)."""
    index = np.argwhere(np.asarray(occupied, dtype=bool))
    centres = np.asarray(origin, dtype=np.float64) + (index + 0.5) * float(voxel_size)
    if world_to_map is None:
        return centres
    map_to_world = np.linalg.inv(np.asarray(world_to_map, dtype=np.float64))
    return centres @ map_to_world[:3, :3].T + map_to_world[:3, 3]


def outside_room(
    occupied: np.ndarray,
    origin: np.ndarray,
    voxel_size: float,
    world_to_map: np.ndarray | None,
    shell_boxes: np.ndarray,
    mapping_occupied: np.ndarray | None = None,
    margin: float = OUTSIDE_MARGIN,
) -> OutsideRoom:
    """How many of a map's occupied voxels (bool [x, y, z] on the map-frame grid of `origin`,
    `voxel_size`, `world_to_map`) have centres more than `margin` beyond the room's shell, given as
    world-frame boxes (B, 2, 3) whose union is the room's interior grown by its walls, floor and
    ceiling (`distance_beyond_boxes`). `mapping_occupied`, on the same grid: the voxels depth mapping
    alone made occupied (for a gated map: occupied and observed by depth), counted the same way."""
    if margin < 0:
        raise ValueError(f"margin must be >= 0 (got {margin})")
    beyond = distance_beyond_boxes(occupied_centres_world(occupied, origin, voxel_size, world_to_map), shell_boxes)
    mapping: dict[str, int] = {}
    if mapping_occupied is not None:
        mapping_occupied = np.asarray(mapping_occupied, dtype=bool)
        if mapping_occupied.shape != np.shape(occupied):
            raise ValueError(f"mapping_occupied {mapping_occupied.shape} must match occupied {np.shape(occupied)}")
        mapping_beyond = distance_beyond_boxes(
            occupied_centres_world(mapping_occupied, origin, voxel_size, world_to_map), shell_boxes)
        mapping = {"mapping_occupied": len(mapping_beyond), "mapping_outside": int((mapping_beyond > margin).sum())}
    return OutsideRoom(
        margin=float(margin),
        occupied=len(beyond),
        outside=int((beyond > margin).sum()),
        farthest=float(beyond.max()) if len(beyond) else 0.0,
        **mapping,
    )


def trust_markdown(objects: ObjectTrust | None, outside: OutsideRoom | None, digits: int = 3) -> str:
    """A two-column markdown table of the label-trust numbers that are given."""
    lines = ["| Label trust | |", "|---|---|"]
    if objects is not None:
        lines += [
            f"| objects with >= {objects.min_voxels} occupied voxels / in the room | "
            f"{int(objects.scored.sum())} / {objects.objects} |",
            f"| mean majority share (1 = one object, one label) | {_cell(objects.mean_majority_share, digits)} |",
            f"| objects whose majority label is their class | {_cell(objects.majority_correct, digits)} |",
        ]
    if outside is not None:
        cm = f"{outside.margin * 100:g} cm"
        lines.append(f"| occupied voxels > {cm} beyond the room's shell | {_cell(outside.share, digits)} "
                     f"({outside.outside} of {outside.occupied}, farthest {outside.farthest:.2f} m) |")
        if outside.mapping_occupied is not None:
            lines.append(f"| mapping-only voxels > {cm} beyond the room's shell | "
                         f"{_cell(outside.mapping_share, digits)} ({outside.mapping_outside} of "
                         f"{outside.mapping_occupied}) |")
    return "\n".join(lines)


def _mean(values: np.ndarray) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _ratio(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
