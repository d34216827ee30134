"""The basic rooms' scans (generator v1), like ScanNet's: a smooth walk round the room looking inward.

The walk follows a loop through the free floor (trajectory_base.walk_loop). The camera looks
towards the room's centre with slow swings to the sides (so parts of the scan look at walls),
pitched slightly down, at eye height, with height, pitch and swings on periods unrelated to the
loop, so later rounds see the room from other views. It slows down where the view turns fast or
the path bends, so the yaw rate and the sideways acceleration stay bounded.
"""

from __future__ import annotations

import numpy as np

from sim_sensor.scene import TRAJECTORY_STREAM, Scene
from sim_sensor.trajectory_base import (
    FPS,
    STEP,
    LoopPath,
    Trajectory,
    camera_poses,
    curvature_of,
    speed_along,
    trajectory_problems,
    walk_loop,
    walk_setup,
    wave,
    yaw_along,
)


def plan_survey(scene: Scene, frames: int | None = None) -> Trajectory:
    """`frames` poses at 30 Hz of the survey walk round the room (None: a full scan, two rounds of
    its loop); the same scene and length give the same poses, and a longer trajectory begins with
    the shorter one. Raises RuntimeError where the walk breaks the limits (trajectory_problems)."""
    if frames is not None and frames < 1:
        raise ValueError(f"a trajectory needs at least one frame (got {frames})")
    rng = np.random.default_rng((scene.seed, TRAJECTORY_STREAM))
    loop = walk_loop(scene, float(rng.choice([0.6, 0.7, 0.8])))
    loop, path, full_scan, distance = walk_setup(loop, frames, rng)
    yaw = yaw_along(path, distance, scene.room.centroid_xy(), rng)
    speed = speed_along(distance, yaw, _curvature(path, distance), rng)
    elapsed = np.concatenate([[0.0], np.cumsum(STEP / speed[:-1])])
    if frames is None:
        frames = int(np.interp(full_scan, distance, elapsed) * FPS) + 1
    times = np.arange(frames) / FPS
    travelled = np.interp(times, elapsed, distance)
    poses = _poses(path.at(travelled), np.interp(travelled, distance, yaw), times, rng)
    trajectory = Trajectory(poses=poses, timestamps=times, loop_xy=loop)
    problems = trajectory_problems(scene, trajectory)
    if problems:
        raise RuntimeError(f"room {scene.seed}: trajectory planning failed: {problems[0]}")
    return trajectory


def _curvature(path: LoopPath, distance: np.ndarray) -> np.ndarray:
    return curvature_of(path.at(distance))


def _poses(xy: np.ndarray, yaw: np.ndarray, times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world poses (OpenCV axes) from positions, yaw, and slow height, pitch and roll changes."""
    height = float(rng.uniform(1.33, 1.55)) + wave(rng, times, float(rng.uniform(0.03, 0.12)), (12.0, 25.0))
    pitch = float(rng.uniform(-0.38, -0.12)) + wave(rng, times, float(rng.uniform(0.05, 0.15)), (8.0, 16.0))
    roll = wave(rng, times, float(rng.uniform(0.0, 0.04)), (5.0, 10.0))
    return camera_poses(xy, height, yaw, pitch, roll)
