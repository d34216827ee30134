"""The completion worker in a process of its own (`pipeline.worker: process`).

Why a process: Taichi's kernel launches keep Python's GIL while they run, and the map owner does
Python work between them, so a worker *thread* can only start its next torch op in the owner's
gaps; on a 2-core machine live at 30 Hz it completed a box in about 1.8 s where one idle core
takes 1.5 s (docs/RESULTS.md, "The completion worker in its own process"). A process has its own
interpreter, and the kernel's scheduler alone shares the cores: the worker still runs niced, so
the front-end preempts it.

How it starts: as a fresh interpreter through `subprocess` (`backend/worker_child.py`), not
through `multiprocessing`, whose spawn and forkserver run the caller's `__main__` again in the
child: a script without a main guard re-ran itself in each worker, which died at once. Nothing of
the caller runs in the child, so workers start alike from a script, a notebook, a pytest test or
an interactive shell; and nothing is forked, so the owner's Taichi, oneDNN or CUDA threads are
never copied half-alive.

The child builds its completer itself from a picklable recipe (`Completer.recipe`, set by
`load_completer`; or a completer that pickles), with the owner's `sys.path`, and then runs the
thread worker's own job code (`CompletionWorker.run_job`) on each job (`worker_serve.py`), so both
kinds compute the same thing. The interface is the thread worker's: `start`, `submit`, `poll`, `wait`,
`start_warm_up`, `close`. The child never imports the owner's Taichi fields; jobs and outcomes
cross as pickles through two pipes, in order: a feeder thread writes the jobs (the owner never
blocks on a busy child) and a reader thread collects the outcomes.

If the child dies (killed, out of memory), every job still out, and every later one, comes back
as a `JobFailed` naming its exit code, and `problem` says so (the scheduler's `status()`): the
owner drops those boxes and mapping goes on. The child ignores SIGINT and SIGHUP (the terminal
sends them to the whole process group; the owner decides how a run stops) and exits within a
fraction of a second when the owner's process is gone, in the middle of a job too
(`worker_child.die_with_parent`).
"""

from __future__ import annotations

import logging
import os
import pickle
import pickletools
import queue
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from scfusion_ti.backend.messages import Job, JobFailed, Outcome, job_stage
from scfusion_ti.backend.framing import STOP, WARM_UP, WARMED, ChannelClosed, encode, read_message, write_frame
from scfusion_ti.config import CRFConfig

log = logging.getLogger("scfusion")

_CLOSE_PIPE = object()  # owner -> its feeder thread: close the jobs pipe
# How often a blocked wait looks whether the child is still alive.
_ALIVE_CHECK_S = 0.25
# close(): how long to let the child finish the jobs already handed over before it is killed.
CLOSE_TIMEOUT_S = 120.0
# Where the scfusion_ti package was imported from: the child finds it there first.
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
_BOOTSTRAP = ("import sys; sys.path[0:1] = [{root!r}]; "
              "from scfusion_ti.backend.worker_child import main; main()")


def can_pickle(completer: object) -> str | None:
    """None if the completer (or its recipe) can be sent to a worker process; else why not."""
    try:
        data = pickle.dumps(_factory_of(completer))
    except Exception as error:  # noqa: BLE001 - any pickling failure means "use a thread"
        return f"{type(error).__name__}: {error}"
    if _names_main(data):
        return ("it is defined in the script's __main__, which a worker process does not run; define it in a "
                "module that the worker can import")
    return None


def _names_main(data: bytes) -> bool:
    """Whether a pickle refers to anything in __main__ (a class or function of the caller's script)."""
    try:
        return any(isinstance(arg, str) and (arg == "__main__" or arg.startswith("__main__ "))
                   for _, arg, _ in pickletools.genops(data))
    except Exception:  # noqa: BLE001 - not a judgement we can make: let the child try
        return False


def _factory_of(completer: object) -> Callable[[], Any] | object:
    recipe = getattr(completer, "recipe", None)
    return recipe if recipe is not None else completer


