"""A run's memory does not grow with its frames (issue 32, item 8): a 100,000-frame run grew from
289 to 336 MB, 0.56 KB per frame. What grew: every per-frame number a run kept, as Python floats
in lists (32 bytes each) and the camera pose of every frame (a 4x4 array, 240 bytes): the stage
timer's samples (input processing, mapping, and the owner's covering and pop-due stages), the
front-end time per frame, the latency trace (time, front-end ms, queue length per frame) and the
poses kept for views.png. tracemalloc over a mapping-only run of the analytic room: 281 bytes per
frame before (766 with completion), and after the bounds below nothing that grows per frame.

Each bound keeps the reported numbers' meaning: `timing.Samples` keeps count, mean and std exact
and p95 exact up to EXACT_SAMPLES samples (then within 0.5 %, a histogram); the trace keeps at most
MAX_TRACE_POINTS points (each then the slowest of `stride` frames); the poses every `stride`-th, so
views.png's middle camera is exact up to MAX_POSES frames, then the nearest kept. The tests count
what is stored, not the process's memory: deterministic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scfusion_ti import timing
from scfusion_ti.backend import stats
from scfusion_ti.backend.stats import CompletionEvent, LatencyTrace
from scfusion_ti.config import load_config
from scfusion_ti.pipeline import PoseSample, SCFusion
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.timing import EXACT_SAMPLES, P95_BINS, Samples, summarize_ms
from test_run_command import write_room_sequence


def test_samples_are_numpys_numbers_while_kept_and_bounded_after() -> None:
    rng = np.random.default_rng(7)
    values = rng.lognormal(1.0, 0.6, 3 * EXACT_SAMPLES)
    few = Samples(values[:EXACT_SAMPLES])
    assert few.summary() == summarize_ms(values[:EXACT_SAMPLES])  # exactly, while every sample is kept
    assert len(few) == EXACT_SAMPLES and max(few) == values[:EXACT_SAMPLES].max() and few.stored == EXACT_SAMPLES

    many = Samples(values)
    got, want = many.summary(), summarize_ms(values)
    assert got["count"] == want["count"] == len(values)
    assert got["mean_ms"] == pytest.approx(want["mean_ms"], rel=1e-12)
    assert got["std_ms"] == pytest.approx(want["std_ms"], rel=1e-9)
    assert got["p95_ms"] == pytest.approx(want["p95_ms"], rel=0.005)  # half a 1 % bin
    assert many.stored == EXACT_SAMPLES + P95_BINS and many.max_ms == values.max()
    for _ in range(10):  # more samples store nothing more
        for value in values:
            many.append(value)
    assert many.stored == EXACT_SAMPLES + P95_BINS and len(many) == 11 * len(values)
    assert many.summary()["p95_ms"] == pytest.approx(want["p95_ms"], rel=0.005)

    constant = Samples([4.0] * (EXACT_SAMPLES + 10) + [0.0, 1e9])  # outside the bins' range too
    assert constant.summary()["p95_ms"] == pytest.approx(4.0, rel=0.005)
    assert Samples().summary() == summarize_ms([])


def test_the_trace_is_thinned_keeping_the_slowest_frames_and_the_longest_queue(monkeypatch) -> None:
    monkeypatch.setattr(stats, "MAX_TRACE_POINTS", 100)
    monkeypatch.setattr(stats, "MAX_TRACE_EVENTS", 50)
    trace = LatencyTrace()
    frames = 1000
    for number in range(frames):
        trace.add_frame(number / 30, 5.0 + (40.0 if number == 617 else 0.0), 3 if number != 400 else 9)
        if number % 3 == 0:
            trace.add_event(CompletionEvent(number / 30, "fused", (0, 0, 0), 1))
    points = len(trace.frame_seconds)
    assert points <= 100 and len(trace.front_end_ms) == len(trace.queue_length) == points
    assert trace.stride == 16 and points == -(-frames // trace.stride)  # every point covers `stride` frames
    assert max(trace.front_end_ms) == 45.0 and trace.frame_seconds[trace.front_end_ms.index(45.0)] == 617 / 30
    assert max(trace.queue_length) == 9  # "due boxes waiting at most" stays exact
    assert len(trace.events) <= 50 and trace.event_counts["fused"] == len(range(0, frames, 3))


def test_the_poses_kept_are_bounded_and_the_middle_one_exact_until_then() -> None:
    poses = PoseSample()
    for number in range(PoseSample.MAX_POSES):
        poses.append(np.diag([number, 1.0, 1.0, 1.0]))
    assert poses.middle()[0, 0] == PoseSample.MAX_POSES // 2 and poses.stride == 1
    for number in range(PoseSample.MAX_POSES, 100_000):
        poses.append(np.diag([number, 1.0, 1.0, 1.0]))
    assert len(poses) == 100_000 and len(poses._kept) <= PoseSample.MAX_POSES
    assert abs(poses.middle()[0, 0] - 50_000) <= poses.stride / 2


def stored_per_frame_records(system: SCFusion) -> dict[str, int]:
    """How many numbers the system keeps of what it records per frame."""
    trace = system.backend_stats.trace
    stored = {f"timer {name}": kept.stored for name, kept in system.timer.samples.items()}
    return {**stored, "front-end ms": system.front_end_ms.stored, "trace points": len(trace.frame_seconds),
            "trace events": len(trace.events), "poses": len(system.poses._kept)}


def test_a_long_mapping_run_stores_a_bounded_number_of_numbers(
    taichi_cpu, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The bounds made small, so that a few hundred frames go past them all; before, each of these
    grew by one a frame (the poses by 16 numbers)."""
    monkeypatch.setattr(timing, "EXACT_SAMPLES", 64)
    monkeypatch.setattr(stats, "MAX_TRACE_POINTS", 50)
    monkeypatch.setattr(PoseSample, "MAX_POSES", 16)
    reader = ScanNetReader(write_room_sequence(tmp_path / "scan"))
    frames = list(reader)
    seen = []
    config = load_config(overrides=["pipeline.completion=false"])
    with SCFusion.around_first_camera(config, reader.world_to_map, frames[0].pose, reader.floor_height) as system:
        for number in range(400):
            system.integrate(frames[number % len(frames)])
            if number in (199, 399):
                seen.append(stored_per_frame_records(system))
        assert system.frames_integrated == 400 and len(system.front_end_ms) == 400 and len(system.poses) == 400
        assert system.timer.summary(["mapping"])["mapping"]["count"] == 400
    for stored in seen:
        assert set(stored) == {"timer input_processing", "timer mapping", "front-end ms", "trace points",
                               "trace events", "poses"}
        for name in ("timer input_processing", "timer mapping", "front-end ms"):
            assert stored[name] == 64 + P95_BINS, name  # the first 64 samples and the histogram
        assert stored["trace points"] <= 50 and stored["poses"] <= 16 and stored["trace events"] == 0
