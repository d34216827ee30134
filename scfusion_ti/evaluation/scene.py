"""Scene-level evaluation of a run's map against a room's ground truth (DESIGN.md section 6).

The map lives in the map frame (y up) on its own grid; the ground truth in the recorded world frame
on another. Nothing assumes the grids coincide: every ground-truth voxel centre is brought into the
map frame through `world_to_map` and looked up in the map's grid (nearest voxel containing it).

"-f" scores the whole occupancy (ground truth with filled solids); "-s" reduces both sides to their
surface shells first (occupied voxels with a 6-neighbour that is not occupied). Class-agnostic
geometric IoU is reported on all voxels and on the voxels depth never observed.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.metrics import TABLE_COLUMNS, confusion_matrix, geometric_scores, scores_table
from scfusion_ti.map_states import STATE_OCCUPIED
from scfusion_ti.text import printable


@dataclass(frozen=True)
class VoxelGrid:
    """Labels on an axis-aligned grid: voxel (i, j, k) spans origin + [i, i+1) * voxel_size."""

    label: np.ndarray  # uint8 [x, y, z]
    origin: np.ndarray  # float64[3], min corner of voxel [0, 0, 0]
    voxel_size: float

    def centres(self) -> np.ndarray:
        """(X, Y, Z, 3) float64 voxel centres."""
        axes = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size for a, n in enumerate(self.label.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


@dataclass(frozen=True)
class MapPrediction:
    """What a run predicts, on the map's grid in the map frame."""

    label: np.ndarray  # uint8 [x, y, z]; 0 where unlabelled
    occupied: np.ndarray  # bool [x, y, z]
    observed: np.ndarray  # bool [x, y, z]: depth weight >= 2
    origin: np.ndarray  # float64[3], map frame
    voxel_size: float
    world_to_map: np.ndarray  # float64[4, 4]


def load_ground_truth(path: Path) -> VoxelGrid:
    """A `gt_voxels.npz` (label, origin, voxel_size in the recorded world frame)."""
    arrays = _load_npz(path, ("label", "origin", "voxel_size"))
    label = arrays["label"]
    if label.ndim != 3:
        raise UserError(f"{path}: 'label' must be a 3-D grid (got shape {label.shape})")
    return VoxelGrid(label.astype(np.uint8), arrays["origin"].astype(np.float64), float(arrays["voxel_size"]))


def load_map_prediction(path: Path, fusion_mode: str = "gated") -> MapPrediction:
    """A run's `map.npz`. For the naive baseline the prediction is its separate label map wherever a
    sub-map was completed (completion stamp set), and the depth map's occupancy elsewhere."""
    keys = ("state", "label", "observed", "completion_stamp", "origin", "voxel_size", "world_to_map")
    return map_prediction_from_arrays(_load_npz(path, keys + (("naive_label",) if fusion_mode == "naive" else ())),
                                      fusion_mode)


