"""The shipped completion weights on fixed held-out sub-maps.

tests/data/heldout_submaps.npz (shard format): the first sub-map of each of the first six test-split
rooms of the training data (seeds 1013, 1027, 1037, 1040, 1042, 1062; the test split never enters
training). Made by our front-end from 1-in-200 skip-frame scans, with the simulator's ground truth
on each sub-map's grid. Thresholds stated: mean IoU over all voxels above 0.25 and class-agnostic
geometric IoU on the unknown voxels above 0.3 (measured when shipped: 0.345 and 0.405; the whole
test split: 0.342 and 0.394, docs/RESULTS.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from scfusion_ti.completion.evaluate import report, split_confusions
from scfusion_ti.completion.predictor import load_completer
from scfusion_ti.completion.shards import read_shard
from scfusion_ti.config import NetworkConfig

HELD_OUT = Path(__file__).resolve().parent / "data" / "heldout_submaps.npz"


@pytest.fixture(scope="module")
def scores() -> dict:
    torch.set_num_threads(2)
    batch = read_shard(HELD_OUT)
    assert len(batch) == 6 and set(batch.room_seed.tolist()) == {1013, 1027, 1037, 1040, 1042, 1062}
    return report(split_confusions(load_completer(NetworkConfig()), [batch]))


def test_the_shipped_weights_complete_unknown_space_geometrically(scores: dict) -> None:
    geometric = scores["geometric_unknown"]
    # Measured on these 6 boxes: the shipped plan2d network (its third stage, 2026-12-25) IoU 0.354
    # (precision 0.673, recall 0.427; mean IoU 0.398); its second cosine 0.318 (0.707 / 0.366; mean
    # IoU 0.389); its first 5,000 steps 0.299 (0.754 / 0.332);
    # the paper-arch weights 0.405 (0.674 / 0.504): the CPU-sized network completes less of the
    # unknown space, more precisely (docs/RESULTS.md, "A network sized for this CPU").
    assert geometric["IoU"] > 0.3 and geometric["Precision"] > 0.5


def test_the_shipped_weights_label_held_out_rooms_above_the_stated_threshold(scores: dict) -> None:
    assert scores["regions"]["all"]["mean_iou"] > 0.25
    # Depth-observed voxels are easier than the unknown ones, as in the paper's table 4.
    assert scores["regions"]["observed"]["mean_iou"] > scores["regions"]["unknown"]["mean_iou"]
    confusion = np.array(scores["confusion"]["all"])
    assert confusion.sum() == 6 * 64**3
