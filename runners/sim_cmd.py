"""`scfusion sim SEED --out DIR`: record a procedural room as a ScanNet export with complete ground truth."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Optional

import typer

from scfusion_ti.errors import UserError
from scfusion_ti.limits import check_image_size, check_trajectory_frames
from sim_sensor.sensors import DEFAULT_SENSOR, SENSORS, SensorModel, sensor_model
from sim_sensor.source import check_scan_path

# What a recording consists of; --overwrite removes exactly these, nothing else in the folder.
_RECORDING_PARTS = ("depth", "pose", "intrinsic", "label", "gt_voxels.npz", "gt_mesh.ply", "preview.png", "room.json")

# --path's help, after "the scan path" (scfusion run shares it).
PATH_CHOICES = "walk (hand-held, round the room; default) or spin (turning on the spot, 6 s a turn)."
# --sensor's help, after "the depth sensor" (scfusion run shares it).
SENSOR_CHOICES = (f"model, with its default resolution, intrinsics and noise: {', '.join(SENSORS)} "
                  f"(default {DEFAULT_SENSOR}; the models and their sources: sim_sensor/sensors.py).")


def check_camera_speed(speed: float) -> float:
    """--camera-speed K: a finite factor > 0, or a one-line UserError."""
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"--camera-speed: expected a factor > 0, e.g. 1.5 (got {speed:g})")
    return float(speed)


def check_path_option(name: str) -> str:
    """--path NAME: a scan path of sim_sensor.source.SCAN_PATHS, or a one-line UserError naming them."""
    try:
        return check_scan_path(name)
    except UserError as error:
        raise UserError(f"--path: {error}") from None


def check_sensor_option(name: str) -> SensorModel:
    """--sensor NAME: the sensor model, or a one-line UserError naming the known ones."""
    try:
        return sensor_model(name)
    except UserError as error:
        raise UserError(f"--sensor: {error}") from None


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
    _check_generator(generator)
    width, height = check_sensor_option(sensor).resolution(width, height)
    check_trajectory_frames(frames, "--frames")
    check_camera_speed(camera_speed)
    check_path_option(path)
    if width < 16 or height < 16:
        raise UserError(f"--width and --height must be at least 16 (got {width}x{height})")
    check_image_size(width, height)
    _prepare(out, overwrite)
    from sim_sensor.record import record  # pyrender loads only for this command

    summary = record(seed, out, frames=frames, noise=noise, width=width, height=height, generator=generator,
                     sensor=sensor, speed=camera_speed, path=path)
    typer.echo(f"rendered and wrote {summary.frames} frames in {summary.render_seconds:.1f} s ({summary.fps:.1f} frames/s)")
    typer.echo(f"wrote {out} (look at {out / 'preview.png'})")


def _check_generator(generator: str) -> None:
    from sim_sensor.scene import GENERATORS  # light: no renderer

    if generator not in GENERATORS:
        raise UserError(f"--generator must be one of {', '.join(GENERATORS)} (got {generator!r})")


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


def bench_sim(
    seed: int = typer.Option(0, "--seed", help="Room seed."),
    frames: int = typer.Option(150, "--frames", help="Frames to render."),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    generator: str = typer.Option("v1", "--generator", help="Room generator: v1 or v2."),
) -> None:
    """Simulator speed: room building, trajectory planning, rendering (frames/s), noise, and
    semantic voxelization of 64^3 map-frame sub-maps (ms each)."""
    import time

    _check_generator(generator)
    check_trajectory_frames(frames, "--frames")
    if width < 16 or height < 16:
        raise UserError(f"--width and --height must be at least 16 (got {width}x{height})")
    check_image_size(width, height)

    import numpy as np

    from scfusion_ti.geometry import world_to_map_for_up
    from sim_sensor.camera import DepthCamera, scannet_intrinsics
    from sim_sensor.noise import KinectNoise
    from sim_sensor.scene import build_scene
    from sim_sensor.trajectory import plan_trajectory
    from sim_sensor.voxelize import voxelize

    def timed(work):  # seconds, result
        start = time.perf_counter()
        result = work()
        return time.perf_counter() - start, result

    build_s, scene = timed(lambda: build_scene(seed, generator))
    plan_s, trajectory = timed(lambda: plan_trajectory(scene, frames))
    camera = DepthCamera(scannet_intrinsics(width, height), width, height, scene)
    first_s, (depth, _) = timed(lambda: camera.render(trajectory.poses[0]))
    render_s, _ = timed(lambda: [camera.render(pose) for pose in trajectory.poses])
    camera.close()
    noise, rng = KinectNoise(), np.random.default_rng(0)
    noise_s, _ = timed(lambda: [noise.apply(depth, rng) for _ in range(20)])
    world_to_map = world_to_map_for_up("z")
    centres = trajectory.positions[:: max(1, frames // 20)] @ world_to_map[:3, :3].T
    origins = [np.array([c[0] - 1.6, 0.0, c[2] - 1.6]) for c in centres]
    voxel_s, _ = timed(lambda: [voxelize(scene, o, (64, 64, 64), 0.05, world_to_map) for o in origins])
    typer.echo(f"room {seed} ({generator}): {len(scene.primitives)} solids, built in {build_s * 1000:.0f} ms")
    typer.echo(f"trajectory of {frames} frames planned in {plan_s * 1000:.0f} ms")
    typer.echo(f"renderer start and first frame: {first_s * 1000:.0f} ms")
    typer.echo(f"render {width}x{height}: {frames / render_s:.1f} frames/s (depth + class image)")
    typer.echo(f"Kinect noise: {noise_s / 20 * 1000:.1f} ms per frame")
    typer.echo(f"voxelize 64^3 sub-map: {voxel_s / len(origins) * 1000:.1f} ms each ({len(origins)} sub-maps)")


def register(app: typer.Typer) -> None:
    from runners.bench_cmd import bench_app

    app.command("sim")(sim)
    bench_app.command("sim")(bench_sim)
