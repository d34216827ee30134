"""Hand-held scanning trajectories like ScanNet's: the walk through a room, of the planner its
generator scans with, at any camera speed.

Basic rooms (generator v1) get the survey round the room looking inward (trajectory_survey.py);
family rooms (v2) the varied scans: walk-throughs, standing spins, hand shake, looks up
(trajectory_varied.py). Both build on trajectory_base.py and neither on the other; the standing
spin, the other scan path, is trajectory_spin.py.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sim_sensor.scene import Scene
from sim_sensor.trajectory_base import FPS, Trajectory
from sim_sensor.trajectory_survey import plan_survey
from sim_sensor.trajectory_varied import plan_varied_scan


def default_frames(scene: Scene) -> int:
    """The length of a full scan of the room: FULL_SCAN_ROUNDS rounds of its loop."""
    return len(plan_trajectory(scene, None))


def plan_trajectory(scene: Scene, frames: int | None = None, speed: float = 1.0) -> Trajectory:
    """`frames` poses at 30 Hz for the room (None: a full scan); the same scene and length give
    the same poses, and a longer trajectory begins with the shorter one. v2 (family) rooms get the
    varied scans (trajectory_varied.py); v1 (basic) rooms the survey walk (trajectory_survey.py).
    speed: the same walk that many times faster (see `sped_up`)."""
    if frames is not None and frames < 1:
        raise ValueError(f"a trajectory needs at least one frame (got {frames})")
    if speed != 1.0:
        return sped_up(scene, frames, speed)
    if scene.generator != "v1":
        return plan_varied_scan(scene, frames)
    return plan_survey(scene, frames)


def sped_up(scene: Scene, frames: int | None, speed: float) -> Trajectory:
    """The room's walk `speed` times faster, still sampled at FPS: pose i is the walk's pose at time
    i * speed / FPS (positions interpolated linearly, orientations by slerp, between the walk's
    30 Hz poses; for a whole number k, exactly every k-th pose). A full scan (frames None) covers the
    same ground in 1 / speed of the frames. The walk's own limits (pace, yaw rate) are checked at
    speed 1; a faster camera exceeds them by design, as a faster hand-held scan would."""
    if not speed > 0 or not math.isfinite(speed):
        raise ValueError(f"the camera speed must be a factor > 0 (got {speed})")
    if frames is None:
        frames = max(1, int((len(plan_trajectory(scene, None)) - 1) / speed) + 1)
    walk = plan_trajectory(scene, int(math.ceil((frames - 1) * speed - 1e-9)) + 1)
    at = np.minimum(np.arange(frames) * speed, len(walk) - 1)  # in the walk's frames
    keys = np.arange(len(walk), dtype=np.float64)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = Slerp(keys, Rotation.from_matrix(walk.poses[:, :3, :3]))(at).as_matrix()
    for axis in range(3):
        poses[:, axis, 3] = np.interp(at, keys, walk.poses[:, axis, 3])
    return Trajectory(poses=poses, timestamps=np.arange(frames) / FPS, loop_xy=walk.loop_xy)
