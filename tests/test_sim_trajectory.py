"""Trajectories stay within ScanNet-like limits, for many rooms and for long scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_sensor.primitives import Primitive
from sim_sensor.scene import Scene, build_scene
from sim_sensor.trajectory import Trajectory, default_frames, plan_trajectory

# The rooms' scenes (the module fixture) take most of the time: the whole module is in `make test` only.
pytestmark = pytest.mark.slow

SEEDS = range(30)


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {seed: build_scene(seed) for seed in SEEDS}


def _ball_points(radius: float, count: int = 120) -> np.ndarray:
    """The centre and `count` points spread over a sphere (a Fibonacci lattice)."""
    k = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / count), math.pi * (1 + 5**0.5) * k
    sphere = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)
    return np.concatenate([np.zeros((1, 3)), radius * sphere, 0.5 * radius * sphere])


def _solid_within(primitives: tuple[Primitive, ...], centres: np.ndarray, radius: float) -> bool:
    """Whether any solid reaches into the balls of `radius` around the centres (sampled)."""
    points = (centres[:, None, :] + _ball_points(radius)[None]).reshape(-1, 3)
    return any(p.contains(points).any() for p in primitives)


def _check_limits(scene: Scene, trajectory: Trajectory, frames: int) -> None:
    poses = trajectory.poses
    assert poses.shape == (frames, 4, 4)
    np.testing.assert_allclose(trajectory.timestamps, np.arange(frames) / 30.0)
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ np.transpose(rotations, (0, 2, 1)), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    positions = poses[:, :3, 3]
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) * 30.0
    assert 0.2 <= speed.min() and speed.max() <= 0.5
    acceleration = np.linalg.norm(np.diff(positions, 2, axis=0), axis=1) * 900.0
    assert acceleration.max() < 1.0  # smooth: no jumps
    forward = poses[:, :3, 2]
    heading = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.degrees(np.abs(np.diff(heading))).max() * 30.0 < 30.0
    pitch = np.degrees(np.arcsin(forward[:, 2]))
    assert -35.0 < pitch.min() and pitch.max() < 5.0 and np.median(pitch) < -3.0  # slightly down
    down = poses[:, :3, 1]
    assert np.all(down[:, 2] < -0.8)  # upright: the image's down is the world's down
    assert 1.2 <= positions[:, 2].min() and positions[:, 2].max() <= 1.7
    assert scene.room.contains_xy(positions[:, :2]).all()
    assert not _solid_within(scene.primitives, positions[::15], 0.3)


@pytest.mark.parametrize("seed", SEEDS)
def test_trajectory_limits_hold(scenes: dict[int, Scene], seed: int) -> None:
    scene = scenes[seed]
    trajectory = plan_trajectory(scene, 900)
    _check_limits(scene, trajectory, 900)
    # It walks somewhere: 30 s at 0.2-0.5 m/s.
    assert 6.0 <= np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1).sum() <= 15.0


@pytest.mark.parametrize("seed", [0, 7, 13])
def test_long_trajectories_stay_valid_and_go_round(scenes: dict[int, Scene], seed: int) -> None:
    scene = scenes[seed]
    trajectory = plan_trajectory(scene, 4000)
    _check_limits(scene, trajectory, 4000)
    # Over two minutes it goes round the room: the path spans much of the room both ways.
    span = np.ptp(trajectory.positions[:, :2], axis=0)
    assert np.all(span > 0.35 * np.ptp(scene.room.extent_xy, axis=0))


def test_default_length_goes_round_the_loop_about_twice(scenes: dict[int, Scene]) -> None:
    scene = scenes[4]
    frames = default_frames(scene)
    trajectory = plan_trajectory(scene, frames)
    loop = trajectory.loop_xy
    perimeter = np.linalg.norm(np.diff(loop, axis=0, append=loop[:1]), axis=1).sum()
    walked = np.linalg.norm(np.diff(trajectory.positions[:, :2], axis=0), axis=1).sum()
    assert walked == pytest.approx(2 * perimeter, rel=0.03)
    assert frames == len(plan_trajectory(scene)) and frames > 900


def test_same_room_same_trajectory(scenes: dict[int, Scene]) -> None:
    again = plan_trajectory(build_scene(3), 300)
    np.testing.assert_array_equal(plan_trajectory(scenes[3], 300).poses, again.poses)
    assert not np.allclose(plan_trajectory(scenes[4], 300).poses, again.poses)
    # A longer trajectory begins with the shorter one.
    np.testing.assert_allclose(plan_trajectory(scenes[3], 600).poses[:300], again.poses, atol=1e-9)
