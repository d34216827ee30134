"""Imperfect streams (scfusion_ti/sensor/perturb.py, the config's stream section): seeded and
reproducible pose drift and noise, jitter, bursts and upstream drops; the playback following the
schedule; and a run that records them (timings.json's upstream_dropped, stream.csv)."""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.config import StreamConfig, load_config
from scfusion_ti.errors import ConfigError
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.perturb import (
    CSV_COLUMNS,
    StreamPerturbation,
    rotation_angle_deg,
    rotation_from_vector,
    stream_playback,
)
from scfusion_ti.sensor.playback import SensorPlayback

from test_run_command import FRAMES, run_mapping_only, write_room_sequence

RATE = 30.0


def a_pose(number: int) -> np.ndarray:
    """A rigid camera-to-world pose that changes from frame to frame."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_vector(np.array([0.1, 0.02 * number, -0.3]))
    pose[:3, 3] = (0.5 + 0.01 * number, 1.0, -2.0)
    return pose


def stream(count: int, timestamps: bool = True) -> list[Frame]:
    depth = np.ones((2, 2), np.float32)
    return [Frame(number, number / RATE if timestamps else 0.0, depth, np.eye(3), a_pose(number))
            for number in range(count)]


def perturbed(settings: StreamConfig, frames: list[Frame], rate_hz: float = RATE
              ) -> tuple[StreamPerturbation, list[Frame], list[float]]:
    """What the playback would get: the frames let through and their emission offsets."""
    perturbation = StreamPerturbation(settings, rate_hz)
    out = list(perturbation.frames(frames))
    offsets = perturbation.emission_offsets()
    return perturbation, out, [next(offsets) for _ in out] if rate_hz > 0 else []


EVERYTHING = StreamConfig(seed=7, pose_drift_m=0.02, pose_drift_deg=0.5, pose_noise_m=0.003, pose_noise_deg=0.1,
                          jitter_ms=8.0, burst_every_s=0.5, burst_frames=4, drop_probability=0.15, drop_run_frames=2)


# --- reproducibility ----------------------------------------------------------------------------
def test_the_same_seed_gives_the_same_stream_and_another_seed_another() -> None:
    frames = stream(60)
    first, first_frames, first_offsets = perturbed(EVERYTHING, frames)
    again, again_frames, again_offsets = perturbed(EVERYTHING, frames)
    assert [f.index for f in first_frames] == [f.index for f in again_frames]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(first_frames, again_frames))
    assert first_offsets == again_offsets and first.rows == again.rows
    assert first.upstream_dropped == again.upstream_dropped > 0

    other, other_frames, other_offsets = perturbed(EVERYTHING.model_copy(update={"seed": 8}), frames)
    assert [f.index for f in other_frames] != [f.index for f in first_frames]
    assert other_offsets != first_offsets
    assert not np.allclose(other_frames[5].pose, first_frames[5].pose)


def test_each_perturbation_draws_its_own_numbers() -> None:
    # Turning drops on does not change the poses of the frames kept, nor the jitter their slots get.
    frames = stream(40)
    poses_only = StreamConfig(seed=3, pose_drift_m=0.05, jitter_ms=5.0)
    _, kept_all, offsets_all = perturbed(poses_only, frames)
    with_drops, kept, offsets = perturbed(poses_only.model_copy(update={"drop_probability": 0.3}), frames)
    assert 0 < with_drops.upstream_dropped < 40
    by_index = {frame.index: (frame, offset) for frame, offset in zip(kept_all, offsets_all)}
    for frame, offset in zip(kept, offsets):
        assert np.array_equal(frame.pose, by_index[frame.index][0].pose) and offset == by_index[frame.index][1]


def test_zero_settings_give_the_input_frames_and_the_plain_schedule() -> None:
    frames = stream(50)
    perturbation, out, offsets = perturbed(StreamConfig(seed=5), frames)
    assert all(a is b for a, b in zip(out, frames)) and len(out) == len(frames)
    assert offsets == [number / RATE for number in range(50)]  # exactly SensorPlayback's n / rate
    assert perturbation.upstream_dropped == 0
    assert all(row.translation_error_m == 0 and row.rotation_error_deg == 0 for row in perturbation.rows)
    playback, none = stream_playback(frames, RATE, 4, StreamConfig())
    assert none is None and isinstance(playback, SensorPlayback) and playback._schedule is None


# --- poses --------------------------------------------------------------------------------------
def test_the_drift_spreads_as_sigma_sqrt_t() -> None:
    sigma_m, sigma_deg, seeds = 0.02, 0.4, 300
    checked = {15: 0.5, 30: 1.0}  # frame -> seconds after the first (timestamps at 30 Hz)
    frames = stream(31)
    shifts: dict[int, list[np.ndarray]] = {frame: [] for frame in checked}
    angles: dict[int, list[float]] = {frame: [] for frame in checked}
    for seed in range(seeds):
        settings = StreamConfig(seed=seed, pose_drift_m=sigma_m, pose_drift_deg=sigma_deg)
        out = list(StreamPerturbation(settings, 0.0).frames(frames))
        for number in checked:
            shifts[number].append(out[number].pose[:3, 3] - frames[number].pose[:3, 3])
            turn = out[number].pose[:3, :3] @ frames[number].pose[:3, :3].T
            angles[number].append(rotation_angle_deg(turn))
    for number, seconds in checked.items():
        per_axis = np.array(shifts[number])  # (seeds, 3): each axis an independent walk
        expected = sigma_m * math.sqrt(seconds)
        assert np.all(np.abs(per_axis.std(axis=0) / expected - 1) < 0.2), (number, per_axis.std(axis=0), expected)
        # Small rotations add up as vectors: the angle's RMS is sqrt(3) sigma sqrt(t) (three axes).
        rms = math.sqrt(np.mean(np.square(angles[number])))
        assert abs(rms / (math.sqrt(3) * sigma_deg * math.sqrt(seconds)) - 1) < 0.2, (number, rms)


def test_without_timestamps_the_drift_runs_on_position_over_rate() -> None:
    sigma_m, rate, seeds = 0.1, 10.0, 300
    frames = stream(21, timestamps=False)  # 20 steps at 10 Hz: 2 s
    ends = np.array([list(StreamPerturbation(StreamConfig(seed=seed, pose_drift_m=sigma_m), rate).frames(frames))[-1]
                     .pose[:3, 3] - frames[-1].pose[:3, 3] for seed in range(seeds)])
    assert np.all(np.abs(ends.std(axis=0) / (sigma_m * math.sqrt(2.0)) - 1) < 0.2)


def test_perturbed_poses_stay_rigid_and_the_first_is_exact_without_white_noise() -> None:
    big = StreamConfig(seed=1, pose_drift_m=0.5, pose_drift_deg=20.0, pose_noise_m=0.1, pose_noise_deg=5.0)
    perturbation, out, _ = perturbed(big, stream(200), rate_hz=0.0)
    for frame in out:
        rotation = frame.pose[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
        assert abs(np.linalg.det(rotation) - 1) < 1e-9
        np.testing.assert_array_equal(frame.pose[3], [0, 0, 0, 1])
    assert max(row.rotation_error_deg for row in perturbation.rows) > 5.0  # it did turn them
    walk_only, walked, _ = perturbed(StreamConfig(seed=1, pose_drift_m=0.5), stream(3), rate_hz=0.0)
    np.testing.assert_array_equal(walked[0].pose, stream(1)[0].pose)  # the walk starts at zero
    row = walk_only.rows[2]
    assert row.translation_error_m == pytest.approx(np.linalg.norm(walked[2].pose[:3, 3] - stream(3)[2].pose[:3, 3]))
    assert row.rotation_error_deg == 0.0 and row.emission_s is None  # rate 0: no schedule


def test_rotation_helpers_agree() -> None:
    vector = np.array([0.3, -0.2, 0.5])
    assert rotation_angle_deg(rotation_from_vector(vector)) == pytest.approx(math.degrees(np.linalg.norm(vector)))
    assert rotation_angle_deg(rotation_from_vector(np.array([1e-9, 0, 0]))) == pytest.approx(math.degrees(1e-9))


# --- timing -------------------------------------------------------------------------------------
def test_jitter_keeps_the_order() -> None:
    _, out, offsets = perturbed(StreamConfig(seed=2, jitter_ms=40.0), stream(300))  # jitter above the 33 ms slot
    assert len(out) == 300 and offsets == sorted(offsets) and offsets[0] >= 0
    plain = [number / RATE for number in range(300)]
    assert offsets != plain and np.mean(np.abs(np.subtract(offsets, plain))) < 0.06


def test_a_burst_delivers_its_frames_at_one_time() -> None:
    settings = StreamConfig(burst_every_s=1.0, burst_frames=5)
    _, out, offsets = perturbed(settings, stream(100))
    assert len(out) == 100 and offsets == sorted(offsets)
    for start in (30, 60, 90):  # every second, five frames held until the last of them is due
        assert offsets[start:start + 5] == [(start + 4) / RATE] * 5
        assert offsets[start - 1] == (start - 1) / RATE and offsets[start + 5] == (start + 5) / RATE
    held = {number for start in (30, 60, 90) for number in range(start, start + 5)}
    assert all(offsets[number] == number / RATE for number in range(100) if number not in held)


def test_upstream_drops_follow_the_binomial_and_leave_gaps_in_the_schedule() -> None:
    count, probability = 4000, 0.2
    perturbation, out, offsets = perturbed(StreamConfig(seed=11, drop_probability=probability), stream(count))
    lost = perturbation.upstream_dropped
    bound = 5 * math.sqrt(count * probability * (1 - probability))  # five binomial standard deviations
    assert abs(lost - count * probability) < bound and len(out) == count - lost
    assert sum(not row.emitted for row in perturbation.rows) == lost
    assert offsets == [frame.index / RATE for frame in out]  # the frames kept keep their slots

    runs, _, _ = perturbed(StreamConfig(seed=11, drop_probability=0.05, drop_run_frames=3), stream(2000))
    flags = [not row.emitted for row in runs.rows]
    lengths, length = [], 0
    for lost_here in [*flags, False]:
        if lost_here:
            length += 1
        elif length:
            lengths.append(length)
            length = 0
    assert lengths and min(lengths[:-1] if flags[-1] else lengths) >= 3  # runs of at least three
    assert runs.is_dropped(10**6) == runs.is_dropped(10**6)  # a pure function of the position


def test_rate_zero_ignores_timing_but_keeps_drift_and_drops(caplog: pytest.LogCaptureFixture) -> None:
    settings = StreamConfig(seed=4, jitter_ms=10.0, burst_every_s=0.2, burst_frames=3, drop_probability=0.3,
                            pose_drift_m=0.05)
    with caplog.at_level(logging.WARNING, logger="scfusion"):
        playback, perturbation = stream_playback(stream(30), 0.0, 4, settings)
    assert perturbation is not None and playback._schedule is None
    assert any("ignored at --rate 0" in record.getMessage() for record in caplog.records)
    with playback:
        got = list(playback)
    assert len(got) == 30 - perturbation.upstream_dropped and 0 < perturbation.upstream_dropped < 30
    assert max(row.translation_error_m or 0.0 for row in perturbation.rows) > 0
    assert all(row.emission_s is None for row in perturbation.rows)


class FakeClock:
    """Virtual time: sleeping advances it at once."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