class _Ready:
    """start_warm_up's answer: `wait()` returns when the child has warmed up, or has died."""

    def __init__(self, event: threading.Event, alive: Callable[[], bool]) -> None:
        self._event = event
        self._alive = alive

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._event.wait(_ALIVE_CHECK_S):
            if not self._alive() or (deadline is not None and time.monotonic() >= deadline):
                return self._event.is_set()
        return True

    def is_set(self) -> bool:
        return self._event.is_set()


class ProcessCompletionWorker:
    """The completion worker as a child process; the same interface as `CompletionWorker`.

    completer: a `Completer` with a `recipe` (rebuilt in the child), or any completer that pickles
    (tests' fakes at module level). torch_threads, niceness and sched_idle apply to the whole child."""

    def __init__(self, completer: object, crf_config: CRFConfig, label_weight_max: float, submap_size: int,
                 torch_threads: int = 1, niceness: int = 0, device: str = "cpu", sched_idle: bool = False) -> None:
        self._payload = pickle.dumps(
            (_factory_of(completer), crf_config, float(label_weight_max), int(submap_size), int(torch_threads),
             int(niceness), device, bool(sched_idle)),
            protocol=pickle.HIGHEST_PROTOCOL,
        )
        self._process: subprocess.Popen | None = None
        self._outbox: queue.Queue = queue.Queue()  # to the feeder thread, in order; the setup first
        self._outbox.put({"sys_path": [entry for entry in sys.path if isinstance(entry, str)],
                          "payload": self._payload})
        self._outcomes: queue.Queue = queue.Queue()  # from the reader thread, in order
        self._warmed = threading.Event()
        self._reader: threading.Thread | None = None
        self._pending: deque[Job] = deque()  # handed over, no outcome yet, in order
        self._failed: deque[JobFailed] = deque()  # outcomes made here because the child is gone
        self._closed = False
        self._stop_sent = False
        self._death: str | None = None  # close(): how the child had ended before it was closed, if it had

    capacity = 1  # network jobs that may be out at once (the scheduler reads it)

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return not self._closed and self._exit_code() is None

    @property
    def problem(self) -> str | None:
        """Why this worker can complete nothing more (its process exited without being closed), or
        None; after close(), how it had ended before, if it had."""
        if self._closed:
            return self._death
        code = self._exit_code()
        return None if code is None else f"the completion worker process exited (code {code})"

    def start(self) -> None:
        if not sys.executable:
            raise RuntimeError("no Python executable to start a completion worker process with (sys.executable "
                               "is empty); use pipeline.worker=thread")
        jobs_read, jobs_write = os.pipe()
        outcomes_read, outcomes_write = os.pipe()
        # The kernel's parent-death signal follows the thread that started the child: ask for it only
        # from the main thread, which lives as long as the process (worker_child.die_with_parent).
        death_signal = int(threading.current_thread() is threading.main_thread())
        command = [sys.executable, "-c", _BOOTSTRAP.format(root=_PACKAGE_ROOT), str(jobs_read), str(outcomes_write),
                   str(os.getpid()), str(death_signal)]
        try:
            self._process = subprocess.Popen(command, stdin=subprocess.DEVNULL, pass_fds=(jobs_read, outcomes_write),
                                             env=_child_environment())
        except BaseException:
            os.close(jobs_write)
            os.close(outcomes_read)
            raise
        finally:
            os.close(jobs_read)
            os.close(outcomes_write)
        to_child = os.fdopen(jobs_write, "wb")
        from_child = os.fdopen(outcomes_read, "rb")
        threading.Thread(target=self._feed, args=(to_child,), name="completion-worker-feeder", daemon=True).start()
        self._reader = threading.Thread(target=self._read, args=(from_child,), name="completion-worker-reader",
                                        daemon=True)
        self._reader.start()
        # Garbage-collected or left open at interpreter exit: the child goes too.
        weakref.finalize(self, _kill, self._process)

    def submit(self, job: Job) -> None:
        """Hand a job over. The arrays are pickled by the feeder thread after this returns: as with
        the thread worker, the owner must not refill a NetworkJob's input before its outcome."""
        if not self.alive:
            self._failed.append(self._died(job))
            return
        self._pending.append(job)
        self._outbox.put(job)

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
        self._outbox.put(WARM_UP)
        return _Ready(self._warmed, lambda: self._exit_code() is None)

    def close(self) -> None:
        """Stop after the jobs already submitted (killed after CLOSE_TIMEOUT_S); outcomes not read
        are discarded."""
        if self._closed:
            return
        self._death = self.problem
        self.stop_soon()
        self._closed = True
        process = self._process
        if process is not None:
            try:
                process.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("the completion worker process did not stop within %.0f s; killed", CLOSE_TIMEOUT_S)
                process.kill()
                process.wait()
        self._outbox.put(_CLOSE_PIPE)
        if self._reader is not None:
            self._reader.join(1.0)  # it ends at the end of the pipe, which the child's exit closed

    def stop_soon(self) -> None:
        """Ask the child to stop after the jobs already submitted, without waiting (close waits);
        a pool asks all its children first, so that they finish side by side."""
        if not self._stop_sent and self._exit_code() is None:
            self._stop_sent = True
            self._outbox.put(STOP)

    # --- the feeder and reader threads ---------------------------------------------------------
    def _feed(self, to_child: IO[bytes]) -> None:
        try:
            while (message := self._outbox.get()) is not _CLOSE_PIPE:
                try:
                    frame = encode(message)
                except Exception as error:  # noqa: BLE001 - a job that does not pickle: its outcome cannot come
                    log.error("the completion worker's job could not be sent (%s: %s); the worker process is "
                              "stopped", type(error).__name__, error)
                    _kill(self._process)  # the owner then fails every job out (_if_dead)
                    return
                try:
                    write_frame(to_child, frame)
                except (OSError, ValueError):
                    return  # the child is gone: the owner fails what is out (_if_dead)
        finally:
            try:
                to_child.close()
            except OSError:
                pass

    def _read(self, from_child: IO[bytes]) -> None:
        try:
            while True:
                message = read_message(from_child)
                if isinstance(message, str) and message == WARMED:
                    self._warmed.set()
                else:
                    self._outcomes.put(message)
        except (ChannelClosed, OSError):
            pass  # the child has exited (or the owner closed): _if_dead takes it from here
        except Exception as error:  # noqa: BLE001 - an outcome that does not unpickle: nothing more can be read
            log.error("the completion worker's outcome could not be read (%s: %s); the worker process is stopped",
                      type(error).__name__, error)
            _kill(self._process)
        finally:
            from_child.close()

    # --- the owner's bookkeeping --------------------------------------------------------------
    def _exit_code(self) -> int | None:
        """The child's exit status (negative: the signal that ended it), None while it runs or before start."""
        return None if self._process is None else self._process.poll()

    def _received(self, outcome: Outcome) -> Outcome:
        if self._pending:
            self._pending.popleft()
        return outcome

    def _if_dead(self) -> Outcome | None:
        """If the child has exited, fail every job still out (in order) and return the first."""
        if self._exit_code() is None:
            return None
        if self._reader is not None:
            self._reader.join(1.0)  # every outcome it managed to send before dying is queued then
        try:  # an outcome it managed to send before dying comes first
            return self._received(self._outcomes.get_nowait())
        except queue.Empty:
            pass
        while self._pending:
            self._failed.append(self._died(self._pending.popleft()))
        return self._failed.popleft() if self._failed else None

    def _died(self, job: Job) -> JobFailed:
        code = self._exit_code()
        why = "was closed" if self._closed and code == 0 else f"exited (code {code})"
        return JobFailed(job.ticket, job_stage(job), f"the completion worker process {why}")


def _child_environment() -> dict[str, str]:
    # The child imports Taichi's module (the CRF snapshot's class) but never runs it: no banner per worker.
    return {**os.environ, "ENABLE_TAICHI_HEADER_PRINT": "False"}


def _kill(process: subprocess.Popen | None) -> None:
    if process is not None and process.poll() is None:
        try:
            process.kill()
            process.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            pass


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

    @property
    def problem(self) -> str | None:
        """Why the pool can complete nothing more (every child has exited), or None while one can."""
        problems = [worker.problem for worker in self._workers]
        if any(problem is None for problem in problems):
            return None
        if len(set(problems)) == 1:
            return f"all {len(problems)} completion worker processes exited: {problems[0]}"
        return f"all {len(problems)} completion worker processes exited: " + "; ".join(str(p) for p in problems)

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
