"""The completion worker in a process of its own (`pipeline.worker: process`).

Why a process: Taichi's kernel launches keep Python's GIL while they run, and the map owner does
Python work between them, so a worker *thread* can only start its next torch op in the owner's
gaps; on a 2-core machine live at 30 Hz it completed a box in about 1.8 s where one idle core
takes 1.5 s (docs/RESULTS.md, "The completion worker in its own process"). A process has its own
interpreter, and the kernel's scheduler alone shares the cores: the worker still runs niced, so
the front-end preempts it.

The child builds its completer itself from a picklable recipe (`Completer.recipe`, set by
`load_completer`; or a completer that pickles) and then runs the thread worker's own job code
(`CompletionWorker.run_job`) on each job, so both kinds compute the same thing. The interface is
the thread worker's: `start`, `submit`, `poll`, `wait`, `start_warm_up`, `close`. The child
never imports the owner's Taichi fields; arrays cross as pickles through two queues, in order.

If the child dies (killed, out of memory), every job still out, and every later one, comes back
as a `JobFailed` naming its exit code: the owner drops those boxes and mapping goes on. The
child ignores SIGINT and SIGHUP (the terminal sends them to the whole process group; the owner
decides how a run stops) and exits on its own when the owner's process is gone.
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import queue
import signal
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from scfusion_ti.backend.messages import Job, JobFailed, Outcome, job_stage
from scfusion_ti.config import CRFConfig

log = logging.getLogger("scfusion")

# spawn, not fork: the owner has Taichi's and oneDNN's threads running, which a fork would copy
# half-alive into the child.
_CONTEXT = multiprocessing.get_context("spawn")
_WARM_UP = "warm-up"
_STOP = None
# How often a blocked wait looks whether the child is still alive.
_ALIVE_CHECK_S = 0.25
# close(): how long to let the child finish the jobs already handed over before it is killed.
CLOSE_TIMEOUT_S = 120.0


def can_pickle(completer: object) -> str | None:
    """None if the completer (or its recipe) can be sent to a worker process; else why not."""
    try:
        pickle.dumps(_factory_of(completer))
        return None
    except Exception as error:  # noqa: BLE001 - any pickling failure means "use a thread"
        return f"{type(error).__name__}: {error}"


def _factory_of(completer: object) -> Callable[[], Any] | object:
    recipe = getattr(completer, "recipe", None)
    return recipe if recipe is not None else completer


class _Ready:
    """start_warm_up's answer: `wait()` returns when the child has warmed up, or has died."""

    def __init__(self, event: Any, process: Any) -> None:
        self._event = event
        self._process = process

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._event.wait(_ALIVE_CHECK_S):
            if not self._process.is_alive() or (deadline is not None and time.monotonic() >= deadline):
                return self._event.is_set()
        return True

    def is_set(self) -> bool:
        return bool(self._event.is_set())


