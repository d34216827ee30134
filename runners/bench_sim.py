"""`scfusion speed sim`: the simulator's speed, stage by stage (room building, trajectory planning,
rendering, noise, voxelization)."""

from __future__ import annotations

import time

import numpy as np
import typer

from runners.options import check_generator
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.limits import check_image_size, check_trajectory_frames
from sim_sensor.noise import KinectNoise


def bench_sim(
    seed: int = typer.Option(0, "--seed", help="Room seed."),
    frames: int = typer.Option(150, "--frames", help="Frames to render."),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    generator: str = typer.Option("v1", "--generator", help="Room generator: v1 or v2."),
) -> None:
    """Simulator speed: room building, trajectory planning, rendering (frames/s), noise, and
    semantic voxelization of 64^3 map-frame sub-maps (ms each)."""
    check_generator(generator)
    check_trajectory_frames(frames, "--frames")
    if width < 16 or height < 16:
        raise UserError(f"--width and --height must be at least 16 (got {width}x{height})")
    check_image_size(width, height)
    # pyrender, trimesh and scipy load only for this command
    from sim_sensor.camera import DepthCamera, scannet_intrinsics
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


def register(speed_app: typer.Typer) -> None:
    speed_app.command("sim")(bench_sim)
