"""`scfusion speed drift SOURCE`: mapping accuracy under pose drift (what a real tracker's drift
costs the map): the sequence mapped once per drift level and perturbation seed, each map scored
against the room's ground truth (the benchmark itself: scfusion_ti/bench/drift.py)."""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from runners.options import ConfigFile, Every, SetOverrides, UpAxis
from scfusion_ti.bench.drift import (
    DEFAULT_DRIFT_DEG,
    DEFAULT_DRIFT_M,
    DEFAULT_FRAMES,
    DEFAULT_SEEDS,
    TOLERANCE_VOXELS,
    DriftBench,
    DriftRun,
    LevelResult,
    check_seeds,
    drift_levels,
    results_document,
)
from scfusion_ti.bench.scene import machine_description
from scfusion_ti.cli_support import reader_options, resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.text import printable

TABLE_WIDTH = 160  # characters, where stdout is not a terminal


def _cell(value: Optional[float], digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _table(results: list[LevelResult]) -> Table:
    table = Table(title="Mapping under pose drift (means over the seeds)", title_justify="left")
    for name in ("drift\nm/√s", "drift\n°/√s", "runs", "final err\nm", "final err\n°", "surface\nprecision",
                 "geo\nIoU", "geo\nprecision", "geo\nrecall", "surface\nvoxels"):
        table.add_column(name, justify="right", no_wrap=True)
    for result in results:
        mean = result.mean()
        table.add_row(
            f"{result.level.drift_m:g}", f"{result.level.drift_deg:g}", str(len(result.runs)),
            _cell(mean["final_translation_error_m"], 4), _cell(mean["final_rotation_error_deg"], 3),
            _cell(mean["surface_precision"]), _cell(mean["geometric_iou"]), _cell(mean["geometric_precision"]),
            _cell(mean["geometric_recall"]), _cell(mean["surface_voxels"], 0),
        )
    return table


def _progress(run: DriftRun) -> None:
    seed = "-" if run.seed is None else str(run.seed)
    typer.echo(f"drift {run.level.drift_m:g} m, {run.level.drift_deg:g} deg per sqrt(s), seed {seed}: final error "
               f"{run.final_translation_m:.4f} m, {run.final_rotation_deg:.3f} deg; surface precision "
               f"{_cell(run.surface.precision)}, geo IoU {_cell(run.geometric['IoU'])} "
               f"({run.frames_integrated} of {run.frames_read} frames integrated, {run.wall_s:.1f} s)", err=True)


def drift(
    source: str = typer.Argument(..., help="A recorded folder with gt_voxels.npz, or sim:SEED (a simulated room)."),
    drift_m: Optional[list[float]] = typer.Option(
        None, "--drift-m", help="Position drift level, m per sqrt(s) along each world axis (stream.pose_drift_m; "
        f"repeatable; default {', '.join(f'{value:g}' for value in DEFAULT_DRIFT_M)})."
    ),
    drift_deg: Optional[list[float]] = typer.Option(
        None, "--drift-deg", help="Orientation drift, deg per sqrt(s) about each world axis (stream.pose_drift_deg): "
        "once for every level, or once per --drift-m, pairwise in order (default "
        f"{DEFAULT_DRIFT_DEG:g}: position drift only)."
    ),
    seed: Optional[list[int]] = typer.Option(
        None, "--seed", help="Perturbation seed (stream.seed; repeatable; default "
        f"{', '.join(str(value) for value in DEFAULT_SEEDS)}). A level without drift runs once."
    ),
    frames: int = typer.Option(DEFAULT_FRAMES, "--frames", min=1, help="Map the first N frames (after --every)."),
    every: int = Every,
    up: Optional[str] = UpAxis,
    completion: bool = typer.Option(
        False, "--completion/--no-completion", help="Semantic completion too (synchronous); default off: this "
        "measures mapping."
    ),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the results as JSON here."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Map SOURCE at --rate 0 with its camera poses drifted (a random walk per level and seed), score each
    map against the room's ground truth and print per level: the final pose errors, the surface precision
    (share of the map's surface voxels within 1 voxel of ground-truth occupancy) and eval-scene's
    geometric IoU, precision and recall.

    Examples:

      scfusion speed drift sim:0 --frames 300 --json runs/drift_sim0.json

      scfusion speed drift sim:3 --drift-m 0 --drift-m 0.01 --drift-deg 0.1 --seed 0 --seed 1 --seed 2
    """
    levels = drift_levels(drift_m, drift_deg)
    seeds = check_seeds(seed)
    if json_path is not None and not json_path.parent.is_dir():
        raise UserError(f"{json_path}: --json folder {json_path.parent} not found")
    config = resolve_config(config_file, overrides, f"pipeline.completion={str(completion).lower()}")
    bench = DriftBench(source, reader_options(up, every, frames, None, None), config, report=_progress)
    # Logs and pipes get the whole table (rich would squeeze it into 80 columns); a terminal keeps its width.
    console = Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else TABLE_WIDTH)
    console.print(f"speed drift {printable(source)}: {frames} frames at --rate 0, "
                  f"{'completion on (synchronous)' if completion else 'mapping only'}; {len(levels)} levels x seeds "
                  f"{', '.join(map(str, seeds))}; {os.cpu_count()} CPUs")
    start = time.perf_counter()
    results = bench.run(levels, seeds)
    wall_s = time.perf_counter() - start
    console.print(_table(results))
    console.print(f"final errors: the perturbation's translation (m) and rotation (deg) error at the last frame; "
                  f"surface precision: share of the map's occupied surface voxels within {TOLERANCE_VOXELS:g} voxel "
                  "of a ground-truth occupied voxel (a distance transform of the ground truth); geo IoU / precision "
                  f"/ recall: eval-scene's geometric scores on all voxels. {wall_s:.0f} s in all.")
    if json_path is not None:
        facts = {
            "source": printable(source), "frames": frames, "every": every, "completion": completion,
            "seeds": seeds, "command": shlex.join(["scfusion", *sys.argv[1:]]) if sys.argv else "",
            "machine": machine_description(), "date": time.strftime("%Y-%m-%d %H:%M %Z"), "wall_s": wall_s,
            "network": bench.network,
        }
        json_path.write_text(json.dumps(results_document(results, facts), indent=2) + "\n")
        console.print(f"wrote {printable(json_path)}")


def register(speed_app: typer.Typer) -> None:
    speed_app.command("drift")(drift)