class ProcessCompletionWorker:
    """The completion worker as a child process; the same interface as `CompletionWorker`.

    completer: a `Completer` with a `recipe` (rebuilt in the child), or any completer that pickles
    (tests' fakes at module level). torch_threads, niceness and sched_idle apply to the whole child."""

    def __init__(self, completer: object, crf_config: CRFConfig, label_weight_max: float, submap_size: int,
                 torch_threads: int = 1, niceness: int = 0, device: str = "cpu", sched_idle: bool = False) -> None:
        self._jobs = _CONTEXT.Queue()
        self._outcomes = _CONTEXT.Queue()
        self._warmed = _CONTEXT.Event()
        self._process = _CONTEXT.Process(
            target=_serve_in_child, name="completion-worker", daemon=True,
            args=(_factory_of(completer), crf_config, float(label_weight_max), int(submap_size),
                  int(torch_threads), int(niceness), device, bool(sched_idle), self._jobs, self._outcomes,
                  self._warmed),
        )
        self._pending: deque[Job] = deque()  # handed over, no outcome yet, in order
        self._failed: deque[JobFailed] = deque()  # outcomes made here because the child is gone
        self._closed = False
        self._stop_sent = False

    capacity = 1  # network jobs that may be out at once (the scheduler reads it)

    @property
    def pid(self) -> int | None:
        return self._process.pid

    @property
    def alive(self) -> bool:
        return not self._closed and (self._process.exitcode is None)

    def start(self) -> None:
        self._process.start()

    def submit(self, job: Job) -> None:
        """Hand a job over. The arrays are pickled by the queue's feeder thread after this returns:
        as with the thread worker, the owner must not refill a NetworkJob's input before its outcome."""
        if not self.alive:
            self._failed.append(self._died(job))
            return
        self._pending.append(job)
        self._jobs.put(job)

    def poll(self) -> Outcome | None:
        """The oldest outcome ready now, or None; never blocks."""
        if self._failed:
            return self._failed.popleft()
        if self._closed:
            return None
        try:
            return self._received(self._outcomes.get_nowait())
        except queue.Empty:
            return self._if_dead()

    def wait(self, timeout: float | None = None) -> Outcome | None:
        """The next outcome, blocking up to `timeout` seconds (None: until there is one, or the
        child has died and its jobs have been failed)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._failed:
                return self._failed.popleft()
            if self._closed:
                return None
            slice_s = _ALIVE_CHECK_S if deadline is None else max(0.0, min(_ALIVE_CHECK_S, deadline - time.monotonic()))
            try:
                return self._received(self._outcomes.get(timeout=slice_s))
            except queue.Empty:
                outcome = self._if_dead()
                if outcome is not None:
                    return outcome
                if deadline is not None and time.monotonic() >= deadline:
                    return None

    def start_warm_up(self) -> _Ready:
        """Have the child run the network and the CRF once; the answer's wait() returns when it has
        (or when the child has died: its first real job then fails)."""
        self._jobs.put(_WARM_UP)
        return _Ready(self._warmed, self._process)

    def close(self) -> None:
        """Stop after the jobs already submitted (killed after CLOSE_TIMEOUT_S); outcomes not read
        are discarded."""
        if self._closed:
            return
        self.stop_soon()
        self._closed = True
        if self._process.is_alive():
            self._process.join(CLOSE_TIMEOUT_S)
            if self._process.is_alive():
                log.warning("the completion worker process did not stop within %.0f s; killed", CLOSE_TIMEOUT_S)
                self._process.kill()
                self._process.join()
        # Nothing more will be read or written: do not let interpreter exit wait on the queues' feeders.
        for channel in (self._jobs, self._outcomes):
            channel.cancel_join_thread()
            channel.close()

    def stop_soon(self) -> None:
        """Ask the child to stop after the jobs already submitted, without waiting (close waits);
        a pool asks all its children first, so that they finish side by side."""
        if not self._stop_sent and self._process.is_alive():
            self._stop_sent = True
            self._jobs.put(_STOP)

    # --- the owner's bookkeeping --------------------------------------------------------------
    def _received(self, outcome: Outcome) -> Outcome:
        if self._pending:
            self._pending.popleft()
        return outcome

    def _if_dead(self) -> Outcome | None:
        """If the child has exited, fail every job still out (in order) and return the first."""
        if self._process.is_alive() or self._process.exitcode is None:
            return None
        try:  # an outcome it managed to send before dying comes first
            return self._received(self._outcomes.get_nowait())
        except (queue.Empty, EOFError, OSError):
            pass
        while self._pending:
            self._failed.append(self._died(self._pending.popleft()))
        return self._failed.popleft() if self._failed else None

    def _died(self, job: Job) -> JobFailed:
        why = "was closed" if self._closed and self._process.exitcode == 0 else f"exited (code {self._process.exitcode})"
        return JobFailed(job.ticket, job_stage(job), f"the completion worker process {why}")


def _serve_in_child(factory: Callable[[], Any] | object, crf_config: CRFConfig, label_weight_max: float,
                    submap_size: int, torch_threads: int, niceness: int, device: str, sched_idle: bool,
                    jobs: Any, outcomes: Any, warmed: Any) -> None:
    """The child's main: build the completer, then answer jobs until told to stop."""
    for signum in (signal.SIGINT, getattr(signal, "SIGHUP", None)):
        if signum is not None:
            signal.signal(signum, signal.SIG_IGN)
    import torch

    from scfusion_ti.backend.worker import CompletionWorker, lower_this_threads_priority

    lower_this_threads_priority(niceness, sched_idle)
    if torch_threads > 0:
        torch.set_num_threads(torch_threads)
    worker: CompletionWorker | None = None
    problem = ""
    try:
        completer = factory() if callable(factory) and not hasattr(factory, "complete") else factory
        worker = CompletionWorker(completer, crf_config, label_weight_max, submap_size, device=device)
    except Exception as error:  # noqa: BLE001 - every job then fails with this line
        text = str(error).strip().splitlines()
        problem = f"the completion worker process could not load its network: {type(error).__name__}: " \
                  f"{text[0] if text else ''}"
    parent = multiprocessing.parent_process()
    while True:
        try:
            job = jobs.get(timeout=1.0)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                return
            continue
        if job is _STOP:
            return
        if isinstance(job, str) and job == _WARM_UP:
            if worker is not None:
                worker.warm_up_here()
            warmed.set()
            continue
        if worker is None:
            outcomes.put(JobFailed(job.ticket, job_stage(job), problem))
        else:
            outcomes.put(worker.run_job(job))


