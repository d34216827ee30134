"""The completion worker hands the network's softmax of a box to that box's CRF job, and to no other
(crf.network_weight > 0); without it the CRF falls back to the map's unary. No Taichi: the worker
runs numpy and torch only."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from scfusion_ti import crf
from scfusion_ti.backend.messages import CRFDone, CRFJob, NetworkDone, NetworkJob, Ticket
from scfusion_ti.backend.worker import CompletionWorker
from scfusion_ti.config import CRFConfig
from scfusion_ti.fusion import CRFSnapshot
from scfusion_ti.labels import NUM_CLASSES

SIZE = 8
W_MAX = 10.0


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray
    softmax: np.ndarray | None = None


class SoftmaxCompleter:
    """A softmax that strongly prefers label 7 in the box's x < 4 half, label 2 elsewhere."""

    def __init__(self) -> None:
        self.asked_for_softmax: list[bool] = []

    def complete(self, submap: np.ndarray, with_softmax: bool = False) -> Prediction:
        self.asked_for_softmax.append(with_softmax)
        softmax = np.full((NUM_CLASSES, SIZE, SIZE, SIZE), 0.01, np.float32)
        softmax[7, :4], softmax[2, 4:] = 0.89, 0.89
        return Prediction(softmax.argmax(0).astype(np.uint8), softmax.max(0), softmax if with_softmax else None)


def snapshot() -> CRFSnapshot:
    labels = np.full((SIZE,) * 3, 5, np.uint8)  # the map says 5 everywhere, weakly
    return CRFSnapshot(np.zeros(3, np.int32), labels, np.full(labels.shape, 0.3, np.float32),
                       np.ones(labels.shape, bool))


def run_jobs(config: CRFConfig, completer, crf_ticket_number: int) -> tuple[NetworkDone, CRFDone]:
    worker = CompletionWorker(completer, config, W_MAX, SIZE)
    worker.start()
    try:
        network_ticket = Ticket(0, (0, 0, 0), 0, 0)
        worker.submit(NetworkJob(network_ticket, np.zeros((2, SIZE, SIZE, SIZE), np.float32)))
        worker.submit(CRFJob(Ticket(crf_ticket_number, (0, 0, 0), 0, 0), snapshot()))
        network_done, crf_done = worker.wait(30), worker.wait(30)
    finally:
        worker.close()
    assert isinstance(network_done, NetworkDone) and isinstance(crf_done, CRFDone)
    return network_done, crf_done


CONFIG = CRFConfig(enabled=True, network_weight=1.0, confidence_unit=1.0, weight=0.1)


def test_the_crf_of_the_box_just_completed_uses_its_softmax():
    completer = SoftmaxCompleter()
    _, done = run_jobs(CONFIG, completer, crf_ticket_number=0)
    assert completer.asked_for_softmax == [True]
    box = snapshot()
    softmax = completer.complete(np.zeros(1), with_softmax=True).softmax
    expected = crf.regularize(box.labels, box.label_weight, box.node_mask, CONFIG, W_MAX, network_softmax=softmax)
    np.testing.assert_array_equal(done.result.labels, expected.labels)
    np.testing.assert_array_equal(done.result.weight, expected.weight)
    # The network's evidence (0.89 against 0.3 of the map) really moved the labels.
    assert (done.result.labels[:4] == 7).all() and (done.result.labels[4:] == 2).all()


def test_another_boxs_crf_never_gets_that_softmax():
    _, done = run_jobs(CONFIG, SoftmaxCompleter(), crf_ticket_number=1)
    box = snapshot()
    expected = crf.regularize(box.labels, box.label_weight, box.node_mask, CONFIG, W_MAX)
    np.testing.assert_array_equal(done.result.labels, expected.labels)
    assert (done.result.labels == 5).all()


@pytest.mark.parametrize("network_weight", [0.0, 1.0])
def test_the_softmax_is_asked_for_only_when_the_crf_uses_it(network_weight):
    completer = SoftmaxCompleter()
    run_jobs(CRFConfig(enabled=True, network_weight=network_weight), completer, crf_ticket_number=0)
    assert completer.asked_for_softmax == [network_weight > 0]
