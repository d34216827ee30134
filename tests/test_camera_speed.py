"""A faster camera along the same walk: the simulator's trajectory speed (`--camera-speed`, the
profile's `--sweep speed=`), checked against the speed-1 walk it is resampled from."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scfusion_ti.errors import UserError
from sim_sensor.scene import build_scene
from sim_sensor.trajectory import plan_trajectory


@pytest.fixture(scope="module")
def scene():
    return build_scene(3)


def test_twice_as_fast_is_every_second_pose_of_the_walk(scene) -> None:
    walk = plan_trajectory(scene, 199)
    fast = plan_trajectory(scene, 100, speed=2.0)
    np.testing.assert_allclose(fast.poses, walk.poses[::2], atol=1e-9)
    np.testing.assert_allclose(fast.timestamps, np.arange(100) / 30.0)  # still 30 Hz


def test_a_fractional_speed_interpolates_between_the_walks_poses(scene) -> None:
    walk = plan_trajectory(scene, 151)
    fast = plan_trajectory(scene, 101, speed=1.5)
    np.testing.assert_allclose(fast.poses[::2], walk.poses[::3], atol=1e-9)  # frame 2i is the walk's 3i
    halfway = 0.5 * (walk.poses[1:-1:3, :3, 3] + walk.poses[2::3, :3, 3])  # frame 2i+1 at the walk's 3i+1.5
    np.testing.assert_allclose(fast.poses[1::2, :3, 3], halfway[: len(fast.poses[1::2])], atol=1e-9)
    rotations = fast.poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ np.transpose(rotations, (0, 2, 1)), np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-9)
    # The slerp's rotation halfway is as far (in angle) from either neighbour of the walk.
    before, after, middle = (Rotation.from_matrix(m) for m in (walk.poses[1, :3, :3], walk.poses[2, :3, :3],
                                                               fast.poses[1, :3, :3]))
    assert (before.inv() * middle).magnitude() == pytest.approx((middle.inv() * after).magnitude(), abs=1e-9)


def test_the_camera_covers_speed_times_the_distance_per_frame(scene) -> None:
    walk_steps = np.linalg.norm(np.diff(plan_trajectory(scene, 601).poses[:, :3, 3], axis=0), axis=1)
    fast_steps = np.linalg.norm(np.diff(plan_trajectory(scene, 241, speed=2.5).poses[:, :3, 3], axis=0), axis=1)
    assert fast_steps.sum() == pytest.approx(walk_steps.sum(), rel=0.01)  # the same 600 walk frames' path
    assert np.median(fast_steps) == pytest.approx(2.5 * np.median(walk_steps), rel=0.1)


def test_a_full_scan_at_twice_the_speed_takes_half_the_frames(scene) -> None:
    full = len(plan_trajectory(scene))
    assert len(plan_trajectory(scene, None, speed=2.0)) == (full - 1) // 2 + 1


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan"), float("inf")])
def test_a_speed_must_be_a_positive_factor(scene, speed: float) -> None:
    with pytest.raises(ValueError, match="factor > 0"):
        plan_trajectory(scene, 10, speed=speed)


def test_the_cache_keeps_each_speed_apart_and_speed_one_as_before() -> None:
    from sim_sensor import cache
    from sim_sensor.recording_spec import RecordingSpec

    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, speed=1.0)) == "v1_room3_20f_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, speed=2.0)) == "v1_room3_20f_speed2x_noisy_640x480"
    assert cache.recording_key(RecordingSpec(3, 20, True, 640, 480, speed=1.5)) == "v1_room3_20f_speed1.5x_noisy_640x480"


def test_camera_speed_option_is_checked_before_anything_renders() -> None:
    from runners.options import parse_camera_speed

    assert parse_camera_speed(None, "sim:0") == {}
    assert parse_camera_speed(1.0, "sim:0") == {}  # the default recording, not a copy of it
    assert parse_camera_speed(1.5, "sim:0") == {"speed": 1.5}
    with pytest.raises(UserError, match="sim: sources only"):
        parse_camera_speed(2.0, "/data/scan")
    with pytest.raises(UserError, match="factor > 0"):
        parse_camera_speed(0.0, "sim:0")


def test_a_recordings_speed_sweep_takes_whole_numbers_only() -> None:
    from runners.profile_cmd import _check_speeds

    _check_speeds(("1.5", "2"), "sim:0")  # the simulator renders any speed
    _check_speeds(("1", "3"), "/data/scan")
    with pytest.raises(UserError, match="whole number"):
        _check_speeds(("1.5",), "/data/scan")
