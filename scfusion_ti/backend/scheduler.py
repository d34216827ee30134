"""The map owner's side of the back-end (DESIGN.md section 5): which boxes are due, when one is
extracted for the worker, and the fusion and CRF write-back of what the worker returns.

Per frame, after mapping (`after_frame`):
1. the oldest outcome the worker finished, if any: a network result is fused (`fuse_submap`,
   stamped with the box's extraction frame, `config.fusion.mode`), then the fused box's CRF
   snapshot goes back to the worker; a CRF result is written back (`write_back_crf`);
2. the frame's frustum is covered (floor from `FloorTracker`), each box's staleness measured, and
   the due boxes offered to the bounded `DueQueue`, most stale first (asynchronous: on every
   `config.pipeline.cover_every`-th frame only);
3. if no outcome was handled in this frame and fewer network jobs are out than the worker can
   run at once (its `capacity`: 1, or `pipeline.worker_processes` for a pool of processes), the
   most stale box still due that does not overlap a box out by more than half is extracted and
   handed over. No more jobs than the worker runs keeps the network's input fresh; one heavy step
   (an outcome or an extraction) per frame keeps the frame's time flat, and costs the worker
   nothing while the CRF of the box just fused runs in front of the next network job.

Asynchronous (the default), the owner never waits for the worker. With
`config.pipeline.sync_completion` it completes every due box before returning, so the same frames
always give the same map, bit for bit. The time spent blocked on the worker is returned, so that
the front-end time counts only what the owner itself does.

Every stage gets its settings passed from the scheduler's own `config` (its submap, fusion, crf,
pipeline and sensor_model sections), the config the worker was made with too; of the map, the
stages read only its storage and layout (voxel grid, origin, frame count): the map has no config.

A stop that abandons jobs out (`SCFusion.stop_worker`) loses nothing a resumed run cannot redo:
`pending_boxes` are the network jobs out and the queue; `pending_crf` the fused boxes whose CRF was
out. A resumed run redoes those CRFs first (`redo_crf`): the box's network input is extracted again
(completed voxels never count as observed, so it is the input of the saved run's job), completed
without fusing, and its CRF job follows, with the network's softmax as before.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import taichi as ti

from scfusion_ti.backend.floor import FloorTracker
from scfusion_ti.backend.messages import CRFDone, CRFJob, JobFailed, NetworkDone, NetworkJob, Outcome, Ticket
from scfusion_ti.backend.stats import BackendStats, CompletionStatus
from scfusion_ti.backend.worker import CompletionWorker
from scfusion_ti.backend.worker_process import ProcessCompletionWorker, ProcessWorkerPool
from scfusion_ti.config import Config
from scfusion_ti.crf import CRFResult
from scfusion_ti.fusion import fuse_submap, read_crf_snapshot, write_back_crf
from scfusion_ti.geometry import compose
from scfusion_ti.observer import RunObserver
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.stages import (
    COMPLETION,
    COVERING,
    CRF,
    CRF_SNAPSHOT,
    CRF_WRITE_BACK,
    POP_DUE,
    SUBMAP_EXTRACTION,
    SUBMAP_FUSION,
)
from scfusion_ti.submap import DueBox, DueQueue, cover_frustum, extract_submap, measure_staleness, pop_still_due
from scfusion_ti.submap import queue_due_boxes
from scfusion_ti.submap.covering import upward_surface_histogram
from scfusion_ti.timing import StageTimer

if TYPE_CHECKING:
    from scfusion_ti.mapping import OccupancyMap

log = logging.getLogger("scfusion")


def box_overlap(a: tuple[int, int, int], b: tuple[int, int, int], size: int) -> float:
    """The fraction of a size^3 box at anchor `a` that the one at `b` covers too."""
    shared = 1
    for i, j in zip(a, b):
        shared *= max(0, size - abs(int(i) - int(j)))
    return shared / float(size) ** 3


class CompletionScheduler:
    """floor: the floor tracker, made with this config's map.floor_height and the reader's."""

    def __init__(self, config: Config, occupancy_map: OccupancyMap,
                 worker: CompletionWorker | ProcessCompletionWorker | ProcessWorkerPool, timer: StageTimer,
                 floor: FloorTracker, stats: BackendStats) -> None:
        self.config = config
        self.observer: RunObserver | None = None  # SCFusion.set_observer
        self.map = occupancy_map
        self.worker = worker
        self.timer = timer
        self.floor = floor
        self.stats = stats
        self.queue = DueQueue(config.submap.queue_size)
        self.sync = config.pipeline.sync_completion
        # The CRF regularises the fused labels; naive fusion writes a separate label map it never reads.
        self.use_crf = config.crf.enabled and config.fusion.mode == "gated"
        # The boxes whose network jobs are out, by ticket number, each with the input buffer it was
        # extracted into; synchronous runs keep one out, so that the map does not depend on which
        # child is faster.
        self._slots = 1 if self.sync else worker.capacity
        self._network_out: dict[int, tuple[Ticket, np.ndarray]] = {}
        self._boxes_out: dict[int, DueBox] = {}  # the queue's box of each network job out (`pending_boxes`)
        self._crf_out: dict[int, Ticket] = {}  # the fused boxes whose CRF job is out (`pending_crf`)
        self._crf_redo: list[tuple[tuple[int, int, int], int]] = []  # (anchor, queued_frame) to redo
        self._redo_out: dict[int, Ticket] = {}  # network jobs out for a CRF redo (never fused)
        self._outstanding = 0  # jobs submitted whose outcome has not been handled
        self._tickets = 0
        self._failures_told: set[str] = set()  # failure messages already logged (once each)
        self._worker_gone_told = False
        size = config.submap.size
        # Reused: a buffer is refilled only after its job's outcome is back.
        self._free_inputs = [np.empty((2, size, size, size), np.float32) for _ in range(self._slots)]

    def warm_up(self) -> None:
        """Compile (or load from Taichi's cache) the owner's back-end kernels on a box entirely
        outside the extent, which changes nothing, while the worker runs its network once; returns
        when both are done."""
        worker_ready = self.worker.start_warm_up()
        submap = self.config.submap
        size = submap.size
        outside = np.array([-2 * size] * 3, np.int32)
        measure_staleness(self.map, outside[None], size, submap.tau_t)
        extract_submap(self.map, outside, size, self.config.sensor_model.observed_weight, out=self._free_inputs[0])
        empty = np.zeros((size,) * 3, np.uint8)
        fuse_submap(self.map, outside, empty, np.zeros(empty.shape, np.float32), 0, self.config.fusion,
                    self.config.sensor_model)
        snapshot = read_crf_snapshot(self.map, outside, size)
        write_back_crf(self.map, snapshot, CRFResult(snapshot.labels, snapshot.label_weight, snapshot.node_mask))
        if not self.floor.known:
            upward_surface_histogram(self.map, self.config.sensor_model.observed_weight)  # the floor estimate's kernel
        ti.sync()
        worker_ready.wait()
        if self.sync and (self._crf_redo or len(self.queue)):
            # A resumed synchronous run: what the saved run had not finished comes before any frame,
            # as it would have in that run (the CRFs it abandoned first).
            self._complete_due_boxes()

    @property
    def busy(self) -> bool:
        return self._outstanding > 0

    def after_frame(self, frame: Frame) -> float:
        """The owner's back-end work after mapping `frame` (module docstring); returns the
        milliseconds spent waiting for the worker (0 unless synchronous)."""
        outcome = self.worker.poll()
        if outcome is not None:
            self._handle(outcome)
        self._queue_due_boxes(frame)
        if self.sync:
            return self._complete_due_boxes()
        if outcome is None:
            self._dispatch()
        return 0.0

    def finish(self, complete_queued: bool = True, stop_requested: Callable[[], bool] = lambda: False) -> None:
        """Complete every box still due in the queue (or, with complete_queued False, only the jobs
        already out) and handle their outcomes; `stop_requested()` true (checked between boxes)
        stops handing out more."""
        if complete_queued:
            self._complete_due_boxes(stop_requested)
        else:
            self._wait_until_idle()

    # --- covering and queueing ----------------------------------------------------------------
    def _queue_due_boxes(self, frame: Frame) -> None:
        # Live, consecutive views overlap almost entirely, and the queue is full anyway: measuring
        # every k-th one saves front-end time. Synchronous runs complete what every frame makes due.
        if not self.sync and (self.map.frame_count - 1) % self.config.pipeline.cover_every != 0:
            return
        with self.timer.stage(COVERING):
            camera_height = float(compose(self.map.world_to_map, frame.pose)[1, 3])
            floor = self.floor.height(self.map, camera_height)
            if floor is None:
                return  # no floor seen yet: sub-maps have no bottom
            submap = self.config.submap
            anchors = cover_frustum(self.map, frame.pose, frame.intrinsics, frame.width, frame.height, floor, submap)
            staleness = measure_staleness(self.map, anchors, submap.size, submap.tau_t)
            queue_due_boxes(self.queue, staleness, submap, self.map.frame_count)

    # --- what a resumed run takes over ----------------------------------------------------------
    def pending_boxes(self) -> list[DueBox]:
        """The boxes not completed yet: those whose network job is out (after a stop that abandoned
        it, `SCFusion.stop_worker`), then the queue's in the order `pop` would take them."""
        return [*(self._boxes_out[number] for number in sorted(self._boxes_out)), *self.queue.waiting()]

    def pending_crf(self) -> list[tuple[tuple[int, int, int], int]]:
        """(anchor, queued_frame) of the fused boxes whose CRF is not written back yet: jobs out (after
        a stop that abandoned them), then redos not finished, in the order they were due."""
        out = {**self._crf_out, **self._redo_out}
        return [*((out[n].anchor, out[n].queued_frame) for n in sorted(out)), *self._crf_redo]

    def redo_crf(self, boxes: list[tuple[tuple[int, int, int], int]]) -> None:
        """Redo the CRF of a saved run's `pending_crf()` boxes before any other job (module docstring)."""
        if self.use_crf:
            self._crf_redo.extend(boxes)

    def put_back(self, boxes: list[DueBox]) -> int:
        """Queue a saved run's `pending_boxes()` again (a resumed run, `SCFusion.restore`), so
        they are completed as if that run had gone on; returns how many are waiting."""
        for box in reversed(boxes):  # the last first: ties keep their order (DueQueue.put_back)
            self.queue.put_back(box)
        return len(self.queue)

    # --- handing boxes to the worker ----------------------------------------------------------
    def _dispatch(self) -> bool:
        """Extract the most stale box still due for the worker if it can take another network job
        (one not overlapping a box out by more than half: that space is being completed); True if
        one was handed over."""
        if len(self._network_out) >= self._slots:
            return False
        if self._worker_problem() is not None:  # its processes have exited: extracting for it is wasted time
            return False
        if self._crf_redo:  # a resumed run's abandoned CRFs: completed again, never fused (module docstring)
            anchor, queued_frame = self._crf_redo.pop(0)
            self._hand_over(DueBox(anchor, 0.0, queued_frame, queued_frame), redo=True)
            return True
        out = [ticket.anchor for ticket, _ in self._network_out.values()]
        size = self.config.submap.size
        accept = None if not out else (lambda anchor: all(box_overlap(anchor, other, size) <= 0.5 for other in out))
        with self.timer.stage(POP_DUE):  # re-measuring the waiting boxes is scheduling, not extraction
            box = pop_still_due(self.queue, self.map, self.config.submap, accept)
        if box is None:
            return False
        self._hand_over(box)
        return True

    def _hand_over(self, box: DueBox, redo: bool = False) -> None:
        """Extract `box` into a free input buffer and submit its network job, recorded as out first
        (`pending_boxes`, or `pending_crf` for a redo)."""
        buffer = self._free_inputs.pop()
        with self.timer.stage(SUBMAP_EXTRACTION):
            extracted = extract_submap(self.map, np.asarray(box.anchor), self.config.submap.size,
                                       self.config.sensor_model.observed_weight, out=buffer)
        ticket = self._ticket(box, extracted.frame)
        self._network_out[ticket.number] = (ticket, buffer)
        if redo:
            self._redo_out[ticket.number] = ticket
        else:
            self._boxes_out[ticket.number] = box
        self._submit(NetworkJob(ticket, extracted.network_input))

    def _network_back(self, ticket: Ticket) -> None:
        """A network job's outcome is in: its buffer may be refilled."""
        _, buffer = self._network_out.pop(ticket.number)
        self._boxes_out.pop(ticket.number, None)
        self._free_inputs.append(buffer)

    def _ticket(self, box: DueBox, extracted_frame: int) -> Ticket:
        self._tickets += 1
        return Ticket(self._tickets - 1, box.anchor, box.queued_frame, extracted_frame)

    def _submit(self, job: NetworkJob | CRFJob) -> None:
        # Counted after the hand-over: a Ctrl-C in between leaves an outcome nobody waits for (it is
        # discarded), never a wait for an outcome that cannot come.
        self.worker.submit(job)
        self._outstanding += 1

    def _complete_due_boxes(self, stop_requested: Callable[[], bool] = lambda: False) -> float:
        waited = self._wait_until_idle()
        while not stop_requested() and self._dispatch():
            waited += self._wait_until_idle()
        return waited

    def _wait_until_idle(self) -> float:
        """Handle outcomes until no job is out; returns the milliseconds blocked on the worker."""
        waited = 0.0
        while self._outstanding > 0:
            start = time.perf_counter()
            outcome = self.worker.wait()
            waited += (time.perf_counter() - start) * 1e3
            assert outcome is not None, "wait() without a timeout gives None only after close()"
            self._handle(outcome)
        return waited

    # --- outcomes -----------------------------------------------------------------------------
    def _handle(self, outcome: Outcome) -> None:
        self._outstanding = max(0, self._outstanding - 1)
        if isinstance(outcome, NetworkDone):
            self._fuse(outcome)
        elif isinstance(outcome, CRFDone):
            self._write_back(outcome)
        else:
            self._drop(outcome)

    def _fuse(self, done: NetworkDone) -> None:
        ticket = done.ticket
        self._network_back(ticket)
        self.timer.add(COMPLETION, done.milliseconds)
        if self._redo_out.pop(ticket.number, None) is not None:  # fused by the saved run: its CRF only
            self._submit_crf(ticket)
            return
        with self.timer.stage(SUBMAP_FUSION):
            counts = fuse_submap(self.map, np.asarray(ticket.anchor), done.labels, done.confidence,
                                 ticket.extracted_frame, self.config.fusion, self.config.sensor_model)
        lag = self.map.frame_count - ticket.queued_frame
        self.stats.submaps += 1
        self.stats.voxels_completed += counts.completed
        self.stats.lag_frames.append(lag)
        self.stats.record_event("fused", ticket.anchor, lag)
        if self.observer is not None:
            self.observer.on_submap(ticket.anchor, done.labels)
        if self.use_crf:
            self._submit_crf(ticket)

    def _submit_crf(self, ticket: Ticket) -> None:
        with self.timer.stage(CRF_SNAPSHOT):
            snapshot = read_crf_snapshot(self.map, np.asarray(ticket.anchor), self.config.submap.size)
        self._crf_out[ticket.number] = ticket  # before the hand-over: a stop in between redoes it
        self._submit(CRFJob(ticket, snapshot))

    def _write_back(self, done: CRFDone) -> None:
        self.timer.add(CRF, done.milliseconds)
        with self.timer.stage(CRF_WRITE_BACK):
            counts = write_back_crf(self.map, done.snapshot, done.result)
        self._crf_out.pop(done.ticket.number, None)
        self.stats.regularized += 1
        self.stats.crf_written += counts.written
        self.stats.crf_skipped += counts.skipped
        self.stats.record_event("crf", done.ticket.anchor, self.map.frame_count - done.ticket.queued_frame)

    def _drop(self, failed: JobFailed) -> None:
        ticket = failed.ticket
        if failed.stage == COMPLETION:
            self._network_back(ticket)
            self._redo_out.pop(ticket.number, None)
            self.stats.network_errors += 1
        else:
            self._crf_out.pop(ticket.number, None)
        self.stats.worker_errors += 1
        self.stats.last_error = failed.message
        self.stats.record_event("failed", ticket.anchor, self.map.frame_count - ticket.queued_frame)
        # Once per distinct reason: a worker that fails every box would otherwise print a line per box.
        if failed.message not in self._failures_told:
            self._failures_told.add(failed.message)
            log.warning("completion worker: %s of the box at %s failed, box dropped (%s); further failures "
                        "for this reason are counted, not repeated",
                        "the network" if failed.stage == COMPLETION else "the CRF", ticket.anchor, failed.message)

    # --- status ---------------------------------------------------------------------------------
    def status(self) -> CompletionStatus:
        """Whether completion is working (backend/stats.py, CompletionStatus); readable after the
        worker was closed too."""
        stats = self.stats
        return CompletionStatus(
            enabled=True, submaps_completed=stats.submaps, submaps_failed=stats.network_errors,
            crf_failed=stats.worker_errors - stats.network_errors, worker_problem=self._worker_problem(),
            last_error=stats.last_error,
        )

    def _worker_problem(self) -> str | None:
        problem = getattr(self.worker, "problem", None)
        if problem is not None and not self._worker_gone_told:
            self._worker_gone_told = True
            log.warning("%s: no more sub-maps are completed; mapping goes on", problem)
        return problem
