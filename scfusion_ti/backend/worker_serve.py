"""The completion worker process's work, once it is set up: build the completer from the owner's
pickled setup, then answer jobs with the thread worker's own job code (`CompletionWorker.run_job`)
until the owner says stop or closes the pipe.

`worker_child.main` imports this module only after the owner's first message has set `sys.path`
(the child stays standard-library-only until then); the owner's side is `worker_process.py`, and
the framing and the control messages both sides share are `framing.py`'s.
"""

from __future__ import annotations

import pickle
from typing import IO

import torch

from scfusion_ti.backend.messages import JobFailed, job_stage
from scfusion_ti.backend.worker import CompletionWorker, lower_this_threads_priority
from scfusion_ti.backend.framing import STOP, WARM_UP, WARMED, ChannelClosed, read_message, write_message


def serve_child(jobs: IO[bytes], outcomes: IO[bytes], payload: bytes) -> None:
    """Build the completer from `payload` (ProcessCompletionWorker's pickled setup), then answer
    jobs until told to stop or until the owner closes the pipe."""
    worker: CompletionWorker | None = None
    problem = ""
    try:
        factory, crf_config, label_weight_max, submap_size, torch_threads, niceness, device, sched_idle = \
            pickle.loads(payload)
    except Exception as error:  # noqa: BLE001 - every job then fails with this line
        problem = _load_problem(error)
    else:
        lower_this_threads_priority(niceness, sched_idle)
        if torch_threads > 0:
            torch.set_num_threads(torch_threads)
        try:
            completer = factory() if callable(factory) and not hasattr(factory, "complete") else factory
            worker = CompletionWorker(completer, crf_config, label_weight_max, submap_size, device=device)
        except Exception as error:  # noqa: BLE001 - every job then fails with this line
            problem = _load_problem(error)
    try:
        while True:
            try:
                job = read_message(jobs)
            except ChannelClosed:
                return  # the owner closed the pipe (or is gone)
            if job is STOP:
                return
            if isinstance(job, str) and job == WARM_UP:
                if worker is not None:
                    worker.warm_up_here()
                write_message(outcomes, WARMED)
            elif worker is None:
                write_message(outcomes, JobFailed(job.ticket, job_stage(job), problem))
            else:
                write_message(outcomes, worker.run_job(job))
    except (BrokenPipeError, ConnectionError):
        return  # the owner is gone


def _load_problem(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return (f"the completion worker process could not load its network: {type(error).__name__}: "
            f"{text[0] if text else ''}")
