"""The completion worker: a thread that runs the network and the CRF with torch, never Taichi.

Jobs come in through one FIFO queue and outcomes go out through another, in the same order. When the
CRF uses the network's softmax (crf.network_weight > 0, or crf.unlabelled_max_empty < 1), the worker keeps the softmax of the box it
completed last, for that box's CRF job, which the owner submits right after fusing it (before the
next network job); it never leaves the worker thread. Any
exception of a job (a broken checkpoint, a fake completer in a test, a prediction of the wrong
shape) becomes a `JobFailed` outcome: the owner drops the box and mapping goes on. Predictions are
checked here, so the owner never fuses arrays that could corrupt the map.
"""

from __future__ import annotations

import inspect
import os
import queue
import threading
import time
from typing import Protocol

import numpy as np
import torch

from scfusion_ti import crf
from scfusion_ti.backend.messages import CRFDone, CRFJob, Job, JobFailed, NetworkDone, NetworkJob, Outcome, job_stage
from scfusion_ti.config import CRFConfig
from scfusion_ti.labels import NUM_CLASSES

_STOP = object()


class _WarmUp:
    """Run the network and the CRF once on dummy input, so that the first real box does not pay
    for oneDNN's primitive creation; `done` is set afterwards, whatever happened."""

    def __init__(self, submap_size: int) -> None:
        self.network_input = np.zeros((2, submap_size, submap_size, submap_size), np.float32)
        self.network_input[1] = 1.0  # all unknown
        self.done = threading.Event()


class Prediction(Protocol):
    labels: np.ndarray
    confidence: np.ndarray
    # and optionally softmax: float32 (12, S, S, S), when complete(..., with_softmax=True) is asked


class Completes(Protocol):
    """What the worker needs of a `Completer` (tests inject slow or failing fakes)."""

    def complete(self, submap: np.ndarray) -> Prediction: ...


