"""A small gated network memorises two blocky sub-maps: the whole training path can learn."""

from __future__ import annotations

from typing import Iterator

import numpy as np
import pytest
import torch

from scfusion_ti.completion.predictor import Completer
from scfusion_ti.completion.synthetic import blocky_submaps
from scfusion_ti.completion.trainer import Trainer
from scfusion_ti.evaluation.metrics import confusion_matrix, mean_iou, present_classes

pytestmark = pytest.mark.slow  # every case here is a long end-to-end run (make test-fast skips them)

STEPS = 60  # mean IoU 0.95 at 40 steps, 0.986 from 50 on (1 or 2 threads)


@pytest.fixture
def one_thread() -> Iterator[None]:
    # One thread: the same numbers on a busy machine, and no spin-waiting against other jobs.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_tiny_model_overfits_two_submaps(one_thread: None) -> None:
    data = blocky_submaps(2, 16, seed=3)
    inputs = np.stack([data.network_input(i) for i in range(2)])
    target = data.target.astype(np.int64)
    trainer = Trainer("gated", 0.5, lr=3e-3, betas=(0.9, 0.999), seed=0)

    def score() -> tuple[float, np.ndarray]:
        completer = Completer(trainer.generator)
        confusion = sum(confusion_matrix(target[i], completer.complete(inputs[i]).labels) for i in range(2))
        return mean_iou(confusion), confusion

    before, _ = score()
    first = trainer.step([(inputs, target)])
    for _ in range(STEPS - 1):
        last = trainer.step([(inputs, target)])
    after, confusion = score()
    assert len(present_classes(confusion)) >= 3  # floor, wall and at least one box class
    assert before < 0.5
    assert last.nll < 0.2 * first.nll
    assert after >= 0.9, f"mean IoU {after:.3f} after {STEPS} steps"
