"""Where independent tasks run (`--executor local|ray`): a pool on this machine, or Ray tasks on a
cluster. `map_unordered` hands back each task's result as it finishes, with the task's index, so a
caller decides the order it writes things in (gen-data writes rooms in seed order whatever finished
first) and can keep every finished result at once (resuming).

With Ray the driver (the process that calls `map_unordered`) receives the results and writes every
output itself, so workers need no shared filesystem. Ray is an optional extra, imported only here
and only when asked for. Base layer: nothing from the rest of the package but errors.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import uuid
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence, TypeVar

from scfusion_ti.errors import UserError
from scfusion_ti.limits import check_workers

if TYPE_CHECKING:
    from types import ModuleType

EXECUTORS = ("local", "ray")
RAY_MISSING = "Ray is not installed: pip install 'scfusion-ti[ray]'"
# How long a --ray-address gets to accept a TCP connection: ray.init itself retries an address
# that does not answer for minutes before it gives up.
CONNECT_TIMEOUT_S = 3.0

Item = TypeVar("Item")
Result = TypeVar("Result")


@dataclass(frozen=True)
class Executor:
    """kind: local or ray. workers: the local pool's size, or the CPUs of the Ray instance started
    when no ray_address is given (a running cluster brings its own). ray_address: a running
    cluster's address (`ray start --head` prints it; "auto": the one started on this machine)."""

    kind: str = "local"
    workers: int = 1
    ray_address: str | None = None


def make_executor(kind: str, workers: int, ray_address: str | None = None) -> Executor:
    """The executor of the command-line options, or a one-line UserError before any work starts (an
    unknown kind, Ray not installed, nothing listening at the address)."""
    if kind not in EXECUTORS:
        raise UserError(f"--executor: unknown '{kind}' (expected {' or '.join(EXECUTORS)})")
    if workers < 1:
        raise UserError(f"--workers must be at least 1 (got {workers})")
    if ray_address is None:  # processes here, or a Ray instance started here with --workers CPUs
        check_workers(workers, "--workers")
    if ray_address is not None and kind != "ray":
        raise UserError("--ray-address needs --executor ray")
    if kind == "ray":
        import_ray()
    if ray_address is not None:
        _check_reachable(ray_address)
    return Executor(kind, workers, ray_address)


@dataclass(frozen=True)
class WorkerSetup:
    """What each worker process runs once, before its first task (Taichi, a renderer): a module-level
    function and picklable arguments, so that spawned and Ray workers can receive it."""

    function: Callable[..., None]
    args: tuple[Any, ...] = field(default_factory=tuple)


def map_unordered(task: Callable[[Item], Result], items: Sequence[Item], executor: Executor, *,
                  setup: WorkerSetup | None = None, threads: bool = False,
                  max_in_flight: int | None = None) -> Iterator[tuple[int, Result]]:
    """(index into items, task(item)) for every item, in the order the tasks finish.

    Local: `executor.workers` spawned processes (each runs `setup` first), or threads with
    threads=True (for tasks that start their own processes; no setup then). Ray: one Ray task per
    item with one CPU each, `setup` once per Ray worker process. max_in_flight (threads and Ray)
    bounds how many run at once; None: all the workers or all the cluster fits. `task` and
    `setup.function` must be module-level functions (or partials of them) so that workers can
    import them. A caller that may stop early closes the iterator (contextlib.closing): that stops
    the pool or cancels the Ray tasks still running."""
    if not items:  # nothing to start a pool or join a cluster for
        return
    if executor.kind == "ray":
        yield from _ray_map(task, items, executor, setup, max_in_flight)
    elif threads:
        assert setup is None, "thread workers share this process: nothing to set up per worker"
        yield from _thread_map(task, items, min(executor.workers, max_in_flight or executor.workers))
    else:
        yield from _process_map(task, items, executor.workers, setup)


def import_ray() -> "ModuleType":
    """The ray module, or the one-line UserError that says how to install it."""
    try:
        import ray  # optional (the ray extra): imported only when --executor ray asks for it
    except ImportError:
        raise UserError(RAY_MISSING) from None
    return ray


# --- local ------------------------------------------------------------------------------------


def _call_indexed(task: Callable[[Item], Result], job: tuple[int, Item]) -> tuple[int, Result]:
    index, item = job
    return index, task(item)