class CompletionWorker:
    """Start with `start()`, hand jobs to `submit`, read outcomes with `poll` / `wait`, end with
    `close()`. torch_threads > 0 is set inside the thread: torch's OpenMP thread count belongs to
    the thread that calls it, and the owner's thread never runs torch."""

    capacity = 1  # network jobs that may be out at once (the scheduler reads it)

    def __init__(self, completer: Completes, crf_config: CRFConfig, label_weight_max: float, submap_size: int,
                 torch_threads: int = 1, niceness: int = 0, device: str = "cpu") -> None:
        self.completer = completer
        self.device = device  # the CRF's torch device (pipeline.device); the completer brings its own
        self.crf_config = crf_config
        self.label_weight_max = float(label_weight_max)
        self.submap_size = int(submap_size)
        self.torch_threads = int(torch_threads)
        self.niceness = int(niceness)
        self._jobs: queue.Queue = queue.Queue()
        self._outcomes: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name="completion-worker", daemon=True)
        # The softmax of the box completed last, (ticket number, (12, S, S, S)), for its CRF job.
        self._wants_softmax = (crf_config.enabled and crf.needs_network_softmax(crf_config)
                               and _takes_softmax(completer))
        self._last_softmax: tuple[int, np.ndarray] | None = None

    def start(self) -> None:
        self._thread.start()

    @property
    def problem(self) -> str | None:
        """Why the worker can complete nothing more, or None (the process worker's interface): a
        thread turns every job's exception into a JobFailed, so it ends only when closed."""
        return None

    def submit(self, job: Job) -> None:
        self._jobs.put(job)

    def poll(self) -> Outcome | None:
        """The oldest outcome ready now, or None; never blocks."""
        try:
            return self._outcomes.get_nowait()
        except queue.Empty:
            return None

    def wait(self, timeout: float | None = None) -> Outcome | None:
        """The next outcome, blocking up to `timeout` seconds (None: until there is one)."""
        try:
            return self._outcomes.get(timeout=timeout)
        except queue.Empty:
            return None

    def start_warm_up(self) -> threading.Event:
        """Have the worker run the network and the CRF once (before playback starts); the event is
        set when it has."""
        job = _WarmUp(self.submap_size)
        self._jobs.put(job)
        return job.done

    def close(self) -> None:
        """Stop after the jobs already submitted; outcomes not read are discarded."""
        if self._thread.is_alive():
            self._jobs.put(_STOP)
            self._thread.join()

    # --- the worker thread --------------------------------------------------------------------
    def _serve(self) -> None:
        lower_this_threads_priority(self.niceness)
        if self.torch_threads > 0:
            torch.set_num_threads(self.torch_threads)
        while (job := self._jobs.get()) is not _STOP:
            if isinstance(job, _WarmUp):
                try:
                    self.warm_up_here()
                finally:
                    job.done.set()
            else:
                self._outcomes.put(self.run_job(job))

    def warm_up_here(self) -> None:
        """Run the network and the CRF once on dummy input, in the calling thread (the worker's own,
        or a worker process's); a failure is ignored: a broken completer fails, and is counted, on
        its first real box."""
        try:
            self._predict(_WarmUp(self.submap_size).network_input)
            labels = np.zeros((8, 8, 8), np.uint8)
            labels[:4], labels[4:] = 3, 5
            crf.regularize(labels, np.full(labels.shape, 2.0, np.float32), np.ones(labels.shape, bool),
                           self.crf_config, self.label_weight_max, device=self.device)
        except Exception:  # noqa: BLE001 - see the docstring
            pass

    def run_job(self, job: Job) -> Outcome:
        """One job's outcome, computed in the calling thread; never raises."""
        stage = job_stage(job)
        start = time.perf_counter()
        try:
            if isinstance(job, NetworkJob):
                self._last_softmax = None
                labels, confidence, softmax = self._predict(job.network_input)
                if softmax is not None:
                    self._last_softmax = (job.ticket.number, softmax)
                return NetworkDone(job.ticket, labels, confidence, _ms_since(start))
            return CRFDone(job.ticket, job.snapshot, self._regularize(job), _ms_since(start))
        except Exception as error:  # noqa: BLE001 - any failure drops this box only
            text = str(error).strip().splitlines()
            return JobFailed(job.ticket, stage, f"{type(error).__name__}: {text[0] if text else ''}".rstrip(": "))

    def _predict(self, network_input: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        if self._wants_softmax:
            prediction = self.completer.complete(network_input, with_softmax=True)  # type: ignore[call-arg]  # _takes_softmax
        else:
            prediction = self.completer.complete(network_input)
        shape = (self.submap_size,) * 3
        labels = np.ascontiguousarray(prediction.labels)
        confidence = np.ascontiguousarray(prediction.confidence)
        if labels.shape != shape or labels.dtype != np.uint8 or int(labels.max(initial=0)) >= NUM_CLASSES:
            raise ValueError(f"prediction labels must be uint8 {shape} ids < {NUM_CLASSES} "
                             f"(got {labels.dtype} {labels.shape})")
        if confidence.shape != shape or confidence.dtype != np.float32 or not (
            (confidence >= 0.0) & (confidence <= 1.0)
        ).all():
            raise ValueError(f"prediction confidence must be float32 {shape} within [0, 1]")
        softmax = getattr(prediction, "softmax", None) if self._wants_softmax else None
        if softmax is not None and (softmax.shape != (NUM_CLASSES, *shape) or softmax.dtype != np.float32):
            raise ValueError(f"prediction softmax must be float32 {(NUM_CLASSES, *shape)} (got {softmax.shape})")
        return labels, confidence, softmax

    def _regularize(self, job: CRFJob) -> crf.CRFResult:
        snapshot = job.snapshot
        softmax = None
        if self._last_softmax is not None and self._last_softmax[0] == job.ticket.number:
            softmax = self._last_softmax[1]
        self._last_softmax = None  # one CRF job per completed box
        return crf.regularize(
            snapshot.labels, snapshot.label_weight, snapshot.node_mask, self.crf_config, self.label_weight_max,
            network_softmax=softmax, device=self.device,
        )


def lower_this_threads_priority(niceness: int, sched_idle: bool = False) -> bool:
    """Raise the calling thread's nice value by `niceness` (Linux: a thread is a schedulable task
    with its own nice value), and with `sched_idle` put it in Linux's SCHED_IDLE class (it runs only
    when no other task wants the core). torch's OpenMP threads, created by this thread afterwards,
    inherit both. False where the platform does not allow it. SCHED_IDLE is for worker processes
    only: a thread of the owner's process in it could hold Python's lock while it waits for a core,
    and the owner would wait with it."""
    lowered = False
    try:
        thread = threading.get_native_id()
        if niceness > 0:
            os.setpriority(os.PRIO_PROCESS, thread, min(19, os.getpriority(os.PRIO_PROCESS, thread) + niceness))
            lowered = True
        if sched_idle:
            os.sched_setscheduler(thread, os.SCHED_IDLE, os.sched_param(0))
            lowered = True
    except (AttributeError, OSError):
        pass
    return lowered


def _takes_softmax(completer: Completes) -> bool:
    """Whether completer.complete accepts with_softmax (a `Completer` does; tests' fakes may not)."""
    try:
        return "with_softmax" in inspect.signature(completer.complete).parameters
    except (TypeError, ValueError):
        return False


def _ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1e3
