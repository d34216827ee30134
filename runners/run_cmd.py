"""`scfusion run SOURCE`: reconstruct a recorded sequence or a simulated room into a run folder."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer
from rich.console import Console

from runners.options import (
    ConfigFile,
    Every,
    Frames,
    Intrinsics,
    SetOverrides,
    Trajectory,
    UpAxis,
    reader_options,
    resolve_config,
)
from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.run.folder import discard_failed_run, prepare_run_folder
from scfusion_ti.sensor.registry import open_source

# Taichi loads only when a run starts: the CLI imports every command at start-up.
if TYPE_CHECKING:
    from scfusion_ti.run.run_pipeline import RunResult


class Arch(str, Enum):
    cpu = "cpu"
    cuda = "cuda"


INTERRUPTED_EXIT = 130  # the shell's status for Ctrl-C; the outputs are complete all the same
COMPLETION_MISSING = (
    "semantic completion is not available yet in scfusion run; pass --no-completion for a mapping-only run"
)


def _flag_overrides(no_completion: bool, arch: Optional[Arch], threads: Optional[int]) -> list[str]:
    """The --set assignments of this command's own flags (applied after --config and --set)."""
    more = ["pipeline.completion=false"] if no_completion else []
    if arch is not None:
        more.append(f"pipeline.arch={arch.value}")
    if threads is not None:
        more.append(f"pipeline.taichi_threads={threads}")
    return more


def _check_supported(config: Config) -> None:
    if config.pipeline.completion:
        raise UserError(COMPLETION_MISSING)


def run(
    source: str = typer.Argument(..., help="A ScanNet, TUM or Redwood folder, or sim:SEED (a simulated room)."),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Write into exactly this folder (refused if not empty, unless --overwrite). "
        "Default: a new runs/<date>-<time> folder, linked as runs/latest."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the run outputs already in --out."),
    no_completion: bool = typer.Option(
        False, "--no-completion", help="Mapping only: no semantic completion (required for now: completion "
        "is not wired into scfusion run yet)."
    ),
    rate: float = typer.Option(
        0.0, "--rate", min=0.0, help="Replay at this sensor rate in Hz, dropping frames when the front-end falls "
        "behind; 0: as fast as possible, nothing dropped."
    ),
    arch: Optional[Arch] = typer.Option(None, "--arch", help="Taichi backend (default: pipeline.arch, cpu)."),
    threads: Optional[int] = typer.Option(
        None, "--threads", min=0, help="Taichi CPU threads (default: pipeline.taichi_threads; 0: all cores)."
    ),
    up: Optional[str] = UpAxis,
    every: int = Every,
    frames: Optional[int] = Frames,
    intrinsics: Optional[str] = Intrinsics,
    trajectory: Optional[Path] = Trajectory,
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Integrate a depth sequence into the occupancy map and write a run folder: map.npz,
    map_state.npz, mesh.ply, points.ply, config.yaml, timings.json, summary.md (and gt_voxels.npz
    for simulated rooms). Ends with the runtime table. Ctrl-C stops early and still writes them.

    For now the run is mapping only: pass --no-completion (semantic completion is not wired in yet).

    Examples:

      scfusion run sim:0 --no-completion --out runs/room0

      scfusion run ../shared/data/redwood_livingroom_5frames --no-completion

      scfusion run scans/scene0000_00 --no-completion --every 2 --frames 300 --rate 30

      scfusion run sim:3 --no-completion --threads 1 --set map.voxel_size=0.04 --out /tmp/r --overwrite
    """
    from scfusion_ti.run.report import MAPPING_ONLY_NOTE, rate_text
    from scfusion_ti.run.run_pipeline import RunPipeline

    config = resolve_config(config_file, overrides, *_flag_overrides(no_completion, arch, threads))
    _check_supported(config)
    reader = open_source(source, reader_options(up, every, frames, intrinsics, trajectory))
    folder, created = prepare_run_folder(out, overwrite)
    console = Console(stderr=False, highlight=False, soft_wrap=True)
    console.print(f"scfusion run {source}: {MAPPING_ONLY_NOTE}; {rate_text(rate)}; writing {folder}")
    try:
        result = RunPipeline(reader, config, folder, source, rate, progress).run()
    except BaseException:
        discard_failed_run(folder, created)
        raise
    _print_result(console, result)


def _print_result(console: Console, result: RunResult) -> None:
    from scfusion_ti.run.report import frames_line, runtime_table

    console.print(runtime_table(result.timings, result.stages_off))
    console.print(f"frames: {frames_line(result.timings['frames'], result.facts.skip_reasons)}")
    if result.facts.interrupted:
        console.print("interrupted (Ctrl-C): the outputs hold the frames integrated until then")
    console.print(f"wrote {result.folder} (summary.md, timings.json, map.npz, mesh.ply, points.ply)")
    if result.facts.interrupted:
        raise typer.Exit(INTERRUPTED_EXIT)


def register(app: typer.Typer) -> None:
    app.command("run")(run)
