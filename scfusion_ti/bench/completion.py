"""Forward time of the completion network per sub-map, behind `scfusion speed completion`.

Engines (completion/engines.py): the shipped weights run by every engine asked for, timed
round-robin (one forward of each engine per round) so that a change in the machine's load reaches
every engine alike, each against the reference, torch eager fp32, measured in the same run, with
its agreement with torch on the fixed held-out sub-maps (engines.held_out_inputs) and the verdict.

Architectures: the paper's network at its default width (what the shipped weights have been) as
the reference, and each CPU-sized arch (completion/light.py) at its default width with its batch
norms folded as the product runs it, freshly initialised (time does not depend on the weights),
timed round-robin through Completer.complete, with the FLOPs of one forward.

Widths: every width is timed in the same run as the reference, width 1.0, so the ratios compare
like with like on a busy machine; the plain module forward (fast path off) can be timed as well.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterator, Optional

import numpy as np

from scfusion_ti.completion.synthetic import blocky_submaps
from scfusion_ti.config import NetworkConfig
from scfusion_ti.errors import UserError

# torch loads only when the benchmark runs (the network's modules, in the functions below): the CLI
# imports this module at start-up.
if TYPE_CHECKING:
    from scfusion_ti.completion.engines import Agreement
    from scfusion_ti.completion.network import CompletionNet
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
        raise UserError("speed completion: --threads and --repeats >= 1, --warmup >= 0, --size even and >= 16")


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


@dataclass(frozen=True)
class EngineRow:
    """One engine's line of the table: `problem` set (and nothing else) when it could not run."""

    name: str
    problem: Optional[str] = None
    timing: Optional[ForwardTiming] = None
    first_call_s: Optional[float] = None  # the first forward: export / compile / load included
    agreement: Optional[Agreement] = None


def engines_to_time(names: Optional[list[str]]) -> list[str]:
    """torch (the reference) first, then the engines named (default: every installed one); a
    UserError for a name that is not an engine."""
    from scfusion_ti.completion import engines

    unknown = [n for n in names or [] if n not in engines.ENGINES]
    if unknown:
        raise UserError(f"speed completion: unknown engine '{unknown[0]}' (one of {', '.join(engines.ENGINES)})")
    wanted = names or engines.installed_engines()
    return [engines.REFERENCE] + [n for n in dict.fromkeys(wanted) if n != engines.REFERENCE]


def shipped_network() -> CompletionNet:
    from scfusion_ti.completion.predictor import load_completer

    return load_completer(NetworkConfig(engine="torch")).network


def time_engines(network: CompletionNet, names: list[str], size: int, threads: int, repeats: int, warmup: int,
                 inputs: Optional[list[np.ndarray]] = None) -> list[EngineRow]:
    """Each engine of `names` (the first is the reference, torch) built, checked against torch on the
    held-out sub-maps (or `inputs`) and timed round-robin on the first of them through
    Completer.complete, `repeats` rounds after `warmup` untimed ones."""
    from scfusion_ti.completion import engines
    from scfusion_ti.completion.predictor import Completer

    if inputs is None:
        inputs = engines.held_out_inputs(size, network.in_channels)
    references = engines.reference_softmaxes(network, inputs)
    full = [_full_input(x) for x in inputs]  # Completer.complete takes (2, X, Y, Z)
    rows: dict[str, EngineRow] = {}
    ready: dict[str, Completer] = {}
    for name in names:
        try:
            engine = engines.build(name, network, threads=threads)
            start = time.perf_counter()
            engine(inputs[0][None])
            first = time.perf_counter() - start
            agreement = engines.agreement(engine, inputs, references)
        except engines.EngineUnavailable as error:
            rows[name] = EngineRow(name, problem=str(error))
            continue
        except Exception as error:  # noqa: BLE001 - the table says why, in one line
            rows[name] = EngineRow(name, problem=f"{name}: failed ({engines.one_line(error)})")
            continue
        rows[name] = EngineRow(name, first_call_s=first, agreement=agreement)
        ready[name] = Completer(network, engine=engine)
    timings = dict(zip(ready, time_round_robin(list(ready.values()), full[0], repeats, warmup)))
    out = []
    for name in names:
        row = rows[name]
        if name in ready:
            row = EngineRow(name, timing=timings[name], first_call_s=row.first_call_s, agreement=row.agreement)
        out.append(row)
    return out


def time_round_robin(completers: list[Completer], submap: np.ndarray, repeats: int,
                     warmup: int) -> list[ForwardTiming]:
    """Each completer's Completer.complete on `submap`, one call of each per round, `repeats`
    timed rounds after `warmup` untimed ones (a change in the machine's load reaches all alike)."""
    for _ in range(warmup):
        for completer in completers:
            completer.complete(submap)
    wall: list[list[float]] = [[] for _ in completers]
    cpu: list[list[float]] = [[] for _ in completers]
    for _ in range(repeats):
        for index, completer in enumerate(completers):
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            completer.complete(submap)
            wall[index].append((time.perf_counter() - start_wall) * 1000)
            cpu[index].append((time.process_time() - start_cpu) * 1000)
    return [ForwardTiming(statistics.median(w), min(w), statistics.median(c)) for w, c in zip(wall, cpu)]


def _full_input(x: np.ndarray) -> np.ndarray:
    """A (2, X, Y, Z) sub-map from a network input of the `base` variant's 1 channel or the others' 2."""
    if x.shape[0] == 2:
        return x
    return np.concatenate([x, (x == 0).astype(np.float32)])


