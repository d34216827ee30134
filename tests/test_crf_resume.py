"""A CRF job that a stop abandons is redone by the resumed run (issue 32, item 8): run.json's resume
point names the fused boxes whose CRF was not written back ("crf"), and a resumed synchronous run
redoes them first (the box's network input extracted again, completed without fusing, its CRF with
the network's softmax), then the boxes the stop left queued, then the frames after: the final map
is the uninterrupted run's, bit for bit.

In-process on the analytic room export (test_run_command), synchronous completion with the CRF on
and a deterministic fake network whose softmax depends on its input. The stop is a KeyboardInterrupt
raised by code while a CRF outcome is written back, the one way a CRF job is abandoned (the run's
own signal handlers wait for jobs out)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scfusion_ti.backend import scheduler
from scfusion_ti.config import load_config
from scfusion_ti.errors import UserError
from scfusion_ti.labels import NUM_CLASSES
from scfusion_ti.run.folder import MARKER_FORMAT, RunFolderLock, prepare_run_folder
from scfusion_ti.run.resume import read_resume_point
from scfusion_ti.run.session import RunSession
from scfusion_ti.sensor.base import ReaderOptions
from test_run_resume import BoxDependentCompleter, NoFloorReader, assert_same_maps
from test_run_resume import room_sequence  # noqa: F401 - the module-scoped fixture

SYNC_CRF = ["pipeline.sync_completion=true", "map.extent=[12.8, 6.4, 12.8]", "crf.enabled=true"]
ABANDON_ON_WRITE_BACK = 3  # the third CRF outcome of the run is lost to the stop


@dataclass
class SoftmaxPrediction:
    labels: np.ndarray
    confidence: np.ndarray
    softmax: np.ndarray


class SoftmaxCompleter(BoxDependentCompleter):
    """BoxDependentCompleter with a softmax that depends on the input, for the CRF's network term: a
    redo that completed another input would get another CRF result."""

    def complete(self, submap: np.ndarray, with_softmax: bool = False):  # type: ignore[override]
        made = super().complete(submap)
        if not with_softmax:
            return made
        occupied = int(np.count_nonzero(submap[0] > 0.5))
        softmax = np.full((NUM_CLASSES, *made.labels.shape), 0.2 / (NUM_CLASSES - 1), np.float32)
        favourite = 1 + (occupied + 5) % (NUM_CLASSES - 1)
        softmax[favourite] = 0.8
        return SoftmaxPrediction(made.labels, made.confidence, softmax)


def run_in_process(source: Path, out: Path, options: ReaderOptions, resume: Path | None = None):
    point = read_resume_point(resume) if resume is not None else None
    config = load_config(point.config if point else None, [] if point else SYNC_CRF)
    folder, _ = prepare_run_folder(out, overwrite=False)
    with RunFolderLock(folder):
        return RunSession(NoFloorReader(source, options), config, folder, str(source), progress=False,
                          completer=SoftmaxCompleter(), resume=point).run()


@pytest.mark.slow
def test_a_crf_abandoned_by_a_stop_is_redone_by_the_resumed_run_to_the_uninterrupted_map(
    taichi_cpu, room_sequence: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch  # noqa: F811
) -> None:
    whole = run_in_process(room_sequence, tmp_path / "whole", ReaderOptions())
    assert whole.timings["completion"]["submaps"] > ABANDON_ON_WRITE_BACK

    real_write_back = scheduler.write_back_crf
    calls = []

    def interrupted_write_back(*args, **kwargs):
        calls.append(1)
        if len(calls) == ABANDON_ON_WRITE_BACK:
            raise KeyboardInterrupt  # before anything is written: the CRF's result is lost
        return real_write_back(*args, **kwargs)

    with monkeypatch.context() as patched:
        patched.setattr(scheduler, "write_back_crf", interrupted_write_back)
        stopped = run_in_process(room_sequence, tmp_path / "stopped", ReaderOptions())
    assert stopped.facts.interrupted
    marker = json.loads((tmp_path / "stopped" / "run.json").read_text())
    assert marker["status"] == "interrupted"
    assert len(marker["resume"]["crf"]) == 1
    assert {"anchor", "queued_frame"} == set(marker["resume"]["crf"][0])

    point = read_resume_point(tmp_path / "stopped")
    rest = run_in_process(room_sequence, tmp_path / "rest", ReaderOptions(start_after=point.last_frame),
                          tmp_path / "stopped")
    assert not rest.facts.interrupted and not rest.facts.failure
    rest_marker = json.loads((tmp_path / "rest" / "run.json").read_text())
    assert rest_marker["resume"]["crf"] == [] and rest_marker["resume"]["queued"] == []
    # The redo completed its box again without fusing it: the two parts fused as many boxes as one run.
    assert stopped.timings["completion"]["submaps"] + rest.timings["completion"]["submaps"] == \
        whole.timings["completion"]["submaps"]
    assert_same_maps(tmp_path / "whole", tmp_path / "rest")


@pytest.mark.parametrize("damage", [{"anchor": [1, 2]}, {"anchor": [0.5, 8, 16]}, {"queued_frame": None}, "box"])
def test_a_damaged_crf_list_in_run_json_is_a_one_line_error(tmp_path: Path, damage) -> None:
    box = {"anchor": [0, 8, 16], "queued_frame": 2}
    marker = {"format": MARKER_FORMAT, "status": "interrupted",
              "resume": {"last_frame": 2, "floor": None, "queued": [],
                         "crf": [damage if isinstance(damage, str) else {**box, **damage}]}}
    (tmp_path / "run.json").write_text(json.dumps(marker))
    with pytest.raises(UserError, match="resume point is damaged [(]its unfinished CRFs[)]") as caught:
        read_resume_point(tmp_path)
    assert "\n" not in str(caught.value)
