"""Training on several processes or machines: the process group and its few collectives.

`torchrun` starts one process per device and tells each its place through the environment
(WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR, MASTER_PORT). With WORLD_SIZE > 1, `train_model` joins
the group: gloo for CPU tensors and, where CUDA is available, nccl for CUDA tensors (one group
"cpu:gloo,cuda:nccl" serves both, so the backend need not be known before a resumed run's device is).

A step's global batch stays what the options say: `accumulation` micro-batches of `batch_size`
crops. Every rank draws all of them from the same seeded sampler (so the sampler's state is the same
everywhere and resumes from one saved copy) and trains on its contiguous share of the micro-batches.
The split is by micro-batch, not by crop, because the NLL's class weights are computed per
micro-batch: whole micro-batches keep the loss exactly the one-process loss, with no extra traffic.
Each rank scales its micro-batches by 1 / (global micro-batch count) and the gradients are summed
over the ranks once per step, after the last micro-batch: the one-process gradient, up to the
order of the floating-point additions. That is DistributedDataParallel's arithmetic with
`no_sync` on all but the last micro-batch, written out because the `full` variant's discriminator
runs three times per micro-batch with its parameters frozen for one of them, which DDP's reducer
does not allow, and its optimiser is a second one.
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, TypeVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from scfusion_ti.errors import UserError

T = TypeVar("T")


@dataclass(frozen=True)
class Group:
    """This process's place among the training processes (a single process: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0  # the rank on this machine: which GPU it uses

    @property
    def is_main(self) -> bool:
        """Rank 0 alone writes checkpoints, logs and validation results."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1


SINGLE = Group()


def _env_int(environ: Mapping[str, str], name: str, default: int | None = None) -> int:
    text = environ.get(name)
    if text is None and default is not None:
        return default
    try:
        return int(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise UserError(f"{name}={text!r}: expected an integer (launch several processes with torchrun)") from None


def group_from_env(environ: Mapping[str, str] | None = None) -> Group:
    """The group torchrun describes in the environment; SINGLE without WORLD_SIZE or with 1."""
    environ = os.environ if environ is None else environ
    world_size = _env_int(environ, "WORLD_SIZE", 1)
    if world_size < 1:
        raise UserError(f"WORLD_SIZE={world_size}: expected at least 1")
    if world_size == 1:
        return SINGLE
    rank, local_rank = _env_int(environ, "RANK"), _env_int(environ, "LOCAL_RANK", 0)
    if not 0 <= rank < world_size or local_rank < 0:
        raise UserError(f"RANK={rank} / LOCAL_RANK={local_rank}: expected 0 <= RANK < WORLD_SIZE={world_size}")
    return Group(rank, world_size, local_rank)


def backend() -> str:
    """gloo for CPU tensors, plus nccl for CUDA tensors where this torch has both."""
    if torch.cuda.is_available() and dist.is_nccl_available():
        return "cpu:gloo,cuda:nccl"
    return "gloo"


def join_group(environ: Mapping[str, str] | None = None) -> Group:
    """The group the environment describes, joined (SINGLE for one process). The first call in a
    process initialises torch.distributed, later ones (or a caller's own initialisation) reuse it:
    torchrun's store cannot host a second initialisation of the default group in one process. It
    is destroyed at exit."""
    group = group_from_env(environ)
    if not group.active:
        return SINGLE
    if dist.is_initialized():
        return Group(dist.get_rank(), dist.get_world_size(), group.local_rank)
    environ = os.environ if environ is None else environ
    missing = [name for name in ("MASTER_ADDR", "MASTER_PORT") if name not in environ]
    if missing:
        raise UserError(f"WORLD_SIZE={group.world_size} but {', '.join(missing)} unset: launch with torchrun")
    if torch.cuda.is_available() and group.local_rank < torch.cuda.device_count():
        torch.cuda.set_device(group.local_rank)  # "cuda" then means this rank's GPU
    dist.init_process_group(backend(), rank=group.rank, world_size=group.world_size)
    atexit.register(_leave)
    return group


def _leave() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def check_device(device: str, group: Group) -> None:
    """Each rank on a machine needs a GPU of its own: nccl refuses two ranks on one device."""
    if group.active and torch.device(device).type == "cuda" and group.local_rank >= torch.cuda.device_count():
        raise UserError(f"LOCAL_RANK {group.local_rank}: this machine has {torch.cuda.device_count()} CUDA "
                        "device(s); start at most that many processes per machine (--nproc-per-node)")


def share(count: int, group: Group, what: str = "--accumulation") -> range:
    """This rank's contiguous slice of `count` items (micro-batches); the slices of all ranks are
    disjoint and cover range(count). An uneven split is refused: it would change the loss's weights."""
    if count < 1 or count % group.world_size:
        raise UserError(f"{what} {count}: the micro-batches of a step must split evenly over "
                        f"{group.world_size} processes (give a multiple of {group.world_size})")
    size = count // group.world_size
    return range(group.rank * size, (group.rank + 1) * size)


def sum_gradients(modules: Iterable[nn.Module], group: Group) -> None:
    """Replace every gradient by its sum over the ranks (one flat all-reduce per device and dtype)."""
    if not group.active:
        return
    grads = [p.grad for module in modules for p in module.parameters() if p.grad is not None]
    buckets: dict[tuple[torch.device, torch.dtype], list[torch.Tensor]] = {}
    for grad in grads:
        buckets.setdefault((grad.device, grad.dtype), []).append(grad)
    for bucket in buckets.values():
        flat = torch.cat([g.reshape(-1) for g in bucket])
        dist.all_reduce(flat)
        offset = 0
        for grad in bucket:
            grad.copy_(flat[offset: offset + grad.numel()].view_as(grad))
            offset += grad.numel()


def sum_values(values: np.ndarray, group: Group) -> np.ndarray:
    """`values` (e.g. loss sums) summed over the ranks, in float64."""
    if not group.active:
        return values
    tensor = torch.from_numpy(np.asarray(values, np.float64).copy())
    dist.all_reduce(tensor)
    return tensor.numpy()


def broadcast_modules(modules: Iterable[nn.Module], group: Group) -> None:
    """Rank 0's parameters and buffers everywhere, so every rank starts from the same weights."""
    if not group.active:
        return
    for module in modules:
        for tensor in (*module.parameters(), *module.buffers()):
            dist.broadcast(tensor.data, src=0)


def from_main(value: Any, group: Group) -> Any:
    """Rank 0's `value` (any picklable object) on every rank."""
    if not group.active:
        return value
    box = [value if group.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def on_main(function: Callable[[], T], group: Group) -> T:
    """`function()` run on rank 0 alone, its result on every rank. A UserError it raises is raised
    on every rank, which would otherwise die of the broken connection with a traceback."""
    if not group.active:
        return function()
    outcome: tuple[Any, str | None] = (None, None)
    if group.is_main:
        try:
            outcome = (function(), None)
        except UserError as error:
            outcome = (None, str(error))
    value, message = from_main(outcome, group)
    if message is not None:
        raise UserError(message)
    return value


def check_same(value: Any, group: Group, what: str) -> None:
    """Refuse to train when this rank's `value` differs from rank 0's (e.g. another data folder)."""
    main = from_main(value, group)
    if main != value:
        raise UserError(f"rank {group.rank}: {what} differs from rank 0's")
