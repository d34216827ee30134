"""The two-thread pipeline with fake completers on the analytic room (160x120): frames keep
integrating at full speed while a slow completion runs, a failing or misbehaving completer is
counted and mapping goes on, `finish` completes what is queued, naive fusion skips the CRF, and a
slow front-end at a fixed sensor rate drops and counts frames with completion on."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
from scfusion_ti.config import Config, load_config, replace
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.labels import FURNITURE
from scfusion_ti.mapping import STATE_OCCUPIED, OccupancyMap
from scfusion_ti.pipeline import COMPLETION, CRF, SCFusion
from scfusion_ti.stages import COVERING
from scfusion_ti.run.loop import run_frames
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.playback import SensorPlayback
from test_run_command import HEIGHT, WIDTH, K

FRAMES = 24


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray


class FakeCompleter:
    """Predicts FURNITURE wherever the box is unknown, after waiting for `release` (if given).
    fail_first: that many calls raise; bad_shape: returns a prediction of the wrong size."""

    def __init__(self, release: threading.Event | None = None, fail_first: int = 0, bad_shape: bool = False) -> None:
        self.release = release
        self.fail_first = fail_first
        self.bad_shape = bad_shape
        self.calls = 0
        self.started = threading.Event()

    def complete(self, submap: np.ndarray) -> Prediction:
        self.calls += 1
        self.started.set()
        if self.release is not None:
            assert self.release.wait(30), "the test never released the fake completer"
        if self.calls <= self.fail_first:
            raise RuntimeError("fake network exploded")
        labels = np.where(submap[1] == 1.0, FURNITURE, 0).astype(np.uint8)
        if self.bad_shape:
            labels = labels[:-2]
        return Prediction(labels, np.full(labels.shape, 0.9, np.float32))


@pytest.fixture(scope="module")
def room_frames() -> list[Frame]:
    room = box_room()
    return [Frame(i, i / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
            for i, pose in enumerate(orbit_trajectory(FRAMES))]


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=["map.extent=[12.8, 6.4, 12.8]"])


@pytest.fixture
def occupancy_map(taichi_cpu, config, room_frames) -> Iterator[OccupancyMap]:
    occupancy_map = OccupancyMap.around_camera(config.map, room_frames[0].pose, world_to_map_for_up("z"))
    yield occupancy_map
    occupancy_map.release()


@pytest.fixture
def make_system(occupancy_map, room_frames):
    systems = []

    def make(config: Config, completer) -> SCFusion:
        occupancy_map.reset_around_camera(room_frames[0].pose)
        system = SCFusion(config, occupancy_map, floor_height=0.0, completer=completer)
        systems.append(system)
        return system

    yield make
    for system in systems:
        system.stop_worker()


def test_frames_keep_integrating_at_full_speed_while_a_slow_completion_runs(
    make_system, config, room_frames
) -> None:
    release = threading.Event()
    fake = FakeCompleter(release)
    system = make_system(config, fake)
    try:
        system.integrate(room_frames[0])
        assert fake.started.wait(10), "no box was handed to the worker"
        for frame in room_frames[1:]:
            report = system.integrate(frame)
            assert report.integrated and report.front_end_ms < 500
        # Every frame got through while the worker was still stuck on the first box.
        assert not release.is_set() and fake.calls == 1
        assert system.frames_integrated == len(room_frames) and system.backend_stats.submaps == 0
        assert system.queue_length > 0
    finally:
        release.set()
    system.finish()
    stats = system.backend_stats
    assert stats.submaps >= 2 and stats.worker_errors == 0 and system.queue_length == 0
    assert len(system.timer.samples[COMPLETION]) == stats.submaps
    assert max(system.timer.samples[COMPLETION]) > 0
    assert max(stats.lag_frames) >= len(room_frames) - 1  # the first box waited for the whole run
    exported = system.export()
    assert ((exported["state"] == STATE_OCCUPIED) & ~exported["observed"]).sum() > 1000


def test_a_failing_completer_is_counted_and_mapping_goes_on(make_system, config, room_frames) -> None:
    sync = replace(config, pipeline={"sync_completion": True})
    reference = make_system(replace(config, pipeline={"completion": False}), None)
    for frame in room_frames[:4]:
        reference.integrate(frame)
    mapped = reference.export()

    fake = FakeCompleter(fail_first=1000)
    system = make_system(sync, fake)
    for frame in room_frames[:4]:
        assert system.integrate(frame).integrated
    system.finish()
    stats = system.backend_stats
    assert system.frames_integrated == 4 and fake.calls >= 1
    assert stats.worker_errors == fake.calls and stats.submaps == 0
    assert system.completion_counts().worker_errors == fake.calls
    assert [event.kind for event in stats.trace.events] == ["failed"] * fake.calls
    ours = system.export()
    for key in ("log_odds", "depth_weight", "label", "completion_stamp"):  # the failed boxes left no trace
        np.testing.assert_array_equal(ours[key], mapped[key], err_msg=key)


def test_a_prediction_of_the_wrong_shape_is_a_counted_worker_error(make_system, config, room_frames) -> None:
    system = make_system(replace(config, pipeline={"sync_completion": True}), FakeCompleter(bad_shape=True))
    for frame in room_frames[:2]:
        system.integrate(frame)
    system.finish()
    assert system.backend_stats.worker_errors >= 1 and system.backend_stats.submaps == 0
    assert system.frames_integrated == 2


@pytest.mark.slow
def test_one_failure_drops_one_box_only(make_system, config, room_frames) -> None:
    fake = FakeCompleter(fail_first=1)
    system = make_system(replace(config, pipeline={"sync_completion": True}, crf={"enabled": True}), fake)
    for frame in room_frames[:3]:
        system.integrate(frame)
    system.finish()
    stats = system.backend_stats
    assert stats.worker_errors == 1 and stats.submaps == fake.calls - 1 >= 1
    assert stats.regularized == stats.submaps


def test_naive_fusion_writes_the_separate_label_map_and_runs_no_crf(make_system, config, room_frames) -> None:
    naive = replace(config, pipeline={"sync_completion": True}, fusion={"mode": "naive"})
    system = make_system(naive, FakeCompleter())
    for frame in room_frames[:3]:
        system.integrate(frame)
    system.finish()
    stats = system.backend_stats
    assert stats.submaps >= 1 and stats.regularized == 0 and not system.timer.samples[CRF]
    exported = system.export()
    assert (exported["naive_label"] == FURNITURE).any() and not exported["label"].any()


def test_mapping_only_starts_no_worker(make_system, config, room_frames) -> None:
    before = threading.active_count()
    system = make_system(replace(config, pipeline={"completion": False}), None)
    for frame in room_frames[:3]:
        system.integrate(frame)
    system.finish()
    assert threading.active_count() == before and system.mapping_only
    assert system.completion_counts().submaps == 0 and not system.timer.samples[COMPLETION]


def test_completion_on_without_a_completer_is_refused(occupancy_map, config) -> None:
    with pytest.raises(ValueError, match="no completer"):
        SCFusion(config, occupancy_map, floor_height=0.0)


def test_a_slow_front_end_with_completion_on_drops_and_counts_frames(
    make_system, config, room_frames, monkeypatch: pytest.MonkeyPatch
) -> None:
    system = make_system(config, FakeCompleter())
    original = SCFusion.integrate

    def slow_integrate(self, frame):
        time.sleep(0.03)  # about 30 Hz at best, against a 200 Hz sensor
        return original(self, frame)

    monkeypatch.setattr(SCFusion, "integrate", slow_integrate)
    loop = run_frames(system, SensorPlayback(room_frames, rate_hz=200.0, queue_size=2), len(room_frames),
                      progress=False)
    system.finish()
    assert loop.dropped > 0 and loop.delivered + loop.dropped == len(room_frames)
    assert system.frames_integrated == loop.delivered


@pytest.mark.parametrize(("sync", "covered"), [(False, 4), (True, 10)])
def test_live_runs_cover_every_third_frame_synchronous_ones_every_frame(
    make_system, config, room_frames, sync: bool, covered: int
) -> None:
    settings = replace(config, pipeline={"sync_completion": sync, "cover_every": 3})
    system = make_system(settings, FakeCompleter())
    for frame in room_frames[:10]:
        system.integrate(frame)
    system.finish()
    assert len(system.timer.samples[COVERING]) == covered  # frames 1, 4, 7, 10 when live
    assert system.backend_stats.submaps >= 1
