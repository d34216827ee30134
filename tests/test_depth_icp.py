"""`--odometry depth-icp` (scfusion_ti/sensor/depth_icp.py): projective point-to-plane ICP against
keyframes, checked on the analytic box room's exactly rendered depth (the true poses known), on bad
depth, and through the odometry stage on a simulated walk."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti.config import OdometryConfig
from scfusion_ti.evaluation.trajectory import absolute_trajectory_error
from scfusion_ti.geometry import intrinsics_matrix, rotation_angle_deg
from scfusion_ti.sensor.depth_icp import (
    KEYFRAME_ANGLE_DEG,
    KEYFRAME_DISTANCE,
    DepthIcpOdometry,
    normal_map,
    se3_exp,
    solve_symmetric,
    usable_depth,
    vertex_map,
)
from scfusion_ti.testing.analytic_room import furnished_room, orbit_trajectory

WIDTH, HEIGHT = 320, 240
INTRINSICS = intrinsics_matrix(290.0, 290.0, 159.5, 119.5)
SETTINGS = OdometryConfig(method="depth-icp")


@pytest.fixture(scope="module")
def orbit() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The first 16 frames of a 120-frame orbit in the furnished room (3 degrees and 2.6 cm a
    frame): true camera-to-world poses and their exact depth."""
    room = furnished_room()
    poses = orbit_trajectory(120)[:16]
    return poses, [room.render_depth(pose, INTRINSICS, WIDTH, HEIGHT) for pose in poses]


def _estimate(depths: list[np.ndarray], first_pose: np.ndarray) -> dict[int, np.ndarray]:
    odometry = DepthIcpOdometry(SETTINGS)
    return {index: first_pose @ odometry.register(depth, INTRINSICS) for index, depth in enumerate(depths)}


def test_exact_depth_gives_the_true_trajectory(orbit) -> None:
    poses, depths = orbit
    estimated = _estimate(depths, poses[0])
    error = absolute_trajectory_error(estimated, dict(enumerate(poses)))
    standing_still = absolute_trajectory_error({index: poses[0] for index in range(len(poses))}, dict(enumerate(poses)))
    # The camera moves 0.4 m and turns 45 degrees; exact depth leaves only the pixel grid's error.
    assert standing_still.max_m > 0.3
    assert error.max_m < 0.005 and error.mean_deg < 0.2, error


def test_keyframes_follow_the_distance_and_angle_limits(orbit) -> None:
    poses, depths = orbit
    odometry = DepthIcpOdometry(SETTINGS)
    renewed = []
    for depth in depths:
        odometry.register(depth, INTRINSICS)
        renewed.append(odometry._keyframe_pose.copy())
    starts = [0] + [i for i in range(1, len(renewed)) if not np.array_equal(renewed[i], renewed[i - 1])]
    # 3 degrees a frame: a new keyframe every 4 frames (over 10 degrees), never a longer run.
    assert len(starts) >= 3 and all(b - a <= 4 for a, b in zip(starts, starts[1:])), starts
    relative = np.linalg.inv(poses[starts[0]]) @ poses[starts[1]]
    assert rotation_angle_deg(relative[:3, :3]) > KEYFRAME_ANGLE_DEG or np.linalg.norm(relative[:3, 3]) > KEYFRAME_DISTANCE


def test_a_frame_without_depth_keeps_the_constant_velocity_guess(orbit) -> None:
    poses, depths = orbit
    odometry = DepthIcpOdometry(SETTINGS)
    first, second = odometry.register(depths[0], INTRINSICS), odometry.register(depths[1], INTRINSICS)
    motion = np.linalg.inv(first) @ second
    coasted = odometry.register(np.zeros_like(depths[2]), INTRINSICS)  # all holes
    assert odometry.coasted == 1 and odometry.registered == 2
    np.testing.assert_allclose(coasted, second @ motion, atol=1e-12)
    # Registration goes on from there with the next good frame.
    recovered = odometry.register(depths[3], INTRINSICS)
    truth = np.linalg.inv(poses[0]) @ poses[3]
    assert np.linalg.norm(recovered[:3, 3] - truth[:3, 3]) < 0.005


def test_unusable_depth_values_become_holes() -> None:
    depth = np.array([[np.nan, np.inf, -np.inf, -1.0], [0.0, 0.05, 2.0, 7.0]], np.float32)
    cleaned = usable_depth(depth, 0.1, 6.0)
    assert cleaned.dtype == np.float32
    np.testing.assert_array_equal(cleaned, [[0, 0, 0, 0], [0, 0, 2.0, 0]])


