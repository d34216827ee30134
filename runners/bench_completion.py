"""`scfusion speed completion`: forward time of the completion network per 64^3 sub-map: the shipped
weights run by each inference engine against torch eager fp32, and (with --width or --sweep) every
width against width 1.0, each in the same run (the timing itself: scfusion_ti/bench/completion.py)."""

from __future__ import annotations

import os
from typing import Optional

import typer

from scfusion_ti.bench.completion import (
    arch_table,
    archs_to_time,
    check_settings,
    engine_table,
    engines_to_time,
    fastest_accepted,
    sample_submap,
    set_torch_threads,
    shipped_network,
    time_archs,
    time_engines,
    time_plain,
    time_widths,
    widest_within,
    widths_to_time,
)
from scfusion_ti.errors import UserError
from scfusion_ti.limits import MAX_SUBMAP_SIZE, check_threads

TARGET_MS = 120.0  # the engine issue's target per 64^3 box on 2 threads
TARGET_SPEEDUP = 4.0  # the CPU-sized network issue's: at least 4x faster per box than the paper's arch


def completion(
    engine: Optional[list[str]] = typer.Option(
        None, "--engine", help="Inference engine to time against torch (repeatable; default: every installed one). "
        "Without --width / --sweep the engine table is all that runs.",
    ),
    width: Optional[list[float]] = typer.Option(
        None, "--width", help="Width to time besides the 1.0 reference (repeatable): the width table."
    ),
    sweep: bool = typer.Option(False, "--sweep", help="The width table over the default sweep of widths."),
    arch: Optional[list[str]] = typer.Option(
        None, "--arch", help="Architecture to time against the paper's, ARCH or ARCH:WIDTH (repeatable): the arch table."
    ),
    archs: bool = typer.Option(False, "--archs", help="The arch table over every CPU-sized architecture."),
    threads: int = typer.Option(2, "--threads", help="torch intra-op threads (and every engine's)."),
    variant: str = typer.Option("gated", "--variant",
                                help="Width table: base | gated | full (full = gated at inference)."),
    size: int = typer.Option(64, "--size", help="Sub-map side in voxels."),
    repeats: int = typer.Option(5, "--repeats", help="Timed forwards per engine / width (the median is reported)."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed forwards first."),
    budget_ms: float = typer.Option(300.0, "--budget-ms",
                                    help="Width table: report the widest width within this time."),
    plain: bool = typer.Option(True, "--plain/--no-plain",
                               help="Width table: also time width 1.0 with the fast path off."),
) -> None:
    """Forward ms per sub-map (median of --repeats after --warmup): engines against torch, widths against 1.0.

    Examples: scfusion speed completion --threads 2;
    scfusion speed completion --engine onnxruntime --engine openvino;
    scfusion speed completion --threads 2 --width 0.4 --width 0.375;
    scfusion speed completion --threads 2 --archs;
    scfusion speed completion --threads 2 --arch plan2d --arch plan2d:1.4
    """
    check_settings(threads, repeats, warmup, size)
    check_threads(threads, "--threads", zero_means=None)
    if size > MAX_SUBMAP_SIZE:
        raise UserError(f"--size must be at most {MAX_SUBMAP_SIZE} voxels (got {size})")
    widths_wanted = bool(width) or sweep
    archs_wanted = bool(arch) or archs
    arch_names = archs_to_time(arch) if archs_wanted else []
    engines_wanted = bool(engine) or not (widths_wanted or archs_wanted)
    names = engines_to_time(engine) if engines_wanted else []
    torch_version, threads_in_effect = set_torch_threads(threads)
    if engines_wanted:
        _engine_table(names, size, threads, threads_in_effect, torch_version, repeats, warmup)
    if widths_wanted:
        _width_table(width, variant, size, threads, threads_in_effect, torch_version, repeats, warmup, budget_ms,
                     plain)
    if archs_wanted:
        _arch_table(arch_names, size, threads, threads_in_effect, torch_version, repeats, warmup)


def _arch_table(names: list[str], size: int, threads: int, threads_in_effect: int, torch_version: str,
                repeats: int, warmup: int) -> None:
    typer.echo(f"completion architectures, gated, default widths unless given, batch norms folded, {size}^3 sub-map, "
               f"torch {torch_version}, {threads_in_effect} thread(s) of {os.cpu_count()} CPUs, "
               f"median of {repeats} round-robin rounds after {warmup} warm-up")
    rows = time_archs(names, sample_submap(size), repeats, warmup)
    for line in arch_table(rows):
        typer.echo(line)
    judged = (size, threads) == (64, 2)
    for row in rows[1:]:
        speedup = rows[0].timing.median_ms / row.timing.median_ms
        verdict = ("met" if speedup >= TARGET_SPEEDUP and row.timing.median_ms <= TARGET_MS else "missed") \
            if judged else "not judged at this size / thread count"
        typer.echo(f"{row.arch} {row.width:g}: {speedup:.2f} x faster than {rows[0].arch} in this run, {row.timing.median_ms:.0f} ms "
                   f"per box; target >= {TARGET_SPEEDUP:g} x and <= {TARGET_MS:g} ms per 64^3 box on 2 threads: "
                   f"{verdict}")


def _engine_table(names: list[str], size: int, threads: int, threads_in_effect: int, torch_version: str,
                  repeats: int, warmup: int) -> None:
    from scfusion_ti.completion.engines import MAX_SOFTMAX_DIFF, MIN_ARGMAX_AGREEMENT  # torch loads only here

    network = shipped_network()
    typer.echo(f"completion engines, shipped weights ({network.variant}, width {network.width:g}), {size}^3 "
               f"held-out sub-map, torch {torch_version}, {threads_in_effect} thread(s) of {os.cpu_count()} CPUs, "
               f"median of {repeats} round-robin rounds after {warmup} warm-up; accepted: max abs softmax diff "
               f"<= {MAX_SOFTMAX_DIFF:g} and argmax agreement >= {100 * MIN_ARGMAX_AGREEMENT:g} % against torch "
               "on the 6 held-out sub-maps")
    rows = time_engines(network, names, size, threads, repeats, warmup)
    for line in engine_table(rows):
        typer.echo(line)
    best = fastest_accepted(rows)
    if best is not None:
        reference = rows[0].timing.median_ms if rows[0].timing is not None else best.timing.median_ms
        verdict = ("met" if best.timing.median_ms <= TARGET_MS else "missed") if (size, threads) == (64, 2) \
            else "not judged at this size / thread count"
        typer.echo(f"fastest accepted engine: {best.name}, {best.timing.median_ms:.0f} ms per {size}^3 box "
                   f"({best.timing.median_ms / reference:.2f} x torch eager fp32 in this run), {threads} thread(s); "
                   f"target <= {TARGET_MS:g} ms per 64^3 box on 2 threads: {verdict}")


def _width_table(width: Optional[list[float]], variant: str, size: int, threads: int, threads_in_effect: int,
                 torch_version: str, repeats: int, warmup: int, budget_ms: float, plain: bool) -> None:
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


def register(speed_app: typer.Typer) -> None:
    speed_app.command("completion")(completion)
