"""`scfusion bench completion`: forward time of the completion network per 64^3 sub-map, every width
against width 1.0 in the same run (the timing itself: scfusion_ti/bench/completion.py)."""

from __future__ import annotations

import os
from typing import Optional

import typer

from scfusion_ti.bench.completion import (
    check_settings,
    sample_submap,
    set_torch_threads,
    time_plain,
    time_widths,
    widest_within,
    widths_to_time,
)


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
    check_settings(threads, repeats, warmup, size)
    torch_version, threads_in_effect = set_torch_threads(threads)
    widths = widths_to_time(width)
    submap = sample_submap(size)
    typer.echo(f"completion forward, {variant}, {size}^3 sub-map, torch {torch_version}, "
               f"{threads_in_effect} thread(s) of {os.cpu_count()} CPUs, "
               f"median of {repeats} after {warmup} warm-up")
    typer.echo("| width | channels | parameters | median ms | min ms | CPU ms | vs width 1.0 |")
    typer.echo("|---|---|---|---|---|---|---|")
    timings = []
    for row in time_widths(variant, widths, submap, repeats, warmup):
        timings.append(row)
        reference = timings[0].timing.median_ms
        t = row.timing
        channels = "/".join(str(c) for c in row.channels)
        typer.echo(f"| {row.width:g} | {channels} | {row.parameters:,} | {t.median_ms:.0f} | {t.min_ms:.0f} | "
                   f"{t.cpu_ms:.0f} | {t.median_ms / reference:.3f} |")
    if plain:
        t = time_plain(variant, submap, repeats, warmup)
        typer.echo(f"| 1 (plain modules, fast path off) | - | - | {t.median_ms:.0f} | {t.min_ms:.0f} | {t.cpu_ms:.0f} | "
                   f"{t.median_ms / timings[0].timing.median_ms:.3f} |")
    best = widest_within(timings, budget_ms)
    if best is not None:
        typer.echo(f"widest width within {budget_ms:g} ms: {best[0]:g} ({best[1]:.0f} ms, {threads} thread(s))")
    else:
        typer.echo(f"no timed width within {budget_ms:g} ms at {threads} thread(s)")


def register(bench_app: typer.Typer) -> None:
    bench_app.command("completion")(completion)
