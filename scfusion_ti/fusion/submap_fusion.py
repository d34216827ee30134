"""A completed box back into the map (DESIGN.md section 5; paper section 3.2.3).

Mode `gated` (the paper's state-gated rules), per voxel of the box, with the map voxel's state
(unknown: w == 0; empty: w > 0, L <= 0; occupied: w > 0, L > 0):

- predicted empty (label 0), or empty in the map: nothing fused (map-empty ones are `discarded`);
- unknown or occupied: the label fused with the prediction's confidence c against the voxel's
  label and weight W (same label W += c; different and W >= c, W -= c, label kept, ties keep;
  different and W < c, label = l, W = c - W; W clamped to fusion.label_weight_max); with
  fusion.border_voxels > 0 (ours), c is first scaled down towards the box's side faces (`border_factors`);
- unknown: also occupancy at p = fusion.completion_probability (L += log2(p / (1 - p))) and depth
  weight fusion.completion_weight, so the voxel becomes occupied but not observed by depth (w < 2).
  Depth-observed voxels (w >= 2) never change occupancy or depth weight.

Mode `naive` (the paper's baseline): the prediction overwrites the separate `naive_label` field at
every allocated voxel of the box; no gating, no confidence, main label and occupancy untouched.

Both modes first allocate the unallocated blocks (inside the extent) where the prediction has an
occupied voxel, the space the camera never reached, and set the completion stamp (ours) of every
allocated voxel of the box, those blocks included, to the frame at which the box was extracted:
stamping only predicted-occupied voxels would leave a box's predicted-empty voxels stale forever,
so the box would stay due.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.kernels import fusion as kernels
from scfusion_ti.kernels.submap import anchor_vector
from scfusion_ti.labels import NUM_CLASSES

if TYPE_CHECKING:
    from scfusion_ti.config import FusionConfig, SensorModelConfig
    from scfusion_ti.mapping import OccupancyMap

FUSION_MODES = ("gated", "naive")


@dataclass(frozen=True)
class FusionCounts:
    """labelled: voxels whose label (naive: naive_label) got a predicted non-empty label;
    completed: unknown voxels made occupied; discarded: voxels predicted occupied but empty in the
    map; blocks_allocated: blocks the prediction allocated. Predicted-empty voxels count in none."""

    labelled: int
    completed: int
    discarded: int
    blocks_allocated: int


@functools.lru_cache(maxsize=4)
def border_factors(size: int, border_voxels: int, border_weight: float) -> np.ndarray:
    """(size, 1, size) float32 label-confidence factors of a box (fusion.border_voxels): 1 at least
    border_voxels voxels inside from the four side faces, falling linearly to border_weight at a face
    (the lesser of the x and z ramps). The top and bottom faces keep 1: a box spans the floor to the
    ceiling, so its vertical context is whole. Read-only: shared by every fusion."""
    distance = np.minimum(np.arange(size), np.arange(size)[::-1])  # voxels to the nearer face, 0 at it
    ramp = border_weight + (1.0 - border_weight) * np.minimum(distance / border_voxels, 1.0)
    factors = np.minimum(ramp[:, None], ramp[None, :]).astype(np.float32)[:, None, :]
    factors.flags.writeable = False
    return factors


def fuse_submap(
    occupancy_map: OccupancyMap,
    anchor: np.ndarray,
    labels: np.ndarray,
    confidence: np.ndarray | None,
    frame: int,
    settings: FusionConfig,
    sensor_model: SensorModelConfig,
    mode: str | None = None,
) -> FusionCounts:
    """Fuse a prediction into the box at `anchor` (module docstring). labels: uint8 (S, S, S) ids
    0..11 indexed [x, y, z] like the extracted input, a cube whose side S is the box's (submap.size);
    confidence: float32 (S, S, S) softmax value of each label, in [0, 1] (unused, may be None, in
    naive mode); frame: the box's ExtractedSubmap.frame, written as completion stamp; settings: the
    fusion section (completion_probability, completion_weight, label_weight_max, mode);
    sensor_model: the depth sensor model the map was built with (its log-odds range bounds the
    completed occupancy, and completion_weight must stay below its observed_weight); mode:
    default settings.mode."""
    mode = settings.mode if mode is None else mode
    assert mode in FUSION_MODES, f"fusion mode must be one of {FUSION_MODES} (got {mode!r})"
    anchor = np.asarray(anchor, dtype=np.int32).reshape(-1)
    assert anchor.shape == (3,), "anchor must be int[3]"
    labels = np.ascontiguousarray(labels)
    assert labels.ndim == 3 and len(set(labels.shape)) == 1 and labels.dtype == np.uint8, (
        f"labels must be a uint8 cube (S, S, S) (got {labels.dtype} {labels.shape})"
    )
    assert int(labels.max(initial=0)) < NUM_CLASSES, f"label ids must be 0..{NUM_CLASSES - 1}"
    counts = np.zeros(kernels.NUM_COUNTS, np.int32)
    at = anchor_vector(anchor)
    kernels.allocate_predicted_blocks(occupancy_map, at, labels, counts)
    if mode == "naive":
        kernels.fuse_naive(occupancy_map, at, labels, int(frame), counts)
    else:
        assert confidence is not None, "gated fusion needs the prediction's confidence"
        confidence = np.ascontiguousarray(confidence)
        assert confidence.shape == labels.shape and confidence.dtype == np.float32, "confidence: float32, labels' shape"
        if settings.border_voxels > 0:
            confidence = confidence * border_factors(labels.shape[0], settings.border_voxels, settings.border_weight)
        p = settings.completion_probability
        weight = settings.completion_weight
        assert float(weight).is_integer() and 0 < weight < sensor_model.observed_weight, (
            "fusion.completion_weight must be a whole number below sensor_model.observed_weight (uint8 weight)"
        )
        kernels.fuse_gated(
            occupancy_map, at, labels, confidence, int(frame), math.log2(p / (1.0 - p)), int(weight),
            settings.label_weight_max, sensor_model.log_odds_min, sensor_model.log_odds_max, counts,
        )
    return FusionCounts(
        labelled=int(counts[kernels.LABELLED]),
        completed=int(counts[kernels.COMPLETED]),
        discarded=int(counts[kernels.DISCARDED]),
        blocks_allocated=int(counts[kernels.BLOCKS_ALLOCATED]),
    )
