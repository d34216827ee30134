"""The benchmark gate's comparison (scfusion_ti/bench/baseline.py) on hand-made records: real score
layouts (scene_scores of random confusions) and timings, no runs. The end-to-end gate on the shipped
system is tests/test_benchmark_gate.py."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.bench import baseline as gate
from scfusion_ti.errors import UserError
from scfusion_ti.bench.scene_plan import METHODS_BY_KEY, PROTOCOLS_BY_KEY, with_frames
from scfusion_ti.evaluation.scene import SceneConfusions, scene_scores

QUICK = with_frames(PROTOCOLS_BY_KEY["stream"], 20)
METHODS = {key: METHODS_BY_KEY[key].label for key in ("mapping", "ours_no_crf")}
ROOMS = (0, 1)


def _scores(rng: np.random.Generator) -> dict:
    # Confusions with a heavy diagonal, so every IoU is well inside (0, 1) and can move either way.
    def confusion(size: int) -> np.ndarray:
        return rng.integers(1, 30, (size, size)) + np.diag(rng.integers(100, 300, size))

    return scene_scores(SceneConfusions(confusion(12), confusion(12), confusion(2), confusion(2)))


def _timings(scale: float = 1.0) -> dict:
    stage = {"mean_ms": 5.0 * scale, "std_ms": 1.0, "p95_ms": 7.0 * scale, "count": 20}
    return {
        "stages": {"mapping": dict(stage), "submap_fusion": dict(stage),
                   "completion": {"mean_ms": 1500.0 * scale, "std_ms": 100.0, "p95_ms": 1800.0 * scale, "count": 5},
                   "crf": {"mean_ms": 0.0, "std_ms": 0.0, "p95_ms": 0.0, "count": 0}},
        "per_frame": {"mean_ms": 40.0 * scale, "std_ms": 9.0, "p95_ms": 60.0 * scale},
        "frames": {"received": 20, "integrated": 20, "dropped": 0},
        "colour": {"mode": "class", "frames_coloured": 0},
    }


def _record(rng: np.random.Generator, settings: tuple[str, ...] = (), protocol=QUICK, methods=METHODS,
            rooms=ROOMS) -> dict:
    runs = {method: {str(room): gate.run_metrics(_scores(rng), _timings(), 30.0) for room in rooms}
            for method in methods}
    identity = gate.identity("0.1.0", "scfusion benchmark ...", settings, {"pipeline": {"completion": True}},
                             {"name": "completion.pt (shipped)", "sha256": "ab" * 32}, "test machine", "today")
    return gate.new_record(identity, {protocol.key: gate.protocol_entry(protocol, rooms, methods, runs)})


def _runs(record: dict, method: str = "ours_no_crf") -> dict:
    return record["protocols"][QUICK.key]["runs"][method]


def _shift(record: dict, metric: str, by: float, rooms=ROOMS, kind: str = "quality", times: float = 1.0) -> dict:
    """A copy of `record` with one metric of ours_no_crf moved by `by` (or scaled by `times`) in `rooms`."""
    changed = copy.deepcopy(record)
    for room in rooms:
        values = _runs(changed)[str(room)][kind]
        values[metric] = values[metric] * times + by
    return changed


def _delta(comparison: gate.Comparison, metric: str) -> gate.MetricDelta:
    (found,) = [d for d in comparison.deltas if d.metric == metric and d.method == "ours_no_crf"]
    return found


def _failed(comparison: gate.Comparison) -> set[str]:
    return {delta.metric for delta in comparison.failures}


@pytest.fixture
def baseline(rng: np.random.Generator) -> dict:
    return _record(rng)


def test_the_same_record_passes_with_every_delta_zero(baseline: dict) -> None:
    comparison = gate.compare(baseline, copy.deepcopy(baseline))
    assert comparison.passed and comparison.notes == []
    quality = [d for d in comparison.deltas if d.kind == "quality"]
    assert quality and all(d.delta == 0 for d in quality if d.delta is not None)
    gated = {d.metric for d in quality if d.gated}
    # Every per-class IoU and mean on -s and -f, and the geometric IoUs; precision and recall are reported only.
    assert {"filled.IoU.Wall", "surface.IoU.Mean", "geometric.all.IoU", "geometric.unobserved.IoU"} <= gated
    assert not {m for m in gated if "Precision" in m or "Recall" in m or m.startswith("mean_iou")}
    assert {d.metric for d in comparison.deltas if d.kind == "latency" and d.gated} == set(gate.GATED_LATENCY)


def test_a_drop_beyond_the_tolerance_fails_and_is_named(baseline: dict) -> None:
    dropped = _shift(baseline, "filled.IoU.Wall", -0.03)
    comparison = gate.compare(baseline, dropped, tolerance=0.01)
    assert _failed(comparison) == {"filled.IoU.Wall"}
    line = gate.failure_line(comparison, "base.json")
    assert "\n" not in line and "base.json" in line and "ours_no_crf filled.IoU.Wall" in line and "(-0.030)" in line
    assert gate.compare(baseline, dropped, tolerance=0.05).passed


def test_a_drop_of_exactly_the_tolerance_passes_and_a_hair_more_fails(baseline: dict) -> None:
    assert gate.compare(baseline, _shift(baseline, "surface.IoU.Mean", -0.01), tolerance=0.01).passed
    assert _failed(gate.compare(baseline, _shift(baseline, "surface.IoU.Mean", -0.0101), 0.01)) == {"surface.IoU.Mean"}


def test_the_gate_judges_the_mean_over_rooms_and_keeps_each_room(baseline: dict) -> None:
    dropped = _shift(baseline, "geometric.all.IoU", -0.03, rooms=(1,))  # mean over two rooms: -0.015
    delta = _delta(gate.compare(baseline, dropped), "geometric.all.IoU")
    assert delta.delta == pytest.approx(-0.015) and delta.failed
    assert set(delta.per_room) == {"0", "1"}
    assert delta.per_room["1"]["new"] == pytest.approx(delta.per_room["1"]["old"] - 0.03)
    assert delta.per_room["0"]["new"] == delta.per_room["0"]["old"]
    assert gate.compare(baseline, dropped, tolerance=0.02).passed


def test_improvements_never_fail(baseline: dict) -> None:
    better = copy.deepcopy(baseline)
    for run in _runs(better).values():
        run["quality"] = {k: (None if v is None else v + 0.2) for k, v in run["quality"].items()}
        run["latency"] = {k: (None if v is None else v / 3) for k, v in run["latency"].items()}
    comparison = gate.compare(baseline, better)
    assert comparison.passed
    assert "improved by more" in gate.pass_line(comparison, "base.json")
    ours = [d for d in comparison.deltas if d.method == "ours_no_crf" and d.kind == "quality" and d.delta is not None]
    assert ours and all(d.delta > 0.19 for d in ours)


def test_precision_and_recall_drops_are_reported_not_gated(baseline: dict) -> None:
    worse = _shift(baseline, "filled.Precision.Wall", -0.5)
    comparison = gate.compare(baseline, worse)
    delta = _delta(comparison, "filled.Precision.Wall")
    assert comparison.passed and not delta.gated and delta.delta == pytest.approx(-0.5)


def test_a_score_that_is_no_longer_measured_fails(baseline: dict) -> None:
    gone = _shift(baseline, "geometric.unobserved.IoU", 0.0)
    for run in _runs(gone).values():
        run["quality"]["geometric.unobserved.IoU"] = None
    comparison = gate.compare(baseline, gone)
    assert _failed(comparison) == {"geometric.unobserved.IoU"}
    assert "no longer measured" in gate.failure_line(comparison, "b")


def test_latency_is_compared_as_a_ratio(baseline: dict) -> None:
    slower = _shift(baseline, "per_frame.p95_ms", 0.0, kind="latency", times=1.6)
    comparison = gate.compare(baseline, slower, latency_tolerance=1.5)
    assert _failed(comparison) == {"per_frame.p95_ms"}
    (delta,) = [d for d in comparison.failures]
    assert delta.ratio == pytest.approx(1.6) and "(1.60x)" in gate.failure_line(comparison, "b")
    assert gate.compare(baseline, slower, latency_tolerance=2.0).passed
    assert gate.compare(baseline, slower, latency_tolerance=0).passed  # 0: reported, not gated
    assert gate.compare(baseline, _shift(baseline, "per_frame.p95_ms", 0.0, kind="latency", times=1.4)).passed
    # A stage that is not gated may slow down; the network's mean is gated.
    assert gate.compare(baseline, _shift(baseline, "stages.submap_fusion.mean_ms", 0.0, kind="latency", times=3)).passed
    network = _shift(baseline, "stages.completion.mean_ms", 0.0, kind="latency", times=2)
    assert _failed(gate.compare(baseline, network)) == {"stages.completion.mean_ms"}


def test_a_stage_that_did_not_run_in_the_baseline_has_no_ratio(baseline: dict) -> None:
    now = _shift(baseline, "stages.crf.mean_ms", 500.0, kind="latency")
    delta = _delta(gate.compare(baseline, now), "stages.crf.mean_ms")
    assert delta.old == 0 and delta.ratio is None and not delta.failed


def test_a_different_protocol_definition_is_refused(rng: np.random.Generator, baseline: dict) -> None:
    other = _record(rng)
    other["protocols"][QUICK.key]["definition"]["every"] = 2
    with pytest.raises(UserError, match=r"protocol stream-20f differs from the baseline's: every 2 \(baseline 1\)"):
        gate.compare(baseline, other)
    with pytest.raises(UserError, match="baseline protocol stream-20f .* was not run .this run: stream-40f"):
        gate.compare(baseline, _record(rng, protocol=with_frames(PROTOCOLS_BY_KEY["stream"], 40)))


def test_a_method_or_room_of_the_baseline_that_was_not_run_is_refused(rng: np.random.Generator, baseline: dict) -> None:
    with pytest.raises(UserError, match="the baseline's method mapping not run here"):
        gate.compare(baseline, _record(rng, methods={"ours_no_crf": METHODS["ours_no_crf"]}))
    with pytest.raises(UserError, match="the baseline's room 1 not run here"):
        gate.compare(baseline, _record(rng, rooms=(0,)))


def test_extra_methods_rooms_and_protocols_are_noted_not_gated(rng: np.random.Generator, baseline: dict) -> None:
    wider = _record(rng, methods={**METHODS, "ours": METHODS_BY_KEY["ours"].label}, rooms=(0, 1, 2))
    wider["protocols"][QUICK.key]["runs"] = copy.deepcopy(baseline["protocols"][QUICK.key]["runs"])
    for method in ("mapping", "ours_no_crf"):  # room 2 and the extra method score badly: not gated
        wider["protocols"][QUICK.key]["runs"][method]["2"] = gate.run_metrics(_scores(rng), _timings(9.0))
    comparison = gate.compare(baseline, wider)
    assert comparison.passed
    assert any("method ours" in note and "room 2" in note for note in comparison.notes)
    assert {d.method for d in comparison.deltas} == set(METHODS)


def test_what_differs_in_identity_is_said(rng: np.random.Generator, baseline: dict) -> None:
    other = copy.deepcopy(baseline)
    other["identity"].update(settings=["pipeline.completion=false"], config={"pipeline": {"completion": False}},
                             weights={"name": "mine.pt", "sha256": "cd" * 32}, machine="elsewhere")
    notes = " | ".join(gate.compare(baseline, other).notes)
    assert "--set pipeline.completion=false (baseline none)" in notes
    assert "pipeline.completion False (baseline True)" in notes
    assert "weights differ: mine.pt" in notes and "another machine" in notes


def test_tolerances_are_checked() -> None:
    with pytest.raises(UserError, match="--tolerance must be >= 0"):
        gate.check_tolerances(-0.1, 1.5)
    with pytest.raises(UserError, match="--latency-tolerance must be 0"):
        gate.check_tolerances(0.01, 0.5)
    gate.check_tolerances(0.0, 0.0)


def test_a_baseline_survives_saving_and_loading(tmp_path: Path, baseline: dict) -> None:
    path = tmp_path / "base.json"
    gate.save_baseline(path, baseline)
    assert gate.load_baseline(path) == json.loads(json.dumps(baseline))
    assert gate.compare(gate.load_baseline(path), baseline).passed


@pytest.mark.parametrize("content, problem", [
    (None, "baseline file not found"),
    ("{not json", "invalid JSON"),
    ('{"format": "something else"}', "format"),
    ('[1, 2]', "format"),
])
def test_a_missing_or_foreign_baseline_is_a_one_line_error_naming_it(tmp_path: Path, content, problem) -> None:
    path = tmp_path / "base.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(UserError, match=problem) as error:
        gate.load_baseline(path)
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_a_corrupt_baseline_is_refused_before_any_comparison(tmp_path: Path, baseline: dict) -> None:
    path = tmp_path / "base.json"
    for corrupt in ("rooms", "quality", "version"):
        broken = copy.deepcopy(baseline)
        if corrupt == "rooms":
            broken["protocols"][QUICK.key]["rooms"] = "0..1"
        elif corrupt == "quality":
            _runs(broken)["0"]["quality"]["filled.IoU.Wall"] = "high"
        else:
            broken["format_version"] = 99
        gate.save_baseline(path, broken)
        with pytest.raises(UserError, match=f"{path}: not a usable benchmark baseline"):
            gate.load_baseline(path)


def test_flatten_keeps_numbers_and_absent_classes_only() -> None:
    flat = gate.flatten({"a": {"b": 1, "c": None, "d": "text", "e": True, "f": float("nan")}, "g": np.float32(2.5)})
    assert flat == {"a.b": 1.0, "a.c": None, "a.f": None, "g": 2.5}


def test_a_frames_protocol_is_its_own_protocol() -> None:
    stream = PROTOCOLS_BY_KEY["stream"]
    assert with_frames(stream, None) is stream
    assert (QUICK.key, QUICK.trajectory_frames, QUICK.every, QUICK.sync) == ("stream-20f", 20, 1, True)
    with pytest.raises(UserError, match="--frames must be at least 1"):
        with_frames(stream, 0)