class _AllReady:
    """The pool's start_warm_up answer: wait() returns when every child has warmed up (or died)."""

    def __init__(self, parts: list[_Ready]) -> None:
        self._parts = parts

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        return all([part.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
                    for part in self._parts])

    def is_set(self) -> bool:
        return all(part.is_set() for part in self._parts)


class ProcessWorkerPool:
    """Several worker processes behind one worker's interface (`pipeline.worker_processes`): up to
    `capacity` network jobs run at once, one per child, and outcomes still come back in the order
    the jobs were submitted (a fast job waits behind a slow one handed over before it).

    Why several single-threaded children rather than one child with several torch threads: beside
    the front-end, the threads of one oneDNN op wait for each other at every barrier while the
    scheduler preempts one of them (docs/RESULTS.md, "Two worker threads live"); independent
    children do not wait for each other. A dead child fails its own jobs (ProcessCompletionWorker);
    later jobs go to the children still alive."""

    def __init__(self, workers: list[ProcessCompletionWorker]) -> None:
        assert workers, "a pool needs at least one worker"
        self._workers = workers
        self._order: deque[ProcessCompletionWorker] = deque()  # who has each job out, in submit order

    @property
    def capacity(self) -> int:
        return len(self._workers)

    @property
    def pids(self) -> list[int | None]:
        return [worker.pid for worker in self._workers]

    def start(self) -> None:
        for worker in self._workers:
            worker.start()

    def submit(self, job: Job) -> None:
        """Hand a job to the least loaded child still alive (the first one if none is)."""
        alive = [worker for worker in self._workers if worker.alive] or self._workers[:1]
        worker = min(alive, key=lambda w: sum(held is w for held in self._order))
        self._order.append(worker)
        worker.submit(job)

    def poll(self) -> Outcome | None:
        """The oldest job's outcome if it is ready; never blocks."""
        if not self._order:
            return None
        return self._taken(self._order[0].poll())

    def wait(self, timeout: float | None = None) -> Outcome | None:
        """The oldest job's outcome, blocking up to `timeout` seconds (None: until it is there)."""
        if not self._order:
            return None
        return self._taken(self._order[0].wait(timeout))

    def start_warm_up(self) -> _AllReady:
        return _AllReady([worker.start_warm_up() for worker in self._workers])

    def close(self) -> None:
        """Stop every child after the jobs already submitted (ProcessCompletionWorker.close)."""
        for worker in self._workers:
            worker.stop_soon()
        for worker in self._workers:
            worker.close()

    def _taken(self, outcome: Outcome | None) -> Outcome | None:
        if outcome is not None:
            self._order.popleft()
        return outcome
