"""`scfusion sim SEED --out DIR`: record a procedural room as a ScanNet export with complete ground truth."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Optional

import typer

from runners.options import (
    PATH_CHOICES,
    SENSOR_CHOICES,
    check_camera_speed,
    check_generator,
    check_path_option,
    check_sensor_option,
)
from scfusion_ti.errors import UserError
from scfusion_ti.limits import check_image_size, check_trajectory_frames
from sim_sensor.recording_spec import RecordingSpec
from sim_sensor.sensors import DEFAULT_SENSOR

# What a recording consists of; --overwrite removes exactly these, nothing else in the folder.
_RECORDING_PARTS = ("depth", "pose", "intrinsic", "label", "gt_voxels.npz", "gt_mesh.ply", "preview.png", "room.json")


def sim(
    seed: int = typer.Argument(..., help="Room seed (>= 0); the same seed always gives the same room."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write the recording into."),
    frames: int = typer.Option(900, "--frames", help="Trajectory length in frames at 30 Hz (900 = 30 s)."),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="The sensor's depth noise (holes, range and "
                               "dropouts too); --no-noise: its camera only, clean depth."),
    width: Optional[int] = typer.Option(
        None, "--width", help="Depth image width (default: the sensor's; intrinsics follow it)."
    ),
    height: Optional[int] = typer.Option(None, "--height", help="Depth image height (default: the sensor's)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a recording already in --out."),
    generator: str = typer.Option(
        "v1", "--generator", help="Room generator: v1 (the benchmark's rooms) or v2 (more varied rooms and scans, in families)."
    ),
    sensor: str = typer.Option(DEFAULT_SENSOR, "--sensor", help="The depth sensor " + SENSOR_CHOICES),
    camera_speed: float = typer.Option(
        1.0, "--camera-speed", help="The camera this many times faster along the same path, still at 30 Hz."
    ),
    path: str = typer.Option("walk", "--path", help="The scan path: " + PATH_CHOICES),
) -> None:
    """Render room SEED along a hand-held trajectory (or a standing spin) into a ScanNet export,
    plus gt_voxels.npz, gt_mesh.ply, preview.png, label/<i>.png and room.json.

    Example: scfusion sim 0 --out /tmp/room0 --frames 300 (--generator v2 for a v2 room,
    --sensor realsense_d435 for a RealSense D435 at 848x480, --path spin to turn on the spot)
    """
    if seed < 0:
        raise UserError(f"sim: SEED must be >= 0 (got {seed})")
    check_generator(generator)
    width, height = check_sensor_option(sensor).resolution(width, height)
    check_trajectory_frames(frames, "--frames")
    check_camera_speed(camera_speed)
    check_path_option(path)
    if width < 16 or height < 16:
        raise UserError(f"--width and --height must be at least 16 (got {width}x{height})")
    check_image_size(width, height)
    _prepare(out, overwrite)
    from sim_sensor.record import record  # pyrender loads only for this command

    summary = record(RecordingSpec(seed, frames, noise, width, height, generator=generator, sensor=sensor,
                                   speed=camera_speed, path=path), out)
    typer.echo(f"rendered and wrote {summary.frames} frames in {summary.render_seconds:.1f} s ({summary.fps:.1f} frames/s)")
    typer.echo(f"wrote {out} (look at {out / 'preview.png'})")


def _prepare(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    existing = [part for part in _RECORDING_PARTS if (out / part).exists()]
    if existing and not overwrite:
        raise UserError(f"{out}: already holds a recording ({existing[0]}); pass --overwrite to replace it")
    for part in existing:
        path = out / part
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{out}: cannot create the folder ({error.strerror})") from None


def register(app: typer.Typer) -> None:
    app.command("sim")(sim)
