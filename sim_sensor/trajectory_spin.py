"""Standing-spin scans: the camera stays at one spot of the free floor and turns on the spot.

The second scan path beside the hand-held walk (trajectory.py): a person stands where the floor
is roomiest near the middle of the room, holds the camera at eye height and turns round at a
steady SPIN_PERIOD per turn, looking slightly down with a gentle nod (one up-and-down per turn),
for as many frames as asked (the turns repeat). The camera turns about its own centre, so its
position never changes; poses follow the walk's conventions (camera-to-world, OpenCV axes, world
z up). Everything but the spot (eye height, starting heading) is drawn from the room's own
random stream, so the same room and length give the same poses, and a longer spin begins with
the shorter one. At 60 deg/s it turns twice as fast as the walk's yaw-rate bound and does not
walk at all, so the walk's limits (trajectory_base.trajectory_problems) do not apply; the spot's own
checks do (standing_spot, _check_spot).
"""

from __future__ import annotations

import math

import numpy as np

from sim_sensor.primitives import distance_to_primitives
from sim_sensor.scene import GENERATORS, TRAJECTORY_STREAM, Scene
from sim_sensor.trajectory_base import FPS, MIN_CLEARANCE, PATH_CLEARANCE, Trajectory, camera_poses, plan_field

SPIN_PERIOD = 6.0  # s per full turn: 60 deg/s, 180 frames at 30 Hz
SPIN_PITCH = math.radians(-10.0)  # the mean pitch: slightly down, so the floor and furniture tops are seen
SPIN_NOD = math.radians(10.0)  # the pitch swings this far either side, once per turn
SPIN_HEIGHT = (1.33, 1.55)  # m: the walk's eye heights (trajectory_survey._poses)
SPOT_CLEARANCE = PATH_CLEARANCE  # m: the least clearance a standing spot may have, as for the varied scans' spins
ROOMY = 1.0  # m: clearance beyond this counts no more, so the spot nearest the centre wins among roomy ones
SPOT_TIE = 0.05  # m: clearances this close to the best count as equal, so raster noise never pulls the spot aside
FULL_SCAN_TURNS = 2
SPIN_STREAM = 10  # a sub-stream of the trajectory stream, apart from the varied scans' (1-3)


def frames_per_turn() -> int:
    """Frames at FPS for one full turn (180)."""
    return int(round(SPIN_PERIOD * FPS))


def plan_spin(scene: Scene, frames: int | None = None, speed: float = 1.0) -> Trajectory:
    """`frames` poses at 30 Hz of a standing spin in the room (None: a full scan, FULL_SCAN_TURNS
    turns, back to the first view). speed: the same spin that many times faster, as
    trajectory.sped_up does for the walk (pose i is the spin's at time i * speed / FPS; a full
    scan takes 1 / speed of the frames). Raises RuntimeError where no spot is roomy enough."""
    if frames is not None and frames < 1:
        raise ValueError(f"a trajectory needs at least one frame (got {frames})")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"the camera speed must be a factor > 0 (got {speed})")
    if frames is None:
        frames = int(FULL_SCAN_TURNS * frames_per_turn() / speed + 1e-9) + 1
    spot = standing_spot(scene)
    rng = np.random.default_rng((scene.seed, TRAJECTORY_STREAM, GENERATORS.index(scene.generator), SPIN_STREAM))
    height, heading = float(rng.uniform(*SPIN_HEIGHT)), float(rng.uniform(0.0, 2 * math.pi))
    times = np.arange(frames) / FPS
    turned = 2 * math.pi * times * speed / SPIN_PERIOD  # counter-clockwise seen from above
    yaw, pitch = heading + turned, SPIN_PITCH + SPIN_NOD * np.sin(turned)
    poses = camera_poses(np.tile(spot, (frames, 1)), np.full(frames, height), yaw, pitch, np.zeros(frames))
    _check_spot(scene, spot, height)
    return Trajectory(poses=poses, timestamps=times, loop_xy=spot[None].copy())


def standing_spot(scene: Scene) -> np.ndarray:
    """(2,) xy of the spot to spin on: among the cells of the free floor with the most clearance
    (counted up to ROOMY, within SPOT_TIE of the best), the one nearest the room's centroid.
    Deterministic: no draws."""
    raster, field = plan_field(scene)
    best = float(min(field.max(), ROOMY))
    if best < SPOT_CLEARANCE:
        raise RuntimeError(f"room {scene.seed}: no spot to spin on: the free floor keeps at most {best:.2f} m "
                           f"from obstacles (a standing spin needs {SPOT_CLEARANCE} m)")
    centres = raster.centres()
    far = np.linalg.norm(centres - scene.room.centroid_xy(), axis=-1)
    far[field < max(best - SPOT_TIE, SPOT_CLEARANCE)] = np.inf
    return centres[np.unravel_index(int(np.argmin(far)), far.shape)].astype(np.float64)


def _check_spot(scene: Scene, spot: np.ndarray, height: float) -> None:
    """The exact checks behind the raster's lower bound: in the room, and the camera clear of every
    solid (also those above or below the obstacle band that the raster considers)."""
    if not scene.room.contains_xy(spot[None]).all():
        raise RuntimeError(f"room {scene.seed}: the spinning spot {spot.round(2).tolist()} is outside the room")
    nearest = float(distance_to_primitives(np.array([[*spot, height]]), scene.primitives).min())
    if nearest < MIN_CLEARANCE:
        raise RuntimeError(f"room {scene.seed}: the spinning camera comes {nearest:.3f} m from a surface "
                           f"(< {MIN_CLEARANCE})")
