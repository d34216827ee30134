"""Voxel metrics against a hand-computed confusion matrix."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from scfusion_ti.evaluation.metrics import (
    TABLE_COLUMNS,
    class_scores,
    confusion_matrix,
    geometric_scores,
    markdown_table,
    mean_iou,
    occupancy_confusion,
    present_classes,
    scores_table,
)

# Ten voxels. Truth:      0 0 0 2 2 2 3 3 5 5
#             Prediction: 0 2 0 2 2 0 3 2 0 0
TRUTH = np.array([0, 0, 0, 2, 2, 2, 3, 3, 5, 5], dtype=np.uint8).reshape(2, 5)
PREDICTION = np.array([0, 2, 0, 2, 2, 0, 3, 2, 0, 0], dtype=np.uint8).reshape(2, 5)


def test_confusion_matrix_equals_the_hand_count() -> None:
    confusion = confusion_matrix(TRUTH, PREDICTION)
    expected = np.zeros((12, 12), np.int64)
    expected[0, 0], expected[0, 2] = 2, 1
    expected[2, 2], expected[2, 0] = 2, 1
    expected[3, 3], expected[3, 2] = 1, 1
    expected[5, 0] = 2
    np.testing.assert_array_equal(confusion, expected)


def test_per_class_scores_and_the_mean_over_present_classes() -> None:
    scores = class_scores(confusion_matrix(TRUTH, PREDICTION))
    # class 2: TP 2, FP 2 (one 0, one 3 predicted as 2), FN 1 -> IoU 2/5, precision 2/4, recall 2/3
    # class 3: TP 1, FP 0, FN 1 -> IoU 1/2, precision 1, recall 1/2
    # class 5: TP 0, never predicted -> IoU 0, precision 0, recall 0
    assert scores["IoU"][2] == pytest.approx(0.4) and scores["IoU"][3] == pytest.approx(0.5)
    assert scores["Precision"][2] == pytest.approx(0.5) and scores["Precision"][3] == pytest.approx(1.0)
    assert scores["Recall"][2] == pytest.approx(2 / 3) and scores["Recall"][3] == pytest.approx(0.5)
    assert scores["IoU"][5] == 0 and scores["Precision"][5] == 0 and scores["Recall"][5] == 0
    assert scores["IoU"][0] == pytest.approx(2 / 6)  # empty: TP 2, FP 3, FN 1
    assert all(math.isnan(scores["IoU"][c]) for c in (1, 4, 6, 7, 8, 9, 10, 11))  # absent classes
    confusion = confusion_matrix(TRUTH, PREDICTION)
    np.testing.assert_array_equal(present_classes(confusion), [2, 3, 5])
    assert mean_iou(confusion) == pytest.approx((0.4 + 0.5 + 0.0) / 3)  # empty is not in the mean


def test_mask_selects_voxels_and_matrices_add_up() -> None:
    mask = np.zeros_like(TRUTH, dtype=bool)
    mask[0, :3] = True
    inside = confusion_matrix(TRUTH, PREDICTION, mask=mask)
    assert inside.sum() == 3 and inside[0, 0] == 2 and inside[0, 2] == 1
    total = inside + confusion_matrix(TRUTH, PREDICTION, mask=~mask)
    np.testing.assert_array_equal(total, confusion_matrix(TRUTH, PREDICTION))


def test_geometric_scores_collapse_classes_to_occupied() -> None:
    confusion = confusion_matrix(TRUTH, PREDICTION)
    # occupied truth: voxels 3..9 (7); occupied prediction: voxels 1, 3, 4, 6, 7 (5)
    # both: 3, 4, 6, 7 -> TP 4, FP 1, FN 3
    np.testing.assert_array_equal(occupancy_confusion(confusion), [[2, 1], [3, 4]])
    scores = geometric_scores(confusion)
    assert scores["IoU"] == pytest.approx(4 / 8)
    assert scores["Precision"] == pytest.approx(4 / 5)
    assert scores["Recall"] == pytest.approx(4 / 7)


def test_one_matrix_over_a_set_is_not_the_mean_of_per_item_scores() -> None:
    # Two "sub-maps": the accumulated IoU of class 2 is 1/3, the mean of per-sub-map IoUs would be 1/2.
    first = confusion_matrix(np.array([2, 2]), np.array([2, 2]))
    second = confusion_matrix(np.array([2, 0, 0, 0]), np.array([0, 2, 2, 2]))
    assert class_scores(first + second)["IoU"][2] == pytest.approx(2 / 6)


def test_table_layout_and_markdown() -> None:
    table = scores_table(confusion_matrix(TRUTH, PREDICTION))
    assert list(table) == ["IoU", "Precision", "Recall"]
    assert list(table["IoU"]) == [*TABLE_COLUMNS, "Mean"]
    assert TABLE_COLUMNS[0] == "Ceiling" and TABLE_COLUMNS[-1] == "Object"
    assert table["IoU"]["Floor"] == pytest.approx(0.4) and table["IoU"]["Ceiling"] is None
    assert table["Precision"]["Mean"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    json.dumps(table)  # JSON-ready: no NaN
    text = markdown_table(table).splitlines()
    assert text[0] == "| Metric | " + " | ".join([*TABLE_COLUMNS, "Mean"]) + " |"
    assert text[2].startswith("| IoU | - | 0.400 | 0.500 | - | 0.000 |")
    assert len(text) == 5


def test_bad_labels_are_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(np.zeros(3, np.uint8), np.zeros(4, np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 11\]"):
        confusion_matrix(np.array([12]), np.array([0]))
