"""Voxel classification metrics as plain numpy (DESIGN.md section 6, SSCNet's convention).

Everything derives from ONE confusion matrix accumulated over a whole test set (rows: ground
truth, columns: prediction): per-class IoU, precision and recall, their mean over the non-empty
classes present in the ground truth, and the class-agnostic geometric scores (occupied = label != 0).
Classes absent from the ground truth get NaN, so they can neither help nor hurt a mean.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from scfusion_ti.labels import EMPTY, NAMES, NUM_CLASSES

# Column headers of the paper's tables 1 and 4, for the classes 1..11.
TABLE_COLUMNS: tuple[str, ...] = (
    "Ceiling", "Floor", "Wall", "Window", "Chair", "Bed", "Sofa", "Table", "TV", "Furni", "Object",
)
METRICS: tuple[str, ...] = ("IoU", "Precision", "Recall")
assert len(TABLE_COLUMNS) == NUM_CLASSES - 1 and NAMES[EMPTY] == "empty"


def confusion_matrix(truth: np.ndarray, prediction: np.ndarray, num_classes: int = NUM_CLASSES,
                     mask: np.ndarray | None = None) -> np.ndarray:
    """(num_classes, num_classes) int64 counts, [truth, prediction], over the voxels where `mask`."""
    truth = np.asarray(truth)
    prediction = np.asarray(prediction)
    if truth.shape != prediction.shape:
        raise ValueError(f"truth {truth.shape} and prediction {prediction.shape} differ in shape")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != truth.shape:
            raise ValueError(f"mask {mask.shape} does not match the labels {truth.shape}")
        truth, prediction = truth[mask], prediction[mask]
    truth = truth.reshape(-1).astype(np.int64)
    prediction = prediction.reshape(-1).astype(np.int64)
    for name, labels in (("truth", truth), ("prediction", prediction)):
        if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(f"{name} labels must be in [0, {num_classes - 1}]")
    counts = np.bincount(truth * num_classes + prediction, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


def class_scores(confusion: np.ndarray) -> dict[str, np.ndarray]:
    """Per-class "IoU", "Precision", "Recall" (float64, length C); NaN where the class is absent
    from the ground truth. A present class never predicted has precision 0."""
    confusion = np.asarray(confusion, dtype=np.float64)
    true_positive = np.diag(confusion)
    in_truth = confusion.sum(axis=1)
    in_prediction = confusion.sum(axis=0)
    present = in_truth > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = true_positive / (in_truth + in_prediction - true_positive)
        precision = np.where(in_prediction > 0, true_positive / in_prediction, 0.0)
        recall = true_positive / in_truth
    return {name: np.where(present, values, np.nan) for name, values in
            (("IoU", iou), ("Precision", precision), ("Recall", recall))}


def present_classes(confusion: np.ndarray, include_empty: bool = False) -> np.ndarray:
    """Indices of the classes with ground-truth voxels (without empty unless asked)."""
    present = np.flatnonzero(np.asarray(confusion).sum(axis=1) > 0)
    return present if include_empty else present[present != EMPTY]


def mean_over_present(values: np.ndarray, confusion: np.ndarray) -> float:
    """Mean of per-class `values` over the non-empty classes present in the ground truth (NaN if none)."""
    classes = present_classes(confusion)
    return float(np.mean(np.asarray(values)[classes])) if classes.size else math.nan


def mean_iou(confusion: np.ndarray) -> float:
    return mean_over_present(class_scores(confusion)["IoU"], confusion)


def occupancy_confusion(confusion: np.ndarray) -> np.ndarray:
    """The 2x2 [empty, occupied] confusion matrix implied by a class confusion matrix."""
    confusion = np.asarray(confusion)
    occupied = np.arange(confusion.shape[0]) != EMPTY
    return np.array([
        [confusion[~occupied][:, ~occupied].sum(), confusion[~occupied][:, occupied].sum()],
        [confusion[occupied][:, ~occupied].sum(), confusion[occupied][:, occupied].sum()],
    ], dtype=np.int64)


def geometric_scores(confusion: np.ndarray) -> dict[str, float]:
    """Class-agnostic IoU, precision and recall of "occupied" (label != 0)."""
    (_, false_positive), (false_negative, true_positive) = occupancy_confusion(confusion).astype(np.float64)

    def ratio(numerator: float, denominator: float) -> float:
        return numerator / denominator if denominator > 0 else math.nan

    return {
        "IoU": ratio(true_positive, true_positive + false_positive + false_negative),
        "Precision": ratio(true_positive, true_positive + false_positive),
        "Recall": ratio(true_positive, true_positive + false_negative),
    }


def scores_table(confusion: np.ndarray) -> dict[str, dict[str, float | None]]:
    """The paper's table layout: {metric: {"Ceiling": v, ..., "Object": v, "Mean": v}}; None for
    a class absent from the ground truth (JSON-ready)."""
    scores = class_scores(confusion)
    table: dict[str, dict[str, float | None]] = {}
    for metric in METRICS:
        row: dict[str, float | None] = {}
        for label, column in enumerate(TABLE_COLUMNS, start=1):
            value = scores[metric][label]
            row[column] = None if math.isnan(value) else float(value)
        mean = mean_over_present(scores[metric], confusion)
        row["Mean"] = None if math.isnan(mean) else mean
        table[metric] = row
    return table


def markdown_table(table: Mapping[str, Mapping[str, float | None]], first_header: str = "Metric",
                   digits: int = 3) -> str:
    """Rows of `table` as a Markdown table; None shows as '-'."""
    columns = list(next(iter(table.values())).keys())
    lines = [
        "| " + " | ".join([first_header, *columns]) + " |",
        "|" + "---|" * (len(columns) + 1),
    ]
    for name, row in table.items():
        cells = ["-" if row[c] is None else f"{row[c]:.{digits}f}" for c in columns]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines)
