"""Forward time of the completion network per sub-map, behind `scfusion bench completion`.

Every width is timed in the same run as the reference, width 1.0, so the ratios compare like with
like on a busy machine; the plain module forward (fast path off) can be timed as well.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterator, Optional

import numpy as np

from scfusion_ti.errors import UserError

# torch loads only when the benchmark runs: the CLI imports this module at start-up.
if TYPE_CHECKING:
    from scfusion_ti.completion.predictor import Completer

DEFAULT_WIDTHS = (0.5, 0.4, 0.375, 0.3, 0.25)
REFERENCE_WIDTH = 1.0
CHANNELS = (16, 32, 64, 128)  # the network's channels per level at width 1.0


@dataclass(frozen=True)
class ForwardTiming:
    """Of the timed forwards: median and fastest wall time, median process CPU time, in ms."""

    median_ms: float
    min_ms: float
    cpu_ms: float


@dataclass(frozen=True)
class WidthTiming:
    width: float
    channels: tuple[int, ...]  # per level at this width
    parameters: int
    timing: ForwardTiming


def check_settings(threads: int, repeats: int, warmup: int, size: int) -> None:
    """A UserError unless the settings can be timed."""
    if threads < 1 or repeats < 1 or warmup < 0 or size < 16 or size % 2:
        raise UserError("bench completion: --threads and --repeats >= 1, --warmup >= 0, --size even and >= 16")


def set_torch_threads(threads: int) -> tuple[str, int]:
    """torch's intra-op threads set to `threads`; returns (torch's version, the threads in effect)."""
    import torch

    torch.set_num_threads(threads)
    return torch.__version__, torch.get_num_threads()


def widths_to_time(widths: Optional[list[float]]) -> list[float]:
    """The reference width first, then the given widths (default: DEFAULT_WIDTHS) other than it."""
    return [REFERENCE_WIDTH] + [w for w in (widths or DEFAULT_WIDTHS) if w != REFERENCE_WIDTH]


def sample_submap(size: int) -> np.ndarray:
    """The network input of one synthetic blocky sub-map of side `size` (seed 0)."""
    from scfusion_ti.completion.synthetic import blocky_submaps

    return blocky_submaps(1, size, seed=0).network_input(0)


def time_forward(completer: Completer, submap: np.ndarray, repeats: int, warmup: int) -> ForwardTiming:
    """Completer.complete timed `repeats` times after `warmup` untimed calls."""
    for _ in range(warmup):
        completer.complete(submap)
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        completer.complete(submap)
        wall.append((time.perf_counter() - start_wall) * 1000)
        cpu.append((time.process_time() - start_cpu) * 1000)
    return ForwardTiming(statistics.median(wall), min(wall), statistics.median(cpu))


def time_widths(variant: str, widths: list[float], submap: np.ndarray, repeats: int,
                warmup: int) -> Iterator[WidthTiming]:
    """One freshly initialised network per width (torch seeded once, first), timed as each is built."""
    import torch

    from scfusion_ti.completion.network import CompletionNet, count_parameters, scaled
    from scfusion_ti.completion.predictor import Completer

    torch.manual_seed(0)
    for width in widths:
        net = CompletionNet(variant, width)
        timing = time_forward(Completer(net), submap, repeats, warmup)
        yield WidthTiming(width, tuple(scaled(c, width) for c in CHANNELS), count_parameters(net), timing)


def time_plain(variant: str, submap: np.ndarray, repeats: int, warmup: int) -> ForwardTiming:
    """Width 1.0 with the fast inference path off (the plain modules), which is restored afterwards."""
    from scfusion_ti.completion.layers import set_fast_inference
    from scfusion_ti.completion.network import CompletionNet
    from scfusion_ti.completion.predictor import Completer

    set_fast_inference(False)
    try:
        return time_forward(Completer(CompletionNet(variant, REFERENCE_WIDTH)), submap, repeats, warmup)
    finally:
        set_fast_inference(True)


def widest_within(timings: list[WidthTiming], budget_ms: float) -> Optional[tuple[float, float]]:
    """(width, median ms) of the widest timed width whose median is within the budget, None if none is."""
    # Widths as printed (%g), so that the answer names a row of the table.
    within = [(float(f"{t.width:g}"), t.timing.median_ms) for t in timings if t.timing.median_ms <= budget_ms]
    return max(within) if within else None
