"""`scfusion bench completion`: forward time of the completion network per 64^3 sub-map.

Every width is timed in the same run as the reference, width 1.0, so the printed ratios compare
like with like on a busy machine; the plain module forward (fast path off) is timed as well.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Optional

import typer

DEFAULT_WIDTHS = (0.5, 0.4, 0.375, 0.3, 0.25)


def _time_forward(completer, submap, repeats: int, warmup: int) -> tuple[float, float, float]:
    """(median wall ms, min wall ms, median process-CPU ms) of Completer.complete."""
    for _ in range(warmup):
        completer.complete(submap)
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        completer.complete(submap)
        wall.append((time.perf_counter() - start_wall) * 1000)
        cpu.append((time.process_time() - start_cpu) * 1000)
    return statistics.median(wall), min(wall), statistics.median(cpu)


def completion(
    width: Optional[list[float]] = typer.Option(
        None, "--width", help="Width to time besides the 1.0 reference (repeatable; default: a sweep)."
    ),
    threads: int = typer.Option(2, "--threads", help="torch intra-op threads."),
    variant: str = typer.Option("gated", "--variant", help="base | gated | full (full = gated at inference)."),
    size: int = typer.Option(64, "--size", help="Sub-map side in voxels."),
    repeats: int = typer.Option(5, "--repeats", help="Timed forwards per width (the median is reported)."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed forwards first."),
    budget_ms: float = typer.Option(300.0, "--budget-ms", help="Report the widest width within this time."),
    plain: bool = typer.Option(True, "--plain/--no-plain", help="Also time width 1.0 with the fast path off."),
) -> None:
    """Forward ms per sub-map (median of --repeats after --warmup) for widths against width 1.0.

    Example: scfusion bench completion --threads 2 --width 0.4 --width 0.375
    """
    import torch

    from scfusion_ti.completion.layers import set_fast_inference
    from scfusion_ti.completion.network import CompletionNet, count_parameters, scaled
    from scfusion_ti.completion.predictor import Completer
    from scfusion_ti.completion.synthetic import blocky_submaps
    from scfusion_ti.errors import UserError

    if threads < 1 or repeats < 1 or warmup < 0 or size < 16 or size % 2:
        raise UserError("bench completion: --threads and --repeats >= 1, --warmup >= 0, --size even and >= 16")
    torch.set_num_threads(threads)
    widths = [1.0] + [w for w in (width or DEFAULT_WIDTHS) if w != 1.0]
    submap = blocky_submaps(1, size, seed=0).network_input(0)
    typer.echo(f"completion forward, {variant}, {size}^3 sub-map, torch {torch.__version__}, "
               f"{torch.get_num_threads()} thread(s) of {os.cpu_count()} CPUs, "
               f"median of {repeats} after {warmup} warm-up")
    typer.echo("| width | channels | parameters | median ms | min ms | CPU ms | vs width 1.0 |")
    typer.echo("|---|---|---|---|---|---|---|")
    rows: list[tuple[str, float]] = []
    reference = None
    torch.manual_seed(0)
    for w in widths:
        net = CompletionNet(variant, w)
        median, fastest, cpu = _time_forward(Completer(net), submap, repeats, warmup)
        reference = median if reference is None else reference
        channels = "/".join(str(scaled(c, w)) for c in (16, 32, 64, 128))
        typer.echo(f"| {w:g} | {channels} | {count_parameters(net):,} | {median:.0f} | {fastest:.0f} | {cpu:.0f} | "
                   f"{median / reference:.3f} |")
        rows.append((f"{w:g}", median))
    if plain:
        set_fast_inference(False)
        try:
            median, fastest, cpu = _time_forward(Completer(CompletionNet(variant, 1.0)), submap, repeats, warmup)
        finally:
            set_fast_inference(True)
        typer.echo(f"| 1 (plain modules, fast path off) | - | - | {median:.0f} | {fastest:.0f} | {cpu:.0f} | "
                   f"{median / reference:.3f} |")
    within = [(float(w), ms) for w, ms in rows if ms <= budget_ms]
    if within:
        best = max(within)
        typer.echo(f"widest width within {budget_ms:g} ms: {best[0]:g} ({best[1]:.0f} ms, {threads} thread(s))")
    else:
        typer.echo(f"no timed width within {budget_ms:g} ms at {threads} thread(s)")


def register(bench_app: typer.Typer) -> None:
    bench_app.command("completion")(completion)
