"""The completion worker in its own process (backend/worker_process.py): it computes exactly what
the thread worker computes (the shipped network on held-out sub-maps, bit for bit), a synchronous
reconstruction with it equals one with the thread, its death fails the jobs out instead of
hanging the owner, a network that cannot load fails each job in one line, and pipeline.worker
picks the kind as documented."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.backend.messages import JobFailed, NetworkDone, NetworkJob, Ticket
from scfusion_ti.backend.worker import CompletionWorker
from scfusion_ti.backend.worker_process import ProcessCompletionWorker, ProcessWorkerPool, can_pickle
from scfusion_ti.completion.predictor import load_completer
from scfusion_ti.config import NetworkConfig, load_config
from scfusion_ti.labels import FURNITURE
from scfusion_ti.pipeline import _worker_class

HELDOUT = Path(__file__).parent / "data" / "heldout_submaps.npz"
CONFIG = load_config()
SIZE = 64


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray


class SlowFake:
    """Picklable (module level): FURNITURE where unknown, after `seconds`."""

    def __init__(self, seconds: float = 0.0) -> None:
        self.seconds = seconds

    def complete(self, submap: np.ndarray) -> Prediction:
        time.sleep(self.seconds)
        labels = np.where(submap[1] == 1.0, FURNITURE, 0).astype(np.uint8)
        return Prediction(labels, np.full(labels.shape, 0.5, np.float32))


class PidFake:
    """Picklable: sleeps submap[0, 0, 0, 0] seconds; confidence holds the process id / 1e7."""

    def complete(self, submap: np.ndarray) -> Prediction:
        time.sleep(float(submap[0, 0, 0, 0]))
        labels = np.zeros(submap.shape[1:], np.uint8)
        return Prediction(labels, np.full(labels.shape, os.getpid() / 1e7, np.float32))


def _broken_recipe():
    raise FileNotFoundError("weights.pt: no such file")


def _job(number: int, submap: np.ndarray) -> NetworkJob:
    return NetworkJob(Ticket(number, (0, 0, 0), 0, 0), submap)


def _worker(kind: type, completer, size: int = SIZE):
    worker = kind(completer, CONFIG.crf, CONFIG.fusion.label_weight_max, size, torch_threads=1)
    worker.start()
    return worker


def _heldout_inputs(count: int) -> list[np.ndarray]:
    with np.load(HELDOUT) as data:
        return [np.stack([data["occupancy"][i], data["unknown"][i]]).astype(np.float32) for i in range(count)]


@pytest.mark.slow
def test_the_process_computes_exactly_what_the_thread_computes() -> None:
    completer = load_completer(NetworkConfig(engine="torch"))
    inputs = _heldout_inputs(2)
    results = {}
    for kind in (CompletionWorker, ProcessCompletionWorker):
        worker = _worker(kind, completer)
        try:
            assert worker.start_warm_up().wait(120)
            for number, submap in enumerate(inputs):
                worker.submit(_job(number, submap))
            results[kind] = [worker.wait(120) for _ in inputs]
        finally:
            worker.close()
    for thread_outcome, process_outcome, number in zip(results[CompletionWorker], results[ProcessCompletionWorker],
                                                      range(len(inputs))):
        assert isinstance(thread_outcome, NetworkDone) and isinstance(process_outcome, NetworkDone)
        assert process_outcome.ticket.number == number  # in order
        np.testing.assert_array_equal(process_outcome.labels, thread_outcome.labels)
        np.testing.assert_array_equal(process_outcome.confidence, thread_outcome.confidence)
        assert len(np.unique(process_outcome.labels)) >= 3  # a real prediction, not a constant


@pytest.mark.slow
def test_a_killed_worker_process_fails_the_jobs_out_and_later_ones() -> None:
    worker = _worker(ProcessCompletionWorker, PidFake(), size=16)  # its warm-up input asks for no sleep
    try:
        assert worker.start_warm_up().wait(120)
        submap = _timed_submap(30.0)
        for number in range(3):
            worker.submit(_job(number, submap))
        os.kill(worker.pid, signal.SIGKILL)
        start = time.monotonic()
        outcomes = [worker.wait(30) for _ in range(3)]
        assert time.monotonic() - start < 20  # no wait for the 30 s jobs: they are failed
        assert [o.ticket.number for o in outcomes] == [0, 1, 2]
        assert all(isinstance(o, JobFailed) and "exited (code -9)" in o.message for o in outcomes)
        worker.submit(_job(3, submap))
        later = worker.poll()
        assert isinstance(later, JobFailed) and later.ticket.number == 3
        assert worker.poll() is None and worker.wait(0.3) is None
    finally:
        worker.close()


@pytest.mark.slow
def test_a_network_that_cannot_load_in_the_process_fails_each_job_in_one_line() -> None:
    class Broken:
        recipe = staticmethod(_broken_recipe)

    worker = _worker(ProcessCompletionWorker, Broken(), size=16)
    try:
        assert worker.start_warm_up().wait(120)
        worker.submit(_job(0, np.zeros((2, 16, 16, 16), np.float32)))
        outcome = worker.wait(60)
        assert isinstance(outcome, JobFailed)
        assert "could not load its network: FileNotFoundError: weights.pt: no such file" in outcome.message
        assert "\n" not in outcome.message
    finally:
        worker.close()


@pytest.mark.slow
def test_outcomes_come_back_in_order_and_close_waits_for_the_last_job() -> None:
    worker = _worker(ProcessCompletionWorker, SlowFake(seconds=0.2), size=16)
    submap = np.zeros((2, 16, 16, 16), np.float32)
    submap[1, :8] = 1.0
    try:
        for number in range(4):
            worker.submit(_job(number, submap))
        outcomes = [worker.wait(60) for _ in range(4)]
        assert [o.ticket.number for o in outcomes] == [0, 1, 2, 3]
        assert all(isinstance(o, NetworkDone) for o in outcomes)
        assert (outcomes[0].labels[:8] == FURNITURE).all() and (outcomes[0].labels[8:] == 0).all()
        assert worker.poll() is None
    finally:
        worker.close()
    assert worker.poll() is None  # closed: nothing left, no error


def test_pipeline_worker_auto_is_a_process_for_the_configs_network_and_a_thread_for_code_given_ones() -> None:
    from_config = load_completer(NetworkConfig(engine="torch"))
    assert from_config.recipe is not None and can_pickle(from_config) is None
    assert _worker_class("auto", from_config) is ProcessCompletionWorker
    assert _worker_class("thread", from_config) is CompletionWorker
    assert _worker_class("auto", SlowFake()) is CompletionWorker
    assert _worker_class("process", SlowFake()) is ProcessCompletionWorker  # it pickles

    class Local(SlowFake):  # defined in a function: pickle cannot find it by name
        pass

    with pytest.raises(ValueError, match="pipeline.worker=process needs a completer that can be sent"):
        _worker_class("process", Local())


@pytest.mark.slow
def test_a_synchronous_reconstruction_with_the_process_equals_one_with_the_thread(taichi_cpu) -> None:
    from scfusion_ti.config import replace
    from scfusion_ti.geometry import world_to_map_for_up
    from scfusion_ti.mapping import OccupancyMap
    from scfusion_ti.pipeline import SCFusion
    from scfusion_ti.sensor.frame import Frame
    from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
    from test_run_command import HEIGHT, WIDTH, K

    room = box_room()
    frames = [Frame(i, i / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
              for i, pose in enumerate(orbit_trajectory(6))]
    base = load_config(overrides=["map.extent=[12.8, 6.4, 12.8]", "pipeline.sync_completion=true"])
    completer = load_completer(base.network)
    exports, kinds, counts = [], [], []
    for kind in ("thread", "process"):
        config = replace(base, pipeline={"worker": kind})
        occupancy_map = OccupancyMap.around_camera(config.map, frames[0].pose, world_to_map_for_up("z"))
        with SCFusion(config, occupancy_map, floor_height=0.0, completer=completer) as system:
            for frame in frames:
                system.integrate(frame)
            system.finish()
            exports.append(system.export())
            kinds.append(system.worker_kind)
            counts.append((system.backend_stats.submaps, system.backend_stats.worker_errors))
    assert kinds == ["thread", "2 processes"]  # the default pool: synchronous runs use one box at a time
    assert counts[0] == counts[1] and counts[0][0] >= 2 and counts[0][1] == 0
    assert exports[0].keys() == exports[1].keys()
    for key in exports[0]:
        np.testing.assert_array_equal(exports[0][key], exports[1][key], err_msg=key)


def _pool(completer, count: int) -> ProcessWorkerPool:
    pool = ProcessWorkerPool([ProcessCompletionWorker(completer, CONFIG.crf, CONFIG.fusion.label_weight_max, 16)
                              for _ in range(count)])
    pool.start()
    return pool


def _timed_submap(seconds: float) -> np.ndarray:
    submap = np.zeros((2, 16, 16, 16), np.float32)
    submap[0, 0, 0, 0] = seconds
    return submap


@pytest.mark.slow
def test_a_pool_runs_jobs_in_different_processes_and_answers_in_submit_order() -> None:
    pool = _pool(PidFake(), 2)
    try:
        assert pool.capacity == 2 and pool.start_warm_up().wait(120)
        pool.submit(_job(0, _timed_submap(1.5)))  # slow, handed over first
        pool.submit(_job(1, _timed_submap(0.0)))  # fast: done long before job 0
        time.sleep(0.5)
        assert pool.poll() is None  # job 1 is done, but job 0 comes first
        outcomes = [pool.wait(60), pool.wait(60)]
        assert [o.ticket.number for o in outcomes] == [0, 1]
        pids = {round(float(o.confidence.flat[0]) * 1e7) for o in outcomes}
        assert pids == set(pool.pids) and len(pids) == 2  # one job in each child
        assert pool.poll() is None and pool.wait(0.1) is None
    finally:
        pool.close()


@pytest.mark.slow
def test_a_pool_with_a_dead_child_fails_its_jobs_and_gives_later_ones_to_the_other() -> None:
    pool = _pool(PidFake(), 2)
    try:
        assert pool.start_warm_up().wait(120)
        pool.submit(_job(0, _timed_submap(30.0)))  # goes to the first child, which is then killed
        pool.submit(_job(1, _timed_submap(0.0)))
        os.kill(pool.pids[0], signal.SIGKILL)
        first, second = pool.wait(30), pool.wait(30)
        assert isinstance(first, JobFailed) and first.ticket.number == 0 and "exited (code -9)" in first.message
        assert isinstance(second, NetworkDone) and second.ticket.number == 1
        for number in (2, 3):  # both to the child still alive
            pool.submit(_job(number, _timed_submap(0.0)))
        later = [pool.wait(30), pool.wait(30)]
        assert all(isinstance(o, NetworkDone) for o in later) and [o.ticket.number for o in later] == [2, 3]
        assert {round(float(o.confidence.flat[0]) * 1e7) for o in later} == {pool.pids[1]}
    finally:
        pool.close()


def test_a_thread_worker_is_one_thread_whatever_worker_processes_says(taichi_cpu) -> None:
    from scfusion_ti.geometry import world_to_map_for_up
    from scfusion_ti.mapping import OccupancyMap
    from scfusion_ti.pipeline import SCFusion

    config = load_config(overrides=["pipeline.worker=thread", "pipeline.worker_processes=3", "submap.size=16"])
    occupancy_map = OccupancyMap.around_camera(config.map, np.eye(4), world_to_map_for_up("z"))
    with SCFusion(config, occupancy_map, floor_height=0.0, completer=SlowFake()) as system:
        assert system.worker_kind == "thread" and system._scheduler.worker.capacity == 1


def test_box_overlap_by_hand() -> None:
    from scfusion_ti.backend.scheduler import box_overlap

    assert box_overlap((0, 0, 0), (16, 0, 0), 64) == 48 / 64
    assert box_overlap((0, 0, 0), (32, 32, 0), 64) == (32 * 32 * 64) / 64 ** 3
    assert box_overlap((0, 0, 0), (-64, 0, 0), 64) == 0.0
    assert box_overlap((8, 8, 8), (8, 8, 8), 64) == 1.0


@pytest.mark.slow
def test_live_with_two_worker_processes_keeps_two_boxes_out_that_do_not_overlap(taichi_cpu) -> None:
    from scfusion_ti.backend.scheduler import box_overlap
    from scfusion_ti.geometry import world_to_map_for_up
    from scfusion_ti.mapping import OccupancyMap
    from scfusion_ti.pipeline import SCFusion
    from scfusion_ti.sensor.frame import Frame
    from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
    from test_run_command import HEIGHT, WIDTH, K

    room = box_room()
    frames = [Frame(i, i / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
              for i, pose in enumerate(orbit_trajectory(12))]
    config = load_config(overrides=["map.extent=[12.8, 6.4, 12.8]", "pipeline.worker=process",
                                    "pipeline.worker_processes=2", "pipeline.cover_every=1"])
    occupancy_map = OccupancyMap.around_camera(config.map, frames[0].pose, world_to_map_for_up("z"))
    most_out = 0
    with SCFusion(config, occupancy_map, floor_height=0.0, completer=SlowFake(seconds=1.0)) as system:
        for frame in frames:
            system.integrate(frame)
            out = [ticket.anchor for ticket, _ in system._scheduler._network_out.values()]
            most_out = max(most_out, len(out))
            assert len(out) <= 2
            assert all(box_overlap(a, b, config.submap.size) <= 0.5 for i, a in enumerate(out) for b in out[i + 1:])
            time.sleep(0.05)
        system.finish()
        assert system.worker_kind == "2 processes"
        assert most_out == 2  # both children busy at once
        assert system.backend_stats.submaps >= 2 and system.backend_stats.worker_errors == 0
        assert (system.export()["label"] == FURNITURE).any()  # the fake's label was fused
