"""`scfusion speed backend`: per-box timings of the back-end's map operations against references
measured in the same run (the cases and their timing: scfusion_ti/bench/backend.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from runners.options import ConfigFile, SetOverrides
from scfusion_ti.bench.backend import TimedCase, build_cases, timing_tables
from scfusion_ti.cli_support import resolve_config


def _parse_threads(text: str) -> list[int]:
    try:
        threads = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated integers (got '{text}')") from None
    if not threads or min(threads) < 1:
        raise typer.BadParameter(f"thread counts must be >= 1 (got '{text}')")
    return threads


def _print_table(title: str, rows: list[TimedCase]) -> None:
    typer.echo(title)
    typer.echo(f"  {'case':<24} {'ms':>8} {'target':>8}  {'reference':<24} {'ref ms':>9} {'ratio':>7}")
    for row in rows:
        case = row.case
        target = f"{case.target_ms:g}" if case.target_ms is not None else "-"
        typer.echo(f"  {case.name:<24} {row.ms:8.1f} {target:>8}  {case.reference_name:<24} "
                   f"{row.reference_ms:9.1f} {row.reference_ms / row.ms:6.1f}x")


def backend(
    runs: int = typer.Option(7, min=1, help="Timed runs per case (the median is printed)."),
    reference_runs: int = typer.Option(3, min=1, help="Timed runs per reference (slow)."),
    threads: str = typer.Option("1,2", help="Comma-separated torch thread counts to measure."),
    seed: int = typer.Option(0, help="Seed of the synthetic boxes."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Time the back-end operations per sub-map box against references measured in the same run.

    Example: scfusion speed backend --threads 1 --runs 9
    """
    config = resolve_config(config_file, overrides)
    thread_counts = _parse_threads(threads)
    cases = build_cases(config, seed)
    typer.echo(f"speed backend: per {config.submap.size}^3 box, median of {runs} runs "
               f"(references: {reference_runs}); targets in ms on this CPU")
    for title, rows in timing_tables(cases, config, thread_counts, runs, reference_runs):
        _print_table(title, rows)
    for case in cases:
        if case.note:
            typer.echo(case.note)


def register(speed_app: typer.Typer) -> None:
    speed_app.command("backend")(backend)
