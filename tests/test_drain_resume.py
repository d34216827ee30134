"""A run stopped while it completes its queued sub-maps (the final drain) resumes without losing
them (issue 32, item 8): run.json's resume point records the due boxes not completed yet, in the
order they would have been completed, the resumed run puts them back, and, with no frame left to
read, completes them and writes the map an uninterrupted run makes, bit for bit.

Before, such a run could not be resumed ("nothing to resume": its last frame was read) and its
queued boxes were lost.

In-process on the analytic room export (test_run_command, 10 frames), asynchronous completion with
a deterministic fake network in a worker thread: it holds its first box until the frames are over,
so that due boxes queue up behind it and every run completes the same boxes in the same order;
the stop is a real SIGINT, sent by the fake network while it completes the drain's third box."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scfusion_ti.config import load_config
from scfusion_ti.errors import UserError
from scfusion_ti.run import session
from scfusion_ti.run.folder import MARKER_FORMAT, RunFolderLock, prepare_run_folder
from scfusion_ti.run.resume import read_resume_point
from scfusion_ti.run.session import RunSession
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.submap import DueBox, DueQueue
from test_run_command import write_room_sequence
from test_run_resume import BoxDependentCompleter, assert_same_maps

ASYNC = ["map.extent=[12.8, 6.4, 12.8]", "pipeline.worker=thread"]
SIGNAL_ON_BOX = 3  # the drain's boxes are 1 (held during the frames), 2, 3, ...


@pytest.fixture(scope="module")
def room_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_room_sequence(tmp_path_factory.mktemp("room") / "scan")


class HeldFirstBox(BoxDependentCompleter):
    """BoxDependentCompleter that holds its first box until `frames_over` is set, and sends SIGINT to
    this process while it completes box `signal_on` (None: never); the worker's warm-up (a box all
    unknown, before the frames) is not a box."""

    def __init__(self, signal_on: int | None = None) -> None:
        self.frames_over = threading.Event()
        self.signal_on = signal_on
        self.calls = 0

    def complete(self, submap: np.ndarray):
        if not (submap[0] > 0.5).any() and (submap[1] == 1.0).all():  # the worker's warm-up: all unknown
            return super().complete(submap)
        self.calls += 1
        if self.calls == 1:
            assert self.frames_over.wait(120), "the frames never ended"
        if self.calls == self.signal_on:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, while the owner waits for this box
            time.sleep(0.05)
        return super().complete(submap)


def run_in_process(source: Path, out: Path, completer: BoxDependentCompleter, monkeypatch: pytest.MonkeyPatch,
                   resume: Path | None = None):
    point = read_resume_point(resume) if resume is not None else None
    config = load_config(point.config if point else None, [] if point else ASYNC)
    options = ReaderOptions(start_after=point.last_frame if point else None)
    real_run_frames = session.run_frames

    def frames_then_release(*args, **kwargs):
        loop = real_run_frames(*args, **kwargs)
        if isinstance(completer, HeldFirstBox):
            completer.frames_over.set()
        return loop

    folder, _ = prepare_run_folder(out, overwrite=False)
    with monkeypatch.context() as patched, RunFolderLock(folder):
        patched.setattr(session, "run_frames", frames_then_release)
        return RunSession(ScanNetReader(source, options), config, folder, str(source), progress=False,
                           completer=completer, resume=point).run()


def test_a_run_stopped_in_its_final_drain_resumes_its_queued_boxes_to_the_uninterrupted_map(
    taichi_cpu, room_sequence: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = run_in_process(room_sequence, tmp_path / "whole", HeldFirstBox(), monkeypatch)
    completed = whole.timings["completion"]["submaps"]
    assert completed > SIGNAL_ON_BOX + 1, "the drain needs boxes left after the stop"

    stopped = run_in_process(room_sequence, tmp_path / "stopped", HeldFirstBox(signal_on=SIGNAL_ON_BOX), monkeypatch)
    assert stopped.facts.interrupted and stopped.facts.stopped_by == "SIGINT"
    assert stopped.timings["completion"]["submaps"] == SIGNAL_ON_BOX  # the box in flight was finished
    assert stopped.timings["frames"] == whole.timings["frames"]  # every frame was read
    marker = json.loads((tmp_path / "stopped" / "run.json").read_text())
    queued = marker["resume"]["queued"]
    assert marker["status"] == "interrupted" and len(queued) >= 1
    assert {"anchor", "priority", "queued_frame", "measured_frame"} == set(queued[0])
    summary = (tmp_path / "stopped" / "summary.md").read_text()
    assert f"{len(queued)} due sub-maps were still queued" in summary

    # The resumed run has no frame to read: it completes the queued boxes and ends complete.
    rest = run_in_process(room_sequence, tmp_path / "rest", BoxDependentCompleter(), monkeypatch,
                          resume=tmp_path / "stopped")
    assert not rest.facts.interrupted and not rest.facts.failure
    assert rest.timings["frames"]["received"] == 0
    assert stopped.timings["completion"]["submaps"] + rest.timings["completion"]["submaps"] == completed
    rest_marker = json.loads((tmp_path / "rest" / "run.json").read_text())
    assert rest_marker["status"] == "complete" and rest_marker["resume"]["queued"] == []
    assert_same_maps(tmp_path / "whole", tmp_path / "rest")


def test_the_queue_put_back_in_reverse_pops_in_the_same_order() -> None:
    queue = DueQueue(8)
    for number, (anchor, stale) in enumerate([((0, 0, 0), 1.0), ((8, 0, 0), 1.0), ((0, 8, 0), 0.5),
                                              ((8, 8, 0), 1.0), ((0, 0, 8), 0.7)]):
        queue.offer(anchor, stale, frame=10 + number // 2)  # ties on priority and on the frame measured
    saved = queue.waiting()
    again = DueQueue(8)
    for box in reversed(saved):
        assert again.put_back(box)
    assert again.waiting() == saved
    assert [queue.pop() for _ in saved] == [again.pop() for _ in saved] == saved
    assert again.put_back(DueBox((0, 0, 0), 0.1, 1, 1)) and len(again) == 1  # as it was, frames kept
    assert again.waiting() == [DueBox((0, 0, 0), 0.1, 1, 1)]


@pytest.mark.parametrize("damage", [{"anchor": [1, 2]}, {"priority": "high"}, {"queued_frame": 1.5}, "box"])
def test_a_damaged_queue_in_run_json_is_a_one_line_error(tmp_path: Path, damage) -> None:
    box = {"anchor": [0, 8, 16], "priority": 1.0, "queued_frame": 2, "measured_frame": 2}
    marker = {"format": MARKER_FORMAT, "status": "interrupted",
              "resume": {"last_frame": 2, "floor": None,
                         "queued": [damage if isinstance(damage, str) else {**box, **damage}]}}
    (tmp_path / "run.json").write_text(json.dumps(marker))
    with pytest.raises(UserError, match="resume point is damaged") as caught:
        read_resume_point(tmp_path)
    assert "\n" not in str(caught.value)