def _process_map(task: Callable[[Item], Result], items: Sequence[Item], workers: int,
                 setup: WorkerSetup | None) -> Iterator[tuple[int, Result]]:
    # spawn, not fork: a forked child would inherit this process's Taichi and OpenGL state.
    context = multiprocessing.get_context("spawn")
    initializer, initargs = (setup.function, setup.args) if setup is not None else (None, ())
    with context.Pool(min(workers, len(items)), initializer=initializer, initargs=initargs) as pool:
        yield from pool.imap_unordered(partial(_call_indexed, task), enumerate(items), chunksize=1)


def _thread_map(task: Callable[[Item], Result], items: Sequence[Item],
                workers: int) -> Iterator[tuple[int, Result]]:
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: set[Future] = {pool.submit(_call_indexed, task, job) for job in enumerate(items)}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield future.result()
        finally:
            for future in pending:  # the caller stopped early: start nothing more
                future.cancel()


# --- Ray --------------------------------------------------------------------------------------

# Per Ray worker process: the setups it has run (one token per map_unordered call).
_setups_done: set[str] = set()


def _ray_task(task: Callable[[Item], Result], setup: WorkerSetup | None, token: str, index: int,
              item: Item) -> tuple[int, Result]:
    """What a Ray worker runs for one item: the call's setup the first time this process sees the call."""
    if setup is not None and token not in _setups_done:
        setup.function(*setup.args)
        _setups_done.add(token)
    return index, task(item)


def _ray_map(task: Callable[[Item], Result], items: Sequence[Item], executor: Executor,
             setup: WorkerSetup | None, max_in_flight: int | None) -> Iterator[tuple[int, Result]]:
    ray = import_ray()
    started = _join_or_start(ray, executor)
    in_flight: list[Any] = []
    try:
        # The workers render through the driver's OpenGL platform, as spawned local workers do by
        # inheriting its environment (a cluster's workers have the environment of `ray start`).
        env = {"PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
        remote = ray.remote(_ray_task).options(num_cpus=1, runtime_env={"env_vars": env})
        # Put once, pass by reference: a task's arguments would otherwise be copied into every call.
        task_ref, setup_ref, token = ray.put(task), ray.put(setup), uuid.uuid4().hex
        queue = iter(enumerate(items))
        _submit(remote, queue, in_flight, max_in_flight or len(items), task_ref, setup_ref, token)
        while in_flight:
            (ready,), _ = ray.wait(in_flight, num_returns=1)
            in_flight.remove(ready)
            yield _ray_result(ray, ready)
            _submit(remote, queue, in_flight, max_in_flight or len(items), task_ref, setup_ref, token)
    finally:
        for ref in in_flight:  # the caller stopped early (an error, ^C): a running cluster stops them too
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def _submit(remote: Any, queue: Iterator[tuple[int, Any]], in_flight: list[Any], limit: int,
            task_ref: Any, setup_ref: Any, token: str) -> None:
    while len(in_flight) < limit:
        job = next(queue, None)
        if job is None:
            return
        in_flight.append(remote.remote(task_ref, setup_ref, token, *job))


def _ray_result(ray: "ModuleType", ref: Any) -> Any:
    """A task's result; a UserError raised in a worker comes back as itself (one line), not wrapped."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as error:
        if isinstance(error.cause, UserError):
            raise error.cause from None
        raise


def _join_or_start(ray: "ModuleType", executor: Executor) -> bool:
    """Connect this process to Ray; True when this call started it (and so shuts it down after).
    An instance the caller started already (ray.init before us) is used as it is."""
    if ray.is_initialized():
        return False
    if executor.ray_address is None:
        ray.init(num_cpus=executor.workers, include_dashboard=False)
        return True
    try:
        ray.init(address=executor.ray_address)
    except (ConnectionError, RuntimeError, ValueError) as error:
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        # Ray 2.60's `ray start` turns token authentication on, and a driver that joins it by
        # address sends no token unless told to: the most likely cause after a reachable address.
        raise UserError(f"--ray-address {executor.ray_address}: cannot join the Ray cluster ({first_line}); "
                        "if it uses token authentication, set RAY_AUTH_MODE=token and its token (`ray get-auth-token` "
                        "on the head) in RAY_AUTH_TOKEN") from None
    return True


def _check_reachable(address: str) -> None:
    """A UserError at once when nothing listens at host:port ("auto" is left to Ray, which finds a
    cluster started on this machine or says there is none)."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"--ray-address: expected HOST:PORT (as `ray start --head` prints) or auto, got '{address}'")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise UserError(f"--ray-address {address}: no Ray cluster answers there ({reason}); "
                        "start one with `ray start --head`") from None