def map_prediction_from_arrays(arrays: dict[str, np.ndarray], fusion_mode: str = "gated") -> MapPrediction:
    """`load_map_prediction` of map.npz arrays already in memory (`SCFusion.export()`)."""
    occupied = arrays["state"] == STATE_OCCUPIED
    label = arrays["label"].astype(np.uint8)
    if fusion_mode == "naive":
        completed = arrays["completion_stamp"] >= 0
        naive = arrays["naive_label"].astype(np.uint8)
        occupied = np.where(completed, naive != 0, occupied)
        label = np.where(completed, naive, 0).astype(np.uint8)
    label = np.where(occupied, label, 0).astype(np.uint8)
    return MapPrediction(
        label=label,
        occupied=occupied,
        observed=arrays["observed"].astype(bool),
        origin=arrays["origin"].astype(np.float64),
        voxel_size=float(arrays["voxel_size"]),
        world_to_map=arrays["world_to_map"].astype(np.float64),
    )


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not Path(path).is_file():
        raise UserError(f"{printable(path)}: file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [key for key in keys if key not in data.files]
            if missing:
                raise UserError(f"{printable(path)}: missing key(s) {', '.join(missing)}")
            return {key: data[key] for key in keys}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        # A truncated or damaged file: BadZipFile (no central directory), zlib.error or EOFError (a
        # member cut short), ValueError (a bad array header).
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(f"{printable(path)}: not a readable .npz, truncated or damaged ({reason})") from None


def sample_on_grid(prediction: MapPrediction, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """The prediction's label, occupancy and observed flag at every voxel centre of `grid` (world
    frame). Centres outside the map's crop read as unlabelled, not occupied, not observed."""
    centres_map = grid.centres() @ prediction.world_to_map[:3, :3].T + prediction.world_to_map[:3, 3]
    index = np.floor((centres_map - prediction.origin) / prediction.voxel_size).astype(np.int64)
    inside = np.all((index >= 0) & (index < np.array(prediction.label.shape)), axis=-1)
    i, j, k = (np.where(inside, index[..., axis], 0) for axis in range(3))
    return {
        "label": np.where(inside, prediction.label[i, j, k], 0).astype(np.uint8),
        "occupied": inside & prediction.occupied[i, j, k],
        "observed": inside & prediction.observed[i, j, k],
    }


def surface_shell(occupied: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one 6-neighbour that is not occupied (outside the grid counts
    as not occupied)."""
    occupied = np.asarray(occupied, dtype=bool)
    padded = np.pad(occupied, 1, constant_values=False)
    interior = np.ones_like(occupied)
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return occupied & ~interior


@dataclass(frozen=True)
class SceneConfusions:
    """Everything a scene score is computed from, so scores over many rooms can be accumulated."""

    filled: np.ndarray  # class confusion, whole occupancy ("-f")
    surface: np.ndarray  # class confusion, surface shells ("-s")
    geometry_all: np.ndarray  # 2x2 occupancy confusion, all voxels
    geometry_unobserved: np.ndarray  # 2x2 occupancy confusion, voxels depth never observed

    def __add__(self, other: "SceneConfusions") -> "SceneConfusions":
        return SceneConfusions(*(a + b for a, b in zip(self.as_tuple(), other.as_tuple())))

    def as_tuple(self) -> tuple[np.ndarray, ...]:
        return (self.filled, self.surface, self.geometry_all, self.geometry_unobserved)


def scene_confusions(truth: VoxelGrid, prediction: MapPrediction) -> SceneConfusions:
    sampled = sample_on_grid(prediction, truth)
    truth_occupied = truth.label != 0
    truth_shell = surface_shell(truth_occupied)
    predicted_shell = surface_shell(sampled["occupied"])
    unobserved = ~sampled["observed"]
    return SceneConfusions(
        filled=confusion_matrix(truth.label, sampled["label"]),
        surface=confusion_matrix(
            np.where(truth_shell, truth.label, 0), np.where(predicted_shell, sampled["label"], 0)
        ),
        geometry_all=confusion_matrix(truth_occupied.astype(np.uint8), sampled["occupied"].astype(np.uint8), 2),
        geometry_unobserved=confusion_matrix(
            truth_occupied.astype(np.uint8), sampled["occupied"].astype(np.uint8), 2, mask=unobserved
        ),
    )


def scene_scores(confusions: SceneConfusions) -> dict[str, Any]:
    """JSON-ready: per-class tables for -s and -f (the paper's table 2 rows), their mean IoUs, and the
    class-agnostic geometric IoU, precision and recall on all voxels and on those depth never observed."""
    surface, filled = scores_table(confusions.surface), scores_table(confusions.filled)
    return {
        "surface": surface,
        "filled": filled,
        "mean_iou": {"surface": surface["IoU"]["Mean"], "filled": filled["IoU"]["Mean"]},
        "geometric": {
            "all": _geometric(confusions.geometry_all),
            "unobserved": _geometric(confusions.geometry_unobserved),
        },
    }


def _geometric(occupancy_confusion: np.ndarray) -> dict[str, float | None]:
    # A 2x2 [empty, occupied] confusion is a class confusion whose only non-empty class is 1.
    return {key: _none_if_nan(value) for key, value in geometric_scores(occupancy_confusion).items()}


def _none_if_nan(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


def table2_markdown(results: dict[str, dict[str, Any]], digits: int = 3) -> str:
    """The paper's table 2 layout: a row per method for -s, then for -f (per-class IoU and mean),
    with the class-agnostic geometric IoUs (all voxels, voxels depth never observed) as last columns."""
    header = ["Method", *TABLE_COLUMNS, "Mean", "Geo IoU", "Geo IoU unobs."]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for suffix, key in (("-s", "surface"), ("-f", "filled")):
        for method, scores in results.items():
            iou = scores[key]["IoU"]
            cells = [_cell(iou[column], digits) for column in (*TABLE_COLUMNS, "Mean")]
            geometric = scores["geometric"]
            extra = ["", ""]
            if key == "filled":  # geometry is one number per run; shown once, on the -f row
                extra = [_cell(geometric["all"]["IoU"], digits), _cell(geometric["unobserved"]["IoU"], digits)]
            lines.append("| " + " | ".join([f"{method} ({suffix})", *cells, *extra]) + " |")
    return "\n".join(lines)


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
