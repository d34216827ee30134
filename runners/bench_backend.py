"""`scfusion bench backend`: per-box timings of the back-end's map operations (issue 5 targets).

Each operation is a `BackendCase`: a call timed per 64^3 box, a target, and a reference
measured in the same run, so the printed ratio does not depend on how loaded the machine is.
To add an operation (extraction, fusion), write a function `Config -> list[BackendCase]` and
append it to `CASE_BUILDERS`.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
import typer

from runners.options import ConfigFile, SetOverrides, resolve_config
from scfusion_ti.config import Config
from scfusion_ti.labels import CHAIR, FLOOR, FURNITURE, NUM_SEMANTIC, OBJECTS, SOFA, TABLE, WALL

# torch and what needs it are imported inside the functions: the CLI registers this command at
# start-up, and importing torch there would slow down every other subcommand.
if TYPE_CHECKING:
    import torch

    from scfusion_ti.crf import GaussianFilter


@dataclass(frozen=True)
class BackendCase:
    name: str
    run: Callable[[], object]
    target_ms: float | None
    reference_name: str
    reference: Callable[[], object]
    note: str = ""  # one line printed under the table, e.g. how far the two agree


CaseBuilder = Callable[[Config, np.random.Generator], list[BackendCase]]


def median_ms(call: Callable[[], object], runs: int, warm_up: bool = True) -> float:
    if warm_up:  # first-call allocations and lazy initialisation are not per-box costs
        call()
    samples = []
    for _ in range(runs):
        start = time.perf_counter()
        call()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


# --- CRF -------------------------------------------------------------------------------------

SCENE_LABELS = np.array([FLOOR, WALL, CHAIR, SOFA, TABLE, FURNITURE, OBJECTS], np.uint8)


def synthetic_fused_box(
    size: int, occupancy: float, noise: float, w_max: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels, label weights and occupied mask of a room corner after fusion: floor, two walls,
    furniture boxes until `occupancy` of the box is occupied, `noise` of the labels wrong
    (drawn from the scene's labels, as a network confuses them), weights uniform in [0, w_max]."""
    labels = np.zeros((size, size, size), np.uint8)
    thickness = max(1, size // 16)
    labels[:, :thickness, :] = FLOOR
    labels[:thickness, :, :] = WALL
    labels[:, :, :thickness] = WALL
    furniture = SCENE_LABELS[2:]
    while np.mean(labels != 0) < occupancy:
        extent = rng.integers(size // 8, size // 3, size=3)
        corner = rng.integers(thickness, size - extent, size=3)
        corner[1] = thickness  # furniture stands on the floor
        box = tuple(slice(c, c + e) for c, e in zip(corner, extent))
        labels[box] = rng.choice(furniture)
    occupied = labels != 0
    wrong = occupied & (rng.random(labels.shape) < noise)
    labels[wrong] = rng.choice(SCENE_LABELS, size=int(wrong.sum()))
    weight = rng.uniform(0.0, w_max, size=labels.shape).astype(np.float32)
    return labels, weight, occupied


def dense_conv3d_filter(
    shape: tuple[int, int, int, int], sigma: float, radius: int, device: torch.device, dtype: torch.dtype
) -> GaussianFilter:
    """The reference: the same truncated Gaussian as one (2r+1)^3 conv3d kernel, not three 1-D passes."""
    import torch
    import torch.nn.functional as F

    offsets = torch.arange(-radius, radius + 1, device=device, dtype=torch.float64)
    taps = torch.exp(-offsets * offsets / (2.0 * sigma * sigma))
    kernel = (taps[:, None, None] * taps[None, :, None] * taps[None, None, :]).to(dtype)
    kernel = kernel.view(1, 1, *kernel.shape)

    def apply(values: torch.Tensor) -> torch.Tensor:
        return F.conv3d(values.unsqueeze(1), kernel, padding=radius).squeeze(1)

    return apply


def crf_cases(config: Config, rng: np.random.Generator, occupancy: float = 0.25) -> list[BackendCase]:
    from scfusion_ti.crf import regularize

    w_max = config.fusion.label_weight_max
    labels, weight, occupied = synthetic_fused_box(config.submap.size, occupancy, 0.2, w_max, rng)
    channels = len(np.unique(labels[occupied])) + 1  # the present labels plus the shared absent one

    def ours(share: bool = True, return_marginals: bool = False):
        return regularize(labels, weight, occupied, config.crf, w_max,
                          share_absent_labels=share, return_marginals=return_marginals)

    def reference(share: bool = True, return_marginals: bool = False):
        return regularize(labels, weight, occupied, config.crf, w_max, share_absent_labels=share,
                          return_marginals=return_marginals, filter_factory=dense_conv3d_filter)

    # The ratio is only meaningful if both compute the same CRF; check once, untimed.
    difference = np.abs(ours(return_marginals=True).marginals - reference(return_marginals=True).marginals).max()
    reference_name = "same, one 13^3 conv3d"
    note = (f"crf: {occupied.mean():.0%} of the box occupied, {channels} of {NUM_SEMANTIC} label channels "
            f"(absent labels share one); max |Q - Q_reference| = {difference:.1e}")
    return [
        BackendCase(f"crf, {channels} channels", ours, 100.0, reference_name, reference, note),
        BackendCase(f"crf, all {NUM_SEMANTIC} channels", lambda: ours(share=False), 100.0, reference_name,
                    lambda: reference(share=False)),
    ]


CASE_BUILDERS: list[CaseBuilder] = [crf_cases]


# --- command ---------------------------------------------------------------------------------


def _parse_threads(text: str) -> list[int]:
    try:
        threads = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated integers (got '{text}')") from None
    if not threads or min(threads) < 1:
        raise typer.BadParameter(f"thread counts must be >= 1 (got '{text}')")
    return threads


def _print_table(threads: int, rows: list[tuple[BackendCase, float, float]]) -> None:
    typer.echo(f"torch threads {threads}")
    typer.echo(f"  {'case':<24} {'ms':>8} {'target':>8}  {'reference':<24} {'ref ms':>9} {'ratio':>7}")
    for case, ms, reference_ms in rows:
        target = f"{case.target_ms:g}" if case.target_ms is not None else "-"
        typer.echo(f"  {case.name:<24} {ms:8.1f} {target:>8}  {case.reference_name:<24} "
                   f"{reference_ms:9.1f} {reference_ms / ms:6.1f}x")


def backend(
    runs: int = typer.Option(7, min=1, help="Timed runs per case (the median is printed)."),
    reference_runs: int = typer.Option(3, min=1, help="Timed runs per reference (slow)."),
    threads: str = typer.Option("1,2", help="Comma-separated torch thread counts to measure."),
    seed: int = typer.Option(0, help="Seed of the synthetic boxes."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Time the back-end operations per sub-map box against references measured in the same run.

    Example: scfusion bench backend --threads 1 --runs 9
    """
    import torch

    config = resolve_config(config_file, overrides)
    thread_counts = _parse_threads(threads)
    cases = [case for build in CASE_BUILDERS for case in build(config, np.random.default_rng(seed))]
    typer.echo(f"bench backend: per {config.submap.size}^3 box, median of {runs} runs "
               f"(references: {reference_runs}); targets in ms on this CPU")
    previous_threads = torch.get_num_threads()
    try:
        for count in thread_counts:
            torch.set_num_threads(count)
            rows = [(case, median_ms(case.run, runs), median_ms(case.reference, reference_runs, warm_up=False)) for case in cases]
            _print_table(torch.get_num_threads(), rows)
    finally:
        torch.set_num_threads(previous_threads)
    for case in cases:
        if case.note:
            typer.echo(case.note)


def register(bench_app: typer.Typer) -> None:
    bench_app.command("backend")(backend)
