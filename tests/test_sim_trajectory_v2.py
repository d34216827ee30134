"""v2 scans keep v1's limits while varying: walk-throughs, standing spins, hand shake, looks up."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from sim_sensor.scene import Scene, build_scene
from sim_sensor.trajectory import default_frames, plan_trajectory
from sim_sensor.trajectory_base import FPS, Trajectory, trajectory_problems, yaw_of

SEEDS = range(12)


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {seed: build_scene(seed, "v2") for seed in SEEDS}


@pytest.fixture(scope="module")
def scans(scenes: dict[int, Scene]) -> dict[int, Trajectory]:
    return {seed: plan_trajectory(scene, 900) for seed, scene in scenes.items()}


@pytest.mark.parametrize("seed", SEEDS)
def test_v2_scans_keep_the_limits(scenes: dict[int, Scene], scans: dict[int, Trajectory], seed: int) -> None:
    scene, trajectory = scenes[seed], scans[seed]
    assert trajectory_problems(scene, trajectory) == []
    poses = trajectory.poses
    assert poses.shape == (900, 4, 4)
    np.testing.assert_allclose(trajectory.timestamps, np.arange(900) / FPS)
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ np.transpose(rotations, (0, 2, 1)), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    acceleration = np.linalg.norm(np.diff(trajectory.positions, 2, axis=0), axis=1) * FPS**2
    assert acceleration.max() < 1.0  # smooth, hand shake and all
    pitch = np.degrees(np.arcsin(poses[:, 2, 2]))
    assert -35.0 < pitch.min() and pitch.max() < 60.0 and np.median(pitch) < 0.0
    assert np.all(poses[:, 2, 1] < -0.5)  # never upside down
    assert 6.0 <= np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1).sum() <= 15.0


def _spins(trajectory: Trajectory) -> int:
    """Standing spins: the view turns a whole turn over less than 5 m of walking (a loop round a
    room is longer)."""
    yaw = yaw_of(trajectory.poses)
    walked = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trajectory.positions[:, :2], axis=0), axis=1))])
    later = np.searchsorted(walked, walked + 5.0)
    inside = later < len(yaw)
    return int((np.abs(yaw[later[inside]] - yaw[inside]) > 1.9 * math.pi).any())


def _looking_ahead(trajectory: Trajectory) -> float:
    """The median angle between where the camera goes and where it looks (horizontally)."""
    motion = np.diff(trajectory.positions[:, :2], axis=0)
    heading = np.arctan2(motion[:, 1], motion[:, 0])
    return float(np.median(np.abs((yaw_of(trajectory.poses)[1:] - heading + math.pi) % (2 * math.pi) - math.pi)))


def test_v2_scans_vary(scenes: dict[int, Scene], scans: dict[int, Trajectory]) -> None:
    trajectories = list(scans.values())
    assert sum(_spins(t) for t in trajectories) >= 2
    ahead = [_looking_ahead(t) for t in trajectories]
    assert min(ahead) < math.radians(35) and max(ahead) > math.radians(60)  # walk-throughs and surveys
    looks_up = [np.degrees(np.arcsin(t.poses[:, 2, 2])).max() > 20.0 for t in trajectories]
    assert sum(looks_up) >= 0.8 * len(trajectories)  # the first look up comes within 15 s
    for trajectory in trajectories:  # hand shake: wobbles of a few mm on top of the smooth walk
        height = trajectory.positions[:, 2]
        wobble = height - ndimage.gaussian_filter1d(height, FPS / 2, mode="nearest")
        assert 2e-4 < np.std(wobble[30:-30]) < 5e-3
    v1 = plan_trajectory(build_scene(0), 900)
    assert _spins(v1) == 0 and np.degrees(np.arcsin(v1.poses[:, 2, 2])).max() < 5.0  # v1 scans stay as they were


def test_v2_full_scan_and_longer_scans_begin_with_shorter(scenes: dict[int, Scene], scans: dict[int, Trajectory]) -> None:
    seed = max(scenes, key=lambda k: scenes[k].room.floor_area)
    scene = scenes[seed]
    frames = default_frames(scene)  # two rounds of the loop, and the spins on the way
    full = plan_trajectory(scene, frames)
    assert frames == len(plan_trajectory(scene)) and frames > 900
    assert trajectory_problems(scene, full) == []
    np.testing.assert_allclose(full.poses[:900], scans[seed].poses, atol=1e-9)
    loop = full.loop_xy
    walked = np.linalg.norm(np.diff(full.positions[:, :2], axis=0), axis=1).sum()
    assert walked >= 1.9 * np.linalg.norm(np.diff(loop, axis=0, append=loop[:1]), axis=1).sum()
    again = plan_trajectory(build_scene(3, "v2"), 300)
    np.testing.assert_array_equal(again.poses, plan_trajectory(scenes[3], 300).poses)
    assert not np.allclose(plan_trajectory(scenes[4], 300).poses, again.poses)
