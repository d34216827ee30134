"""`scfusion speed odometry`: simulated rooms mapped with their true poses and with poses estimated
from the depth (`--odometry depth-icp` or kiss-icp): the trajectory error and both maps' accuracy (the benchmark
itself: scfusion_ti/bench/odometry.py)."""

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

from runners.options import PATH_CHOICES, ConfigFile, Every, SetOverrides, check_path_option
from scfusion_ti.bench.odometry import (
    DEFAULT_METHOD,
    DEFAULT_SEEDS,
    DEFAULT_SIM_FRAMES,
    TARGET_PRECISION_GAP,
    OdometryBench,
    RecordingResult,
    RoomResult,
    compare_on_recording,
    results_document,
    summary,
)
from scfusion_ti.bench.scene import machine_description
from scfusion_ti.cli_support import reader_options, resolve_config
from scfusion_ti.config import Config, OdometryConfig
from scfusion_ti.errors import UserError
from scfusion_ti.limits import check_trajectory_frames
from scfusion_ti.sensor.odometry import METHODS
from scfusion_ti.text import printable

TABLE_WIDTH = 160


def _cell(value: Optional[float], digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _table(results: list[RoomResult], method: str) -> Table:
    table = Table(title=f"Odometry ({method}) against true poses, mapping only", title_justify="left")
    for name in ("room", "frames", "path\nm", "ATE RMSE\nm", "ATE max\nm", "final\nm", "rot mean\n°",
                 "surface prec\ntrue poses", "surface prec\nodometry", "gap", "geo IoU\ntrue", "geo IoU\nodometry",
                 "odometry\nms/frame"):
        table.add_column(name, justify="right", no_wrap=True)
    for result in results:
        trajectory = result.trajectory
        table.add_row(
            f"sim:{result.seed}", str(trajectory.frames), _cell(trajectory.path_m, 2), _cell(trajectory.rmse_m, 4),
            _cell(trajectory.max_m, 4), _cell(trajectory.final_m, 4), _cell(trajectory.mean_deg, 2),
            _cell(result.true_poses.surface.precision), _cell(result.odometry.surface.precision),
            _cell(result.precision_gap), _cell(result.true_poses.geometric["IoU"]),
            _cell(result.odometry.geometric["IoU"]), _cell(result.odometry_ms, 0),
        )
    mean = summary(results)
    table.add_row("mean", "", "", _cell(mean["ate_rmse_m"], 4), _cell(mean["ate_max_m"], 4), "",
                  _cell(mean["rotation_mean_deg"], 2), _cell(mean["surface_precision_true"]),
                  _cell(mean["surface_precision_odometry"]), "", _cell(mean["geometric_iou_true"]),
                  _cell(mean["geometric_iou_odometry"]), _cell(mean["odometry_ms_per_frame"], 0))
    return table


def _recording_table(result: RecordingResult, method: str) -> Table:
    table = Table(title=f"Odometry ({method}) against the recording's own poses, mapping only", title_justify="left")
    for name in ("recording", "frames\nposes / odo", "path\nm", "ATE RMSE\nm", "ATE max\nm", "final\nm",
                 "rot mean\n°", "surface prec\nvs pose map", "occupied\nIoU", "odometry\nms/frame"):
        table.add_column(name, justify="right", no_wrap=True)
    trajectory = result.trajectory
    table.add_row(printable(Path(result.source).name), f"{result.frames_recorded_poses} / {result.frames_odometry}",
                  _cell(trajectory.path_m, 2), _cell(trajectory.rmse_m, 4), _cell(trajectory.max_m, 4),
                  _cell(trajectory.final_m, 4), _cell(trajectory.mean_deg, 2),
                  _cell(result.agreement.surface_precision.precision), _cell(result.agreement.occupied_iou),
                  _cell(result.odometry_ms, 0))
    return table


def _progress(result: RoomResult) -> None:
    typer.echo(f"sim:{result.seed}: ATE RMSE {result.trajectory.rmse_m:.4f} m over {result.trajectory.path_m:.2f} m; "
               f"surface precision {_cell(result.true_poses.surface.precision)} (true poses), "
               f"{_cell(result.odometry.surface.precision)} (odometry)", err=True)


def odometry(
    seed: Optional[list[int]] = typer.Option(
        None, "--seed", help=f"A simulated room (sim:SEED; repeatable; default {', '.join(map(str, DEFAULT_SEEDS))})."
    ),
    sim_frames: int = typer.Option(
        DEFAULT_SIM_FRAMES, "--sim-frames", help="Each room's recording: this many frames of its walk at 30 Hz."
    ),
    path: str = typer.Option("walk", "--path", help="The scan path: " + PATH_CHOICES),
    method: str = typer.Option(DEFAULT_METHOD, "--method", help="The odometry: " + ", ".join(METHODS) + "."),
    every: int = Every,
    source: Optional[str] = typer.Option(
        None, "--source", help="A recording of yours with poses (anything `scfusion run` reads) instead of the "
        "simulated rooms: the odometry against its own poses, its map against the recorded-pose map.",
    ),
    frames: Optional[int] = typer.Option(None, "--frames", help="With --source: its first N frames."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the results as JSON here."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Map simulated rooms with their true poses and with poses from --odometry METHOD (mapping
    only, rate 0) and print per room: the absolute trajectory error (after aligning the first frame),
    and both maps' surface precision and geometric IoU against the room's ground truth (as speed
    drift scores them). The odometry's settings: --set odometry.KEY=VALUE.

    Examples:

      scfusion speed odometry --seed 0 --seed 1 --seed 2 --sim-frames 150

      scfusion speed odometry --method kiss-icp --set odometry.voxel_size=0.1 --json runs/odometry.json

      scfusion speed odometry --source path/to/redwood_scene
    """
    if every < 1:
        raise UserError(f"--every must be at least 1 (got {every})")
    if json_path is not None and not json_path.parent.is_dir():
        raise UserError(f"{json_path}: --json folder {json_path.parent} not found")
    if source is not None:
        if seed:
            raise UserError("--source and --seed: give one (a recording of yours, or simulated rooms)")
        _on_recording(source, every, frames, json_path, resolve_config(config_file, overrides), method)
        return
    if frames is not None:
        raise UserError("--frames is for --source (simulated rooms: --sim-frames)")
    seeds = list(seed) if seed else list(DEFAULT_SEEDS)
    if any(value < 0 for value in seeds):
        raise UserError(f"--seed: room seeds must be >= 0 (got {min(seeds)})")
    check_trajectory_frames(sim_frames, "--sim-frames")
    check_path_option(path)
    config = resolve_config(config_file, overrides)
    scheme = {} if path == "walk" else {"path": path}
    bench = OdometryBench(seeds, sim_frames, config, every=every, report=_progress, method=method, **scheme)
    console = _console()
    settings = bench.config.odometry
    detail = (f"kiss-icp voxel {settings.voxel_size:g} m, pixel stride {settings.pixel_stride}" if method == "kiss-icp"
              else method)
    console.print(f"speed odometry: rooms {', '.join(f'sim:{value}' for value in bench.seeds)}, {sim_frames} frames "
                  f"of the {path} each (every {every}), mapping only at --rate 0; {detail}; {os.cpu_count()} CPUs")
    start = time.perf_counter()
    results = bench.run()
    wall_s = time.perf_counter() - start
    console.print(_table(results, method))
    gap = summary(results)["surface_precision_gap_max"]
    verdict = "-" if gap is None else ("met" if gap <= TARGET_PRECISION_GAP else "not met")
    console.print(f"ATE: position error of the estimated trajectory after aligning its first frame with the true "
                  f"one; surface precision: share of the map's surface voxels within 1 voxel of ground-truth "
                  f"occupancy; gap: true poses minus odometry (target at most {TARGET_PRECISION_GAP:g} in every room: "
                  f"{verdict}, largest {_cell(gap)}). {wall_s:.0f} s in all.")
    if json_path is not None:
        facts = {"sim_frames": sim_frames, "path": path, "every": every, **_run_facts(settings, wall_s)}
        json_path.write_text(json.dumps(results_document(results, facts), indent=2) + "\n")
        console.print(f"wrote {printable(json_path)}")


def _console() -> Console:
    return Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else TABLE_WIDTH)


def _run_facts(settings: OdometryConfig, wall_s: float) -> dict:
    """What --json records of the run besides its results, for rooms and for --source alike."""
    return {"odometry": settings.model_dump(mode="json"),
            "command": shlex.join(["scfusion", *sys.argv[1:]]) if sys.argv else "",
            "machine": machine_description(), "date": time.strftime("%Y-%m-%d %H:%M %Z"), "wall_s": wall_s}


def _on_recording(source: str, every: int, frames: Optional[int], json_path: Optional[Path], config: Config,
                  method: str) -> None:
    if frames is not None and frames < 1:
        raise UserError(f"--frames must be at least 1 (got {frames})")
    console = _console()
    start = time.perf_counter()
    result = compare_on_recording(source, config, reader_options(None, every, frames, None, None), method)
    wall_s = time.perf_counter() - start
    console.print(_recording_table(result, method))
    console.print(f"ATE: position error of {method}'s trajectory after aligning its first frame with the recorded one; "
                  "surface precision: share of the odometry map's surface voxels within 1 voxel of the recorded-pose "
                  f"map's occupied voxels. {wall_s:.0f} s in all.")
    if json_path is not None:
        json_path.write_text(json.dumps({**_run_facts(config.odometry, wall_s), "recording": result.as_dict()},
                                        indent=2) + "\n")
        console.print(f"wrote {printable(json_path)}")


def register(speed_app: typer.Typer) -> None:
    speed_app.command("odometry")(odometry)
