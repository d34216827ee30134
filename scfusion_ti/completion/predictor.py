"""`Completer`: one sub-map in, labels and confidences out, numpy on both sides.

It runs on the completion worker thread and never touches Taichi. It does not set torch's
thread count: the caller decides (torch.set_num_threads is process-wide). The forward runs on an
inference engine (completion/engines.py): `torch`, the network's eager fast path, unless the config's
`network.engine` (`load_completer`) or the `engine` argument names another; engines with their own
thread pools take `threads`, or the calling thread's torch thread count when None.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from scfusion_ti.completion import engines
from scfusion_ti.completion.checkpoint import CheckpointInfo, load_checkpoint
from scfusion_ti.completion.light import fold_batch_norms
from scfusion_ti.completion.network import PAPER_ARCH, CompletionNet
from scfusion_ti.config import NetworkConfig
from scfusion_ti.errors import UserError

# The weights that ship with the package (network.checkpoint: null).
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "weights" / "completion.pt"


@dataclass(frozen=True)
class Completion:
    labels: np.ndarray  # uint8 (X, Y, Z): argmax of the softmax
    confidence: np.ndarray  # float32 (X, Y, Z): the softmax value of that label
    softmax: np.ndarray | None = None  # float32 (12, X, Y, Z), only when asked for


def check_submap(submap: np.ndarray) -> None:
    """The input contract: (2, X, Y, Z) float32, channel 0 (occupancy) in [-1, 1], channel 1 (unknown) 0/1."""
    if not isinstance(submap, np.ndarray) or submap.dtype != np.float32:
        raise ValueError(f"sub-map must be a float32 numpy array (got {getattr(submap, 'dtype', type(submap))})")
    if submap.ndim != 4 or submap.shape[0] != 2:
        raise ValueError(f"sub-map must be (2, X, Y, Z), got {submap.shape}")
    if any(side % 2 or side == 0 for side in submap.shape[1:]):
        raise ValueError(f"sub-map sides must be even and positive, got {submap.shape[1:]}")
    if not (np.abs(submap[0]) <= 1.0).all():  # also false for NaN
        raise ValueError("occupancy channel must be finite and within [-1, 1]")
    mask = submap[1]
    if not ((mask == 0.0) | (mask == 1.0)).all():
        raise ValueError("unknown-mask channel must hold only 0 and 1")


class Completer:
    def __init__(self, network: CompletionNet, info: CheckpointInfo | None = None,
                 engine: str | engines.Engine = engines.REFERENCE, threads: int | None = None) -> None:
        self.network = network.eval()
        self.info = info
        self.engine = engines.build(engine, self.network, threads=threads) if isinstance(engine, str) else engine
        # How to build this completer again elsewhere (a worker process: backend/worker_process.py);
        # load_completer sets it, None: this object itself must be sent.
        self.recipe: Callable[[], Completer] | None = None

    @classmethod
    def from_checkpoint(cls, path: Path | str, variant: str | None = None, width: float | None = None,
                        engine: str = engines.REFERENCE, threads: int | None = None,
                        arch: str | None = None) -> "Completer":
        loaded = load_checkpoint(path, variant=variant, width=width, arch=arch)
        network = loaded.network
        if network.arch != PAPER_ARCH:  # a loaded network only infers: one conv where conv + norm were
            network = fold_batch_norms(network.eval())
        return cls(network, loaded.info, engine=engine, threads=threads)

    @property
    def engine_name(self) -> str:
        """The engine that runs the forward (what `auto` resolved to; torch after a fallback)."""
        return self.engine.name

    @property
    def arch(self) -> str:
        return self.network.arch

    @property
    def variant(self) -> str:
        return self.network.variant

    @property
    def width(self) -> float:
        return self.network.width

    def softmax(self, submap: np.ndarray) -> torch.Tensor:
        """The (12, X, Y, Z) softmax as a float32 tensor (for callers that reduce it themselves)."""
        check_submap(submap)
        # The `base` variant sees occupancy only.
        x = np.ascontiguousarray(submap[: self.network.in_channels])[None]
        return torch.from_numpy(self.engine(x))

    def complete(self, submap: np.ndarray, with_softmax: bool = False) -> Completion:
        probabilities = self.softmax(submap)
        confidence, labels = probabilities.max(dim=0)
        return Completion(
            labels=labels.to(torch.uint8).numpy(),
            confidence=confidence.numpy().astype(np.float32, copy=False),
            softmax=probabilities.numpy() if with_softmax else None,
        )


def check_device(device: str) -> None:
    """A UserError unless torch can run on `device` here (pipeline.device)."""
    if device == "cpu":
        return
    if device != "cuda":
        raise UserError(f"config: pipeline.device: unknown device '{device}' (expected cpu or cuda)")
    if not torch.cuda.is_available():
        raise UserError(f"config: pipeline.device=cuda, but torch {torch.__version__} sees no CUDA device here "
                        "(a CPU build of torch, or no GPU); use pipeline.device=cpu")


def load_completer(network: NetworkConfig, threads: int | None = None, device: str = "cpu") -> Completer:
    """The Completer the config asks for: `network.checkpoint`, or the shipped weights, run by
    `network.engine` (auto: see engines.AUTO_PREFERENCE).

    A checkpoint records its own architecture: `network.arch`, `network.variant` and `network.width`
    left null take the checkpoint's; a value (--set, --config) must match it, or it is a UserError naming
    both. An engine that is not installed or cannot be built is a one-line UserError (auto falls
    back to torch instead). device (pipeline.device): where the network runs, checked first."""
    path = Path(network.checkpoint) if network.checkpoint else SHIPPED_CHECKPOINT
    if network.checkpoint is None and not path.is_file():
        raise UserError(f"{path}: no shipped completion weights; set network.checkpoint=FILE")
    check_device(device)
    completer = Completer.from_checkpoint(path, variant=network.variant, width=network.width, engine=network.engine,
                                          threads=threads, arch=network.arch)
    if device != "cpu":
        if completer.engine_name != engines.REFERENCE:
            raise UserError(f"config: pipeline.device={device} needs network.engine=torch "
                            f"({completer.engine_name} runs on the CPU only)")
        completer.network.to(device)
    completer.recipe = functools.partial(load_completer, network, threads, device)
    return completer
