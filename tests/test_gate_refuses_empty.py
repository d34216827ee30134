"""Issue 32, item 4: no false green. `scfusion accuracy --baseline B` refuses, in one line with exit
status 2 and before any run, a baseline that would compare nothing: no runs, no quality metric, a
front-end latency of 0 (which used to drop that metric silently), a network latency of 0 although
sub-maps were completed. A stage that did not run (0 ms, count 0) stays a valid baseline."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runners import benchmark_gate
from scfusion_ti.bench import baseline as gate
from scfusion_ti.errors import UserError
from scfusion_ti.bench.scene_plan import METHODS_BY_KEY, PROTOCOLS_BY_KEY, with_frames
from scfusion_ti.evaluation.scene import SceneConfusions, scene_scores

REPO_ROOT = Path(__file__).resolve().parents[1]
QUICK = with_frames(PROTOCOLS_BY_KEY["stream"], 20)
METHOD_KEYS = ("mapping", "ours_no_crf")
ROOMS = [0]


def _record(rng: np.random.Generator) -> dict:
    def confusion(size: int) -> np.ndarray:
        return rng.integers(1, 30, (size, size)) + np.diag(rng.integers(100, 300, size))

    def timings(completed: int) -> dict:
        network = {"mean_ms": 1500.0 if completed else 0.0, "std_ms": 1.0 if completed else 0.0,
                   "p95_ms": 1800.0 if completed else 0.0, "count": completed}
        return {"stages": {"mapping": {"mean_ms": 5.0, "std_ms": 1.0, "p95_ms": 7.0, "count": 20},
                           "completion": network},
                "per_frame": {"mean_ms": 40.0, "std_ms": 9.0, "p95_ms": 60.0}}

    scores = scene_scores(SceneConfusions(confusion(12), confusion(12), confusion(2), confusion(2)))
    # mapping only: its completion stage did not run (0 ms, count 0), which is no zero latency to refuse
    runs = {key: {str(room): gate.run_metrics(scores, timings(0 if key == "mapping" else 5), 30.0) for room in ROOMS}
            for key in METHOD_KEYS}
    identity = gate.identity("0.1.0", "scfusion benchmark ...", (), {}, {"name": "w", "sha256": "ab" * 32}, "m", "t")
    methods = {key: METHODS_BY_KEY[key].label for key in METHOD_KEYS}
    return gate.new_record(identity, {QUICK.key: gate.protocol_entry(QUICK, ROOMS, methods, runs)})


def _open(path: Path, latency_tolerance: float = 1.5):
    methods = [METHODS_BY_KEY[key] for key in METHOD_KEYS]
    return benchmark_gate.open_gate(path, None, 0.01, latency_tolerance, [(QUICK, ROOMS)], methods, None, (), "cmd")


def _runs(record: dict, method: str = "ours_no_crf") -> dict:
    return record["protocols"][QUICK.key]["runs"][method]


def _emptied(record: dict, how: str) -> dict:
    broken = copy.deepcopy(record)
    entry = broken["protocols"][QUICK.key]
    if how == "no runs":
        entry["runs"] = {}
    elif how == "one method without runs":
        entry["runs"]["ours_no_crf"] = {}
    elif how == "no metrics":
        for run in _runs(broken).values():
            run["quality"], run["latency"] = {}, {}
    elif how == "no IoU":
        for run in _runs(broken).values():
            run["quality"] = {k: v for k, v in run["quality"].items() if not gate.GATED_QUALITY.match(k)}
    elif how == "every IoU null":
        for run in _runs(broken).values():
            run["quality"] = {k: (None if gate.GATED_QUALITY.match(k) else v) for k, v in run["quality"].items()}
    elif how == "zero front-end latency":
        _runs(broken)["0"]["latency"]["per_frame.mean_ms"] = 0.0
    elif how == "no front-end latency":
        del _runs(broken)["0"]["latency"]["per_frame.p95_ms"]
    elif how == "zero network latency":
        _runs(broken)["0"]["latency"]["stages.completion.mean_ms"] = 0.0
    elif how == "no rooms":
        entry["rooms"] = []
    return broken


CASES = ["no runs", "one method without runs", "no metrics", "no IoU", "every IoU null", "zero front-end latency",
         "no front-end latency", "zero network latency", "no rooms"]


@pytest.fixture
def record(rng: np.random.Generator) -> dict:
    return _record(rng)


def test_a_baseline_that_compares_something_opens(tmp_path: Path, record: dict) -> None:
    path = tmp_path / "b.json"
    gate.save_baseline(path, record)
    opened = _open(path)
    assert opened is not None and opened.baseline == record


@pytest.mark.parametrize("how", CASES)
def test_a_baseline_that_compares_nothing_is_refused_in_one_line(tmp_path: Path, record: dict, how: str) -> None:
    path = tmp_path / "b.json"
    gate.save_baseline(path, _emptied(record, how))
    with pytest.raises(UserError) as caught:
        _open(path)
    text = str(caught.value)
    assert "\n" not in text and text.startswith(f"{path}: the baseline compares nothing (")


@pytest.mark.parametrize("how", ["zero front-end latency", "no front-end latency", "zero network latency"])
def test_with_latency_not_gated_a_zero_latency_is_no_reason_to_refuse(tmp_path: Path, record: dict, how: str) -> None:
    path = tmp_path / "b.json"
    gate.save_baseline(path, _emptied(record, how))
    assert _open(path, latency_tolerance=0) is not None


def test_the_command_refuses_it_with_exit_2_before_any_run(tmp_path: Path, record: dict) -> None:
    path = tmp_path / "b.json"
    gate.save_baseline(path, _emptied(record, "no runs"))
    out = tmp_path / "runs"
    done = subprocess.run(
        [sys.executable, "-m", "runners.cli", "accuracy", "--out", str(out), "--protocol", "stream", "--frames", "20",
         "--rooms", "1", "--method", "mapping", "--method", "ours_no_crf", "--baseline", str(path)],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "compares nothing" in lines[0], done.stderr
    assert not out.exists()


def test_a_comparison_that_gated_no_quality_metric_is_no_pass(tmp_path: Path, record: dict,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    # The last guard, behind open_gate's: whatever got through, "0 quality metrics" is never a pass.
    path = tmp_path / "b.json"
    gate.save_baseline(path, record)
    opened = _open(path)
    monkeypatch.setattr(gate, "load_runs", lambda jobs, out: {})
    monkeypatch.setattr(gate, "compare", lambda *args, **kwargs: gate.Comparison([], [], 0.01, 1.5))
    with pytest.raises(UserError, match="compared no quality metric"):
        benchmark_gate.close_gate(opened, [(QUICK, [])], tmp_path)
    assert json.loads((tmp_path / gate.COMPARISON_FILE).read_text())["metrics"] == []