class RecordingPlayback(SensorPlayback):
    """Notes the clock's time at which each frame is emitted."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.emitted_at: list[float] = []

    def _emit_live(self, frame: Frame) -> None:
        self.emitted_at.append(self._clock())
        super()._emit_live(frame)


def test_the_playback_emits_at_the_scheduled_times_on_a_fake_clock() -> None:
    frames = stream(60)
    perturbation, kept, offsets = perturbed(EVERYTHING, frames)
    clock = FakeClock()
    live = StreamPerturbation(EVERYTHING, RATE)
    playback = RecordingPlayback(live.frames(frames), RATE, queue_size=64, clock=clock,
                                 schedule=live.emission_offsets(), sleep=clock.sleep)
    with playback:
        got = [frame.index for frame in playback]
    assert got == [frame.index for frame in kept] and playback.dropped == 0
    np.testing.assert_allclose(playback.emitted_at, offsets, rtol=0, atol=1e-9)
    assert len(set(offsets)) < len(offsets)  # bursts emitted several frames at one time

    plain_clock = FakeClock()
    plain = RecordingPlayback(stream(10), RATE, queue_size=64, clock=plain_clock, sleep=plain_clock.sleep)
    with plain:
        assert len(list(plain)) == 10
    np.testing.assert_allclose(plain.emitted_at, [number / RATE for number in range(10)], rtol=0, atol=1e-9)


def test_a_schedule_shorter_than_the_frames_is_an_error() -> None:
    clock = FakeClock()
    playback = SensorPlayback(stream(3), RATE, queue_size=8, clock=clock, schedule=[0.0], sleep=clock.sleep)
    with pytest.raises(RuntimeError, match="schedule ended"):
        with playback:
            list(playback)


# --- config -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("assignment", "says"),
    [
        ("stream.drop_probability=1", "stream.drop_probability"),
        ("stream.drop_probability=-0.1", "stream.drop_probability"),
        ("stream.pose_drift_m=-0.01", "stream.pose_drift_m"),
        ("stream.jitter_ms=.nan", "stream.jitter_ms"),
        ("stream.seed=-1", "stream.seed"),
        ("stream.drop_run_frames=0", "stream.drop_run_frames"),
        ("stream.burst_frames=4", "go together"),
        ("stream.noise=1", "unknown key 'stream.noise'"),
    ],
)
def test_bad_stream_values_are_one_line_errors(assignment: str, says: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_config(overrides=[assignment])
    assert says in str(error.value) and "\n" not in str(error.value)


def test_the_stream_section_is_off_by_default_and_set_turns_it_on() -> None:
    assert not load_config().stream.enabled
    config = load_config(overrides=["stream.pose_drift_m=0.01", "stream.seed=3"])
    assert config.stream.enabled and config.stream.pose_drift_m == 0.01 and config.stream.seed == 3


# --- a run --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_run_with_upstream_drops_counts_them_and_writes_stream_csv(tmp_path: Path) -> None:
    root = write_room_sequence(tmp_path / "scan")
    settings = StreamConfig(seed=1, drop_probability=0.3, pose_drift_m=0.002)
    expected_lost = [position for position in range(FRAMES) if StreamPerturbation(settings).is_dropped(position)]
    assert 0 < len(expected_lost) < FRAMES - 2  # the seed loses some frames, not all
    out = tmp_path / "run"
    run_mapping_only(root, out, "--set", "stream.seed=1", "--set", "stream.drop_probability=0.3",
                     "--set", "stream.pose_drift_m=0.002")
    frames = json.loads((out / "timings.json").read_text())["frames"]
    assert frames["upstream_dropped"] == len(expected_lost)
    assert frames["received"] == FRAMES - len(expected_lost)
    assert frames["received"] == sum(frames[kind] for kind in ("integrated", "empty", "dropped", "rejected", "skipped"))
    with (out / "stream.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == FRAMES
    assert [int(row["position"]) for row in rows if row["emitted"] == "0"] == expected_lost
    kept = [row for row in rows if row["emitted"] == "1"]
    assert float(kept[0]["translation_error_m"]) == 0.0 and max(float(row["translation_error_m"]) for row in kept) > 0
    assert all(row["emission_s"] == "" for row in rows)  # --rate 0: no schedule
    marker = json.loads((out / "run.json").read_text())
    assert "stream.csv" in marker["outputs"] and marker["frames"] == frames
    summary = (out / "summary.md").read_text()
    assert "lost upstream" in summary and "stream perturbed: seed 1" in summary
    assert (out / "config.yaml").read_text().count("drop_probability: 0.3") == 1
