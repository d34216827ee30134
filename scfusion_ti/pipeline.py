"""The core SCFusion object: frames in, map out, no I/O (DESIGN.md section 1).

Whoever owns an `SCFusion` is the map owner: the one thread that calls Taichi. Each frame goes
through input processing and mapping (the front-end); with completion on, the back-end's owner
side (`backend.scheduler.CompletionScheduler`: covering, staleness, extraction, fusion, the CRF's
snapshot and write-back) runs right after, and its completion worker thread (`backend.worker`)
runs the network and the CRF with torch. `finish` completes what is still queued or in flight.
With completion off (`config.pipeline.completion` false) it is mapping only, nothing else runs.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import taichi as ti

from scfusion_ti.backend.floor import FloorTracker
from scfusion_ti.backend.stats import BackendStats, CompletionCounts, CompletionStatus
from scfusion_ti.config import Config
from scfusion_ti.errors import SystemClosedError
from scfusion_ti.geometry import intrinsics_problem, pose_problem
from scfusion_ti.mapping import DepthIntegrator, IntegrationStats, OccupancyMap
from scfusion_ti.mapping.colour_integrator import ColourIntegrator
from scfusion_ti.observer import RunObserver
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.stages import (  # noqa: F401 - re-exported: the stage names' historical home
    COMPLETION,
    COLOUR,
    CRF,
    INPUT_PROCESSING,
    MAPPING,
    STAGES,
    SUBMAP_EXTRACTION,
    SUBMAP_FUSION,
)
from scfusion_ti.submap import DueBox
from scfusion_ti.timing import Samples, StageTimer

# The back-end (and torch with it) loads only when completion is on: mapping-only runs start faster.
if TYPE_CHECKING:
    from scfusion_ti.backend.scheduler import CompletionScheduler
    from scfusion_ti.backend.worker import Completes
    from scfusion_ti.backend.worker_process import ProcessCompletionWorker

log = logging.getLogger("scfusion")


@dataclass(frozen=True)
class FrameReport:
    """What `integrate` did with one frame."""

    frame_index: int  # the frame's own index in its sequence
    stats: IntegrationStats  # the map's view: pixels, blocks, out-of-extent, why rejected
    front_end_ms: float  # everything the owner did for this frame (not its waits for the worker), 0 if rejected

    @property
    def integrated(self) -> bool:
        return self.stats.integrated

    @property
    def rejected(self) -> str | None:
        return self.stats.rejected

    @property
    def empty(self) -> str | None:
        """Why the frame fused nothing (counted in `frames_empty`, not as integrated), if it did."""
        return self.stats.fused_nothing


class PoseSample:
    """The camera poses of the integrated frames, in bounded memory: every `stride`-th one, at
    most `MAX_POSES` (past that, every other one is let go and the stride doubles). `middle()` is
    the middle frame's pose (views.png's camera): exactly it while at most `MAX_POSES` frames came,
    else the kept pose nearest to it (within stride / 2 frames). `len()` counts every pose."""

    MAX_POSES = 2048  # 256 KiB of 4x4 float64

    def __init__(self) -> None:
        self.stride = 1
        self.count = 0
        self._kept: list[np.ndarray] = []  # poses 0, stride, 2 stride, ...

    def append(self, pose: np.ndarray) -> None:
        if self.count % self.stride == 0:
            self._kept.append(np.array(pose, np.float64))  # a copy: not the frame's array, whatever holds it
            if len(self._kept) > self.MAX_POSES:
                self._kept = self._kept[::2]
                self.stride *= 2
        self.count += 1

    def middle(self) -> np.ndarray | None:
        """The pose of frame count // 2 (the nearest kept one), None before any."""
        if not self._kept:
            return None
        return self._kept[min(round((self.count // 2) / self.stride), len(self._kept) - 1)]

    def __len__(self) -> int:
        return self.count

    def __bool__(self) -> bool:
        return self.count > 0


def _worker_class(kind: str, completer: Completes) -> type:
    """pipeline.worker resolved: auto is a process for a completer that can be rebuilt from the
    config (load_completer's), a thread for one handed in by code; process asks for one."""
    # The back-end loads torch: imported with completion on only, here and in _start_backend.
    from scfusion_ti.backend.worker import CompletionWorker
    from scfusion_ti.backend.worker_process import ProcessCompletionWorker, can_pickle

    if kind == "thread" or (kind == "auto" and getattr(completer, "recipe", None) is None):
        return CompletionWorker
    problem = can_pickle(completer)
    if problem is not None:
        raise ValueError(f"pipeline.worker=process needs a completer that can be sent to another process ({problem}); "
                         "use pipeline.worker=thread")
    return ProcessCompletionWorker


class SCFusion:
    """Incremental mapping and semantic completion of a stream of depth frames.

    completer: what completes a sub-map (a `Completer`, or a test's fake); required when
    config.pipeline.completion is on, unused otherwise. The caller loads it (weights are I/O).
    Counters: `frames_integrated`, `frames_empty` (processed, fused nothing: all holes or outside
    the extent; by reason in `empty_reasons`), `frames_rejected`; latency: `timer` (per stage, ms, ti.sync
    included; the worker's stages as it measured them) and `front_end_ms` (per integrated frame);
    the back-end's counts and trace in `backend_stats`.

    After `close()` (or the end of its `with` block) every method and `map` raise
    `SystemClosedError`: the map went back to the process's pool and may be the next system's. The
    counters and records above (plain attributes with no map behind them), `mapping_only` and
    `completion_status` stay readable."""

    def __init__(self, config: Config, occupancy_map: OccupancyMap, floor_height: float | None = None,
                 completer: Completes | None = None) -> None:
        self.config = config
        self.observer: RunObserver | None = None  # set_observer: told of each frame and fused sub-map
        self._map: OccupancyMap | None = occupancy_map  # None once closed (see `map`)
        self._closed = False
        self._closed_status: CompletionStatus | None = None  # completion_status as close() left it
        self.integrator = DepthIntegrator(config.input, config.sensor_model)
        # output.colour = rgb: frames that come with an RGB image colour the map (mapping/colour_integrator.py).
        self.colour_integrator = ColourIntegrator(config.colour) if config.output.colour == "rgb" else None
        self.frames_coloured = 0
        self.timer = StageTimer(sync=ti.sync)
        self.front_end_ms = Samples()  # per integrated frame, in bounded memory (timing.py)
        self.frames_integrated = 0
        self.frames_empty = 0
        self.empty_reasons: Counter[str] = Counter()
        self.frames_rejected = 0
        self.last_frame_index: int | None = None  # the sequence index of the last frame given to `integrate`
        self.backend_stats = BackendStats()
        self.poses = PoseSample()  # camera-to-world of the integrated frames (bounded), for pictures
        self._scheduler: CompletionScheduler | None = None
        # "thread", "process" or "N processes" once the back-end runs (pipeline.worker resolved)
        self.worker_kind = ""
        if config.pipeline.completion:
            if completer is None:
                raise ValueError("completion is on (pipeline.completion) but no completer was given")
            self._scheduler = self._start_backend(completer, floor_height)
        self._mapping_only = self._scheduler is None

    def _start_backend(self, completer: Completes, floor_height: float | None) -> CompletionScheduler:
        from scfusion_ti.backend.scheduler import CompletionScheduler  # torch: completion on only
        from scfusion_ti.backend.worker import CompletionWorker
        from scfusion_ti.backend.worker_process import ProcessWorkerPool

        # One source of truth: the worker and every stage the scheduler runs read this object's config.
        settings = self.config
        pipeline = settings.pipeline
        worker_class = _worker_class(pipeline.worker, completer)
        arguments = (completer, settings.crf, settings.fusion.label_weight_max, settings.submap.size,
                     pipeline.torch_threads, pipeline.worker_niceness, pipeline.device)
        worker: CompletionWorker | ProcessCompletionWorker | ProcessWorkerPool
        if worker_class is CompletionWorker:  # one thread; worker_processes and sched_idle do not apply
            worker = worker_class(*arguments)
            self.worker_kind = "thread"
        elif pipeline.worker_processes == 1:
            worker = worker_class(*arguments, sched_idle=pipeline.worker_sched_idle)
            self.worker_kind = "process"
        else:
            worker = ProcessWorkerPool([worker_class(*arguments, sched_idle=pipeline.worker_sched_idle)
                                        for _ in range(pipeline.worker_processes)])
            self.worker_kind = f"{pipeline.worker_processes} processes"
        worker.start()
        floor = FloorTracker(settings.map.floor_height, floor_height, settings.sensor_model.observed_weight)
        return CompletionScheduler(settings, self.map, worker, self.timer, floor, self.backend_stats)

    @classmethod
    def around_first_camera(
        cls, config: Config, world_to_map: np.ndarray, first_pose: np.ndarray, floor_height: float | None = None,
        completer: Completes | None = None,
    ) -> "SCFusion":
        """A fresh map whose extent is placed around the first camera (DESIGN.md section 2)."""
        return cls(config, OccupancyMap.around_camera(config.map, first_pose, world_to_map), floor_height, completer)

    @property
    def map(self) -> OccupancyMap:
        """The occupancy map (only the owner's thread may call into it)."""
        self._check_open("map")
        assert self._map is not None
        return self._map

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise SystemClosedError(f"SCFusion.{what}: this system was closed (its map went back to the pool and "
                                    "may be another system's now); make a new one")

    def warm_up(self, width: int, height: int, intrinsics: np.ndarray, pose: np.ndarray) -> float:
        """Compile (or load from Taichi's cache) the per-frame kernels on an all-hole frame, which
        changes no voxel and no counter, so that the first real frame is not a 0.5 s outlier that a
        live sensor would answer with dropped frames; with completion on, also the back-end's
        kernels (on a box outside the extent) and the network and CRF, once each. Returns its
        milliseconds."""
        self._check_open("warm_up")
        start = time.perf_counter()
        frame_count = self.map.frame_count
        self.integrator.integrate(self.map, np.zeros((height, width), np.float32), intrinsics, pose)
        self.map.frame_count = frame_count
        if self._scheduler is not None:
            self._scheduler.warm_up()
        ti.sync()
        return (time.perf_counter() - start) * 1e3

    def set_observer(self, observer: RunObserver | None) -> None:
        """Tell `observer` (observer.py) of each frame processed and sub-map fused from now on."""
        self._check_open("set_observer")
        self.observer = observer
        if self._scheduler is not None:
            self._scheduler.observer = observer

    def resume_state(self) -> dict[str, object]:
        """What a run resumed from this one needs besides the map (its frame count is in map_state.npz):
        the last frame given to `integrate`, the back-end's floor estimate and the due boxes not
        completed yet (queued, or abandoned in the worker by a stop), in the order they would have
        been completed, and the fused boxes whose CRF was not written back ("crf"). JSON-ready."""
        self._check_open("resume_state")
        if self._scheduler is None:
            return {"last_frame": self.last_frame_index, "floor": None, "queued": [], "crf": []}
        queued = [{"anchor": list(box.anchor), "priority": box.stale_fraction, "queued_frame": box.queued_frame,
                   "measured_frame": box.measured_frame} for box in self._scheduler.pending_boxes()]
        crf = [{"anchor": list(anchor), "queued_frame": queued_frame}
               for anchor, queued_frame in self._scheduler.pending_crf()]
        return {"last_frame": self.last_frame_index, "floor": self._scheduler.floor.state(), "queued": queued,
                "crf": crf}

    def restore(self, state: dict[str, object]) -> None:
        """Continue from a `resume_state()` of a run whose saved map this object was made with: its
        last frame, floor estimate, the due boxes it had not completed (queued again) and the CRFs it
        had not written back (redone first, backend/scheduler.py). With
        completion synchronous or off, the frames after it then give the map an uninterrupted run
        would have made, bit for bit (the due queue is empty between frames then)."""
        self._check_open("restore")
        last_frame = state.get("last_frame")
        self.last_frame_index = None if last_frame is None else int(last_frame)  # type: ignore[call-overload]
        floor = state.get("floor")
        if self._scheduler is not None and isinstance(floor, dict):
            self._scheduler.floor.restore(floor)
        queued = state.get("queued")
        if self._scheduler is not None and isinstance(queued, list) and queued:
            self._scheduler.put_back([DueBox(_anchor(box), float(box["priority"]), int(box["queued_frame"]),
                                             int(box["measured_frame"])) for box in queued])
        crf = state.get("crf")
        if self._scheduler is not None and isinstance(crf, list) and crf:
            self._scheduler.redo_crf([(_anchor(box), int(box["queued_frame"])) for box in crf])

    @property
    def mapping_only(self) -> bool:
        """Completion off (config.pipeline.completion false); answered after `close` too."""
        return self._mapping_only

    def integrate(self, frame: Frame) -> FrameReport:
        """Process and map one frame, then do the owner's back-end work for it. A frame with an
        unusable pose or intrinsics is counted as rejected and changes nothing."""
        self._check_open("integrate")
        self.last_frame_index = frame.index
        problem = intrinsics_problem(frame.intrinsics) or pose_problem(frame.pose)
        if problem is not None:
            return self._reject(frame, IntegrationStats(frame_index=self.map.frame_count, rejected=problem))
        self.backend_stats.now()  # the first frame starts the run's clock
        start = time.perf_counter()
        stats = self.integrator.integrate(self.map, frame.depth, frame.intrinsics, frame.pose)
        if not stats.integrated:
            return self._reject(frame, stats)
        self.timer.add(INPUT_PROCESSING, stats.input_ms)
        self.timer.add(MAPPING, stats.mapping_ms)
        if frame.colour is not None and self.colour_integrator is not None and stats.fused_nothing is None:
            self._integrate_colour(frame)
        waited_ms = self._scheduler.after_frame(frame) if self._scheduler is not None else 0.0
        elapsed_ms = (time.perf_counter() - start) * 1e3 - waited_ms
        self.front_end_ms.append(elapsed_ms)
        if stats.fused_nothing is not None:
            self._count_empty(frame, stats.fused_nothing)
        else:
            self.frames_integrated += 1
            self.poses.append(frame.pose)
        self.backend_stats.record_frame(elapsed_ms, self.queue_length)
        if self.observer is not None:
            self.observer.on_frame(frame.index, frame.pose, frame.depth, elapsed_ms, stats.fused_nothing is None)
        return FrameReport(frame.index, stats, elapsed_ms)

    def _integrate_colour(self, frame: Frame) -> None:
        assert frame.colour is not None and self.colour_integrator is not None
        image = frame.colour
        elapsed_ms = self.colour_integrator.integrate(
            self.map, self.integrator, frame.intrinsics, frame.pose, image.rgb,
            image.intrinsics, image.depth_to_colour,
        )
        self.timer.add(COLOUR, elapsed_ms)
        self.frames_coloured += 1

    def _count_empty(self, frame: Frame, reason: str) -> None:
        # A sequence of such frames would otherwise print a line per frame: one warning per reason.
        if not self.empty_reasons[reason]:
            log.warning("frame %d (%s) fused nothing: %s; such frames are counted as empty, not as integrated "
                        "(warned once)", frame.index, frame.source or "no file", reason)
        self.empty_reasons[reason] += 1
        self.frames_empty += 1

    def _reject(self, frame: Frame, stats: IntegrationStats) -> FrameReport:
        log.warning("frame %d (%s) not integrated: %s", frame.index, frame.source or "no file", stats.rejected)
        self.frames_rejected += 1
        return FrameReport(frame.index, stats, 0.0)

    @property
    def queue_length(self) -> int:
        """Due boxes waiting for the worker."""
        self._check_open("queue_length")
        return 0 if self._scheduler is None else len(self._scheduler.queue)

    def finish(self, complete_queued: bool = True, stop_requested: Callable[[], bool] = lambda: False) -> None:
        """Complete what is still queued and in flight (complete_queued False: only what is in
        flight, e.g. after Ctrl-C; `stop_requested()` true, checked between sub-maps: no more from
        the queue), then wait for the device."""
        self._check_open("finish")
        if self._scheduler is not None:
            self._scheduler.finish(complete_queued, stop_requested)
        ti.sync()
        self.backend_stats.mark_end()

    def completion_counts(self) -> CompletionCounts:
        """timings.json's "completion" (zeros while mapping only)."""
        self._check_open("completion_counts")
        if self._scheduler is None:
            return CompletionCounts()
        return self.backend_stats.counts(self._scheduler.queue.dropped)

    @property
    def completion_status(self) -> CompletionStatus:
        """Whether semantic completion is working (backend/stats.py): `.failure` is one line saying
        why not (the worker's processes exited, or every sub-map sent to it failed), None while it
        works or mapping only. A record, readable after `close()` too."""
        if self._closed_status is not None:
            return self._closed_status
        if self._scheduler is None:
            return CompletionStatus()
        return self._scheduler.status()

    def export(self) -> dict[str, np.ndarray]:
        """The map.npz arrays (docs/FORMATS.md)."""
        self._check_open("export")
        return self.map.export(self.config.sensor_model.observed_weight)

    def __enter__(self) -> "SCFusion":
        self._check_open("__enter__")
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the completion worker (after its current job) and give the map's storage back to the
        process's pool (mapping/pool.py). The object then holds no path to the map (the next
        system of its layout may take it, as the very same object): every later call raises
        `SystemClosedError`; a second `close` does nothing."""
        if self._closed:
            return
        self._closed = True
        scheduler, occupancy_map = self._scheduler, self._map
        self._scheduler = self._map = None  # the scheduler holds the map too
        try:
            if scheduler is not None:
                scheduler.worker.close()
                self._closed_status = scheduler.status()
        finally:
            if occupancy_map is not None:
                occupancy_map.release()

    def stop_worker(self) -> None:
        """Stop the completion worker, keeping the map (jobs still out are abandoned)."""
        self._check_open("stop_worker")
        if self._scheduler is not None:
            self._scheduler.worker.close()


def _anchor(box: dict) -> tuple[int, int, int]:
    """A resume point's box anchor (run.json: a list of three integers) as the scheduler's tuple."""
    x, y, z = box["anchor"]
    return int(x), int(y), int(z)
