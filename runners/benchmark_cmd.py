"""`scfusion accuracy` (formerly `scfusion benchmark`): the paper's table 2 on held-out simulated rooms,
resumable and parallel, and the regression gate (the runs, scores and tables: scfusion_ti/bench/scene.py)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from runners.benchmark_gate import close_gate, open_gate
from runners.options import ExecutorKind, RayAddress, SetOverrides
from scfusion_ti.bench.scene import choose, held_out_seeds, render_recordings, run_jobs, update_results, write_tables
from scfusion_ti.bench.scene_plan import plan_jobs, with_frames
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.executors import make_executor


def _run_launcher() -> list[str]:
    """How a benchmark job starts `scfusion run`: this CLI, in a fresh interpreter."""
    return [sys.executable, "-m", "runners.cli"]


def accuracy(
    out: Path = typer.Option(..., "--out", help="Folder for every run (resumable: finished runs are kept)."),
    rooms: Optional[int] = typer.Option(None, "--rooms", help="Rooms per protocol (default: 20 skip-frame, 5 stream)."),
    workers: int = typer.Option(2, "--workers", help="Runs in parallel (separate processes)."),
    protocol: str = typer.Option("both", "--protocol", help="skip, stream, live, or both (skip and stream)."),
    first_seed: int = typer.Option(0, "--first-seed", help="First held-out room seed (0..999; training uses >= 1000)."),
    methods: Optional[list[str]] = typer.Option(
        None, "--method", help="Only these methods (repeatable): mapping, naive, ours_no_crf, ours, ours_grid, ours_lattice."
    ),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Network weights (default: shipped)."),
    frames: Optional[int] = typer.Option(
        None, "--frames", help="Trajectory length in 30 Hz frames instead of the protocol's (a quick suite; own "
        "folders and tables, e.g. stream-20f)."
    ),
    save_baseline: Optional[Path] = typer.Option(
        None, "--save-baseline", help="Record every score and latency per method and room, with the config, weights "
        "and rooms, in this baseline JSON file."
    ),
    baseline: Optional[Path] = typer.Option(
        None, "--baseline", help="Compare with this baseline file; exit 1 if an IoU drops beyond --tolerance or a "
        "latency grows beyond --latency-tolerance."
    ),
    tolerance: float = typer.Option(0.01, "--tolerance", help="Allowed drop of an IoU (mean over rooms, absolute)."),
    latency_tolerance: float = typer.Option(
        1.5, "--latency-tolerance", help="Allowed new/old ratio of the front-end's mean and p95 ms per frame and the "
        "network's mean per sub-map (0: reported, not gated)."
    ),
    results: Optional[Path] = typer.Option(
        None, "--results", help="Also write each table into this Markdown file (e.g. docs/RESULTS.md)."
    ),
    executor_kind: str = ExecutorKind,
    ray_address: Optional[str] = RayAddress,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Run mapping only, naive fusion, ours without CRF, ours, and ours with grid covering on the same
    frames of held-out rooms (with --sync-completion; `--protocol live`: replayed at 30 Hz, asynchronous,
    one run at a time), score each room against its ground truth,
    and write the table in the layout of the paper's table 2 (summed confusions over the rooms).

    Examples:

      scfusion accuracy --out runs/benchmark --workers 2 --results docs/RESULTS.md

      scfusion accuracy --out /tmp/b --protocol skip --rooms 2 --method mapping --method ours

      scfusion accuracy --out runs/crf_w1 --protocol skip --method ours --set crf.weight=1

      scfusion accuracy --out /tmp/q --protocol stream --frames 20 --rooms 2 --method ours_no_crf --baseline b.json

    Each --set reaches every run alike; give such a study its own --out (finished runs are kept).
    """
    chosen_protocols, chosen_methods = choose(protocol, methods)
    chosen_protocols = tuple(with_frames(chosen, frames) for chosen in chosen_protocols)
    if workers < 1:
        raise UserError(f"--workers must be at least 1 (got {workers})")
    executor = make_executor(executor_kind, workers, ray_address)
    if checkpoint is not None and not checkpoint.is_file():
        raise UserError(f"{checkpoint}: checkpoint not found")
    settings = tuple(overrides or ())
    resolve_config(None, list(settings))  # a bad --set fails here, not in every run
    command = shlex.join(["scfusion", *sys.argv[1:]])
    # A wrong or mismatched baseline fails here, before the runs.
    gate = open_gate(baseline, save_baseline, tolerance, latency_tolerance,
                     [(chosen, held_out_seeds(chosen, rooms, first_seed)) for chosen in chosen_protocols],
                     chosen_methods, checkpoint, settings, command)
    finished = []
    failed = []
    for chosen in chosen_protocols:
        seeds = held_out_seeds(chosen, rooms, first_seed)
        if ray_address is None:  # a cluster's workers render their rooms into their own caches
            render_recordings(chosen, seeds)
        jobs = plan_jobs(chosen, seeds, chosen_methods)
        finished.append((chosen, jobs))
        if not chosen.sync and workers > 1:
            typer.echo("live protocol: one run at a time (parallel runs would take each other's CPU)", err=True)
        failed += run_jobs(jobs, out, workers if chosen.sync else 1, checkpoint, settings, _run_launcher(), executor)
        table = write_tables(chosen, jobs, out, command)
        typer.echo(table)
        if results is not None:
            update_results(results, chosen.key + "".join(f" {o}" for o in settings), table)
    if failed:
        raise UserError(f"{len(failed)} run(s) failed, see their run.log: " + ", ".join(map(str, failed[:5])))
    close_gate(gate, finished, out)


def register(app: typer.Typer) -> None:
    app.command("accuracy")(accuracy)
