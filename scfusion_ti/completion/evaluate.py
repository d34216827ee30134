"""Sub-map evaluation: confusion matrices of a Completer's labels over a split, per region.

Regions (by the input's unknown mask): "all" voxels, "observed" (mask 0) and "unknown" (mask 1).
One confusion matrix per region is accumulated over the whole split (SSCNet's convention).
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import numpy as np

from scfusion_ti.completion.predictor import Completer
from scfusion_ti.completion.shards import SubmapBatch
from scfusion_ti.evaluation.metrics import confusion_matrix, geometric_scores, mean_iou, scores_table
from scfusion_ti.labels import NUM_CLASSES

REGIONS: tuple[str, ...] = ("all", "observed", "unknown")


def empty_confusions() -> dict[str, np.ndarray]:
    return {region: np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64) for region in REGIONS}


def accumulate(confusions: dict[str, np.ndarray], target: np.ndarray, prediction: np.ndarray,
               unknown: np.ndarray) -> None:
    unknown = unknown.astype(bool)
    confusions["all"] += confusion_matrix(target, prediction)
    confusions["observed"] += confusion_matrix(target, prediction, mask=~unknown)
    confusions["unknown"] += confusion_matrix(target, prediction, mask=unknown)


def split_confusions(completer: Completer, batches: Iterable[SubmapBatch],
                     on_submap: Callable[[], None] | None = None) -> dict[str, np.ndarray]:
    confusions = empty_confusions()
    for batch in batches:
        for index in range(len(batch)):
            labels = completer.complete(batch.network_input(index)).labels
            accumulate(confusions, batch.target[index], labels, batch.unknown[index])
            if on_submap is not None:
                on_submap()
    return confusions


def report(confusions: dict[str, np.ndarray]) -> dict:
    """JSON-ready: per region the paper's table layout, the mean IoU and the voxel count; plus the
    class-agnostic geometric scores on the unknown voxels."""
    return {
        "regions": {
            region: {
                "table": scores_table(confusion),
                "mean_iou": _finite_or_none(mean_iou(confusion)),
                "voxels": int(confusion.sum()),
            }
            for region, confusion in confusions.items()
        },
        "geometric_unknown": {k: _finite_or_none(v) for k, v in geometric_scores(confusions["unknown"]).items()},
        "confusion": {region: confusion.tolist() for region, confusion in confusions.items()},
    }


def _finite_or_none(value: float) -> float | None:
    return None if math.isnan(value) else float(value)