def test_vertex_and_normal_maps_of_a_tilted_plane() -> None:
    # The plane z = 2 + 0.5 x (camera axes), seen by the camera: depth z(u) = 2 / (1 - 0.5 (u - cx) / fx).
    rows, columns = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    depth = (2.0 / (1.0 - 0.5 * (columns - INTRINSICS[0, 2]) / INTRINSICS[0, 0])).astype(np.float32)
    points, valid = vertex_map(depth, INTRINSICS, 4)
    assert valid.all() and points.shape == (HEIGHT // 4, WIDTH // 4, 3)
    np.testing.assert_allclose(points[..., 2], 2.0 + 0.5 * points[..., 0], atol=1e-5)
    expected = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])  # facing the camera (negative z)
    for offset in (1, 2):
        normals, usable = normal_map(points, valid, 0.5, offset)
        assert usable[offset:-offset, offset:-offset].all()
        assert not usable[:offset].any() and not usable[:, -offset:].any()
        np.testing.assert_allclose(normals[usable], np.broadcast_to(expected, normals[usable].shape), atol=1e-4)
    # A depth edge: no normal where a difference spans it.
    stepped = depth.copy()
    stepped[:, WIDTH // 2 :] += 1.0
    points, valid = vertex_map(stepped, INTRINSICS, 4)
    _, usable = normal_map(points, valid, 0.05 * 4, 2)
    edge = WIDTH // 8  # the grid column where the step starts
    assert not usable[5, edge - 2 : edge + 2].any() and usable[5, edge - 4] and usable[5, edge + 3]


def test_solve_symmetric_against_a_hand_computation() -> None:
    matrix = np.diag([2.0, 4.0, 1.0, 1.0, 8.0, 5.0])
    matrix[0, 1] = matrix[1, 0] = 1.0
    vector = np.array([3.0, 5.0, 1.0, 2.0, 8.0, 10.0])
    # The 2 x 2 block [[2, 1], [1, 4]] x = (3, 5): x = (1, 1); the rest divides by the diagonal.
    np.testing.assert_allclose(solve_symmetric(matrix, vector), [1.0, 1.0, 1.0, 2.0, 1.0, 2.0], atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        solve_symmetric(-np.eye(6), vector)


def test_se3_exp_is_rodrigues() -> None:
    transform = se3_exp(np.array([0.0, 0.0, np.pi / 2, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(transform[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(transform[:3, 3], [1.0, 2.0, 3.0])
    assert rotation_angle_deg(transform[:3, :3]) == pytest.approx(90.0)


def test_the_odometry_stage_follows_a_simulated_walk() -> None:
    """Noisy simulated Kinect depth of sim:0's walk, through the stage `scfusion run --odometry
    depth-icp` uses, against the recording's true poses."""
    from scfusion_ti.api import open_sequence
    from scfusion_ti.sensor.base import ReaderOptions
    from scfusion_ti.sensor.odometry import OdometryReader
    from scfusion_ti.sensor.registry import open_source

    recording = open_sequence("sim:0", sim_frames=20).root
    reader = OdometryReader(open_source(recording, ReaderOptions(poses=False)), SETTINGS)
    frames = list(reader)
    truth = open_source(recording, ReaderOptions()).recorded_poses()
    error = absolute_trajectory_error({index: pose for index, _, pose in reader.trajectory}, truth)
    assert len(frames) == 20 and reader.odometry.registered == 20
    assert "depth-icp" in reader.describe()
    # KISS-ICP's test on the same frames allows 5 cm; depth-icp holds a few millimetres here.
    assert error.rmse_m < 0.01 and error.path_m > 0.1, error


def test_a_frame_that_cannot_be_aligned_never_gives_a_non_finite_pose(orbit) -> None:
    poses, depths = orbit
    odometry = DepthIcpOdometry(SETTINGS)
    odometry.register(depths[0], INTRINSICS)
    broken = INTRINSICS.copy()
    broken[0, 0] = 0.0  # every back-projected point at infinity
    pose = odometry.register(depths[1], broken)
    assert np.all(np.isfinite(pose)) and odometry.coasted == 1
    recovered = odometry.register(depths[2], INTRINSICS)
    truth = np.linalg.inv(poses[0]) @ poses[2]
    assert np.linalg.norm(recovered[:3, 3] - truth[:3, 3]) < 0.01