def fastest_accepted(rows: list[EngineRow]) -> Optional[EngineRow]:
    """The accepted engine with the smallest median, None if none ran."""
    timed = [r for r in rows if r.timing is not None and r.agreement is not None and r.agreement.accepted]
    return min(timed, key=lambda r: r.timing.median_ms) if timed else None


def engine_table(rows: list[EngineRow]) -> list[str]:
    """The markdown table of `time_engines`' rows; ratios against the first row (torch)."""
    reference = rows[0].timing.median_ms if rows and rows[0].timing is not None else None
    lines = ["| engine | median ms | min ms | CPU ms | vs torch | first call s | max abs softmax diff "
             "| argmax agreement | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        if row.timing is None or row.agreement is None:
            lines.append(f"| {row.name} | - | - | - | - | - | - | - | {row.problem} |")
            continue
        t, a = row.timing, row.agreement
        ratio = f"{t.median_ms / reference:.2f}" if reference else "-"
        lines.append(f"| {row.name} | {t.median_ms:.0f} | {t.min_ms:.0f} | {t.cpu_ms:.0f} | {ratio} | "
                     f"{row.first_call_s:.1f} | {a.max_abs_diff:.1e} | {100 * a.argmax_agreement:.4f} % | "
                     f"{a.verdict()} |")
    return lines


@dataclass(frozen=True)
class ArchTiming:
    arch: str
    width: float
    gflop: float  # one forward of a batch-1 box: convolutions and matmuls, 2 FLOPs per multiply-add
    parameters: int
    timing: ForwardTiming


def parse_arch_spec(spec: str) -> tuple[str, Optional[float]]:
    """`ARCH` or `ARCH:WIDTH` -> (arch, width or None for the arch's default); a UserError otherwise."""
    from scfusion_ti.completion.network import ARCHS

    name, _, width_text = spec.partition(":")
    if name not in ARCHS:
        raise UserError(f"speed completion: unknown arch '{name}' (one of {', '.join(ARCHS)})")
    if not width_text:
        return name, None
    try:
        width = float(width_text)
    except ValueError:
        width = math.nan
    if not (0 < width <= 4):
        raise UserError(f"speed completion: --arch {spec}: the width must be a number in (0, 4]")
    return name, width


def archs_to_time(names: Optional[list[str]]) -> list[str]:
    """The paper's arch (the reference) first, then the archs named, each `ARCH` or `ARCH:WIDTH`
    (default: every CPU-sized one at its default width); a UserError for a spec that is not one."""
    from scfusion_ti.completion.network import ARCHS, PAPER_ARCH

    for name in names or []:
        parse_arch_spec(name)
    wanted = names or [a for a in ARCHS if a != PAPER_ARCH]
    return [PAPER_ARCH] + [n for n in dict.fromkeys(wanted) if n != PAPER_ARCH]


def inference_network(spec: str, size: int) -> "CompletionNet":
    """A freshly initialised network of `spec` (`ARCH`: its default width, or `ARCH:WIDTH`) for boxes
    of side `size`, in the form the product runs it (batch norms folded)."""
    import torch

    from scfusion_ti.completion.light import fold_batch_norms
    from scfusion_ti.completion.network import PAPER_ARCH, build_network

    arch, width = parse_arch_spec(spec)
    torch.manual_seed(0)
    options = {"height": size} if arch == "plan2d" else {}
    network = build_network(arch, "gated", width, **options).eval()
    return network if arch == PAPER_ARCH else fold_batch_norms(network)


def forward_gflop(network: "CompletionNet", submap: np.ndarray) -> float:
    """GFLOP of one forward of `submap` (torch's FlopCounterMode; under autograd so that every
    convolution takes the path the counter sees)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    x = torch.from_numpy(np.ascontiguousarray(submap[: network.in_channels])[None])
    with torch.enable_grad(), counter:
        network(x)
    return counter.get_total_flops() / 1e9


def time_archs(names: list[str], submap: np.ndarray, repeats: int, warmup: int) -> list[ArchTiming]:
    """Each arch of `names` (the first is the reference) timed round-robin on `submap`."""
    from scfusion_ti.completion.network import count_parameters
    from scfusion_ti.completion.predictor import Completer

    networks = [inference_network(name, submap.shape[2]) for name in names]
    gflops = [forward_gflop(network, submap) for network in networks]
    timings = time_round_robin([Completer(network) for network in networks], submap, repeats, warmup)
    return [ArchTiming(network.arch, network.width, gflop, count_parameters(network), timing)
            for network, gflop, timing in zip(networks, gflops, timings)]


def arch_table(rows: list[ArchTiming]) -> list[str]:
    """The markdown table of `time_archs`' rows; speed-ups against the first row (the paper's arch)."""
    reference = rows[0].timing.median_ms
    lines = ["| arch | width | GFLOP per box | parameters | median ms | min ms | CPU ms | speed-up vs "
             f"{rows[0].arch} |", "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        t = row.timing
        lines.append(f"| {row.arch} | {row.width:g} | {row.gflop:.2f} | {row.parameters:,} | {t.median_ms:.0f} | "
                     f"{t.min_ms:.0f} | {t.cpu_ms:.0f} | {reference / t.median_ms:.2f} x |")
    return lines
