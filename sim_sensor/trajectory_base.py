"""What the trajectory planners share: the Trajectory, ScanNet-like limits and their check, the loop
through the free floor, where the camera looks and how fast it walks, and camera poses.

The hand-held walks (trajectory_survey.py, the basic rooms' survey round the room, and
trajectory_varied.py, the family rooms' varied scans) and the standing spin (trajectory_spin.py)
build on this module and on no other planner; trajectory.py picks a room's walk.

The walk follows a loop through the free floor: the outline of the region at least a chosen
clearance (0.6-0.8 m, less where the room is tight) from every obstacle, rounded, smoothed,
and repeated as often as the length asks. It slows down where the view turns fast or the path
bends, so the yaw rate and the sideways acceleration stay bounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline
from skimage import measure

from sim_sensor.freespace import FloorRaster, clearance, floor_raster, obstacle_mask, sample
from sim_sensor.primitives import distance_to_primitives
from sim_sensor.scene import Scene

FPS = 30.0
EYE_HEIGHT = (1.2, 1.7)
SPEED = (0.2, 0.5)  # m/s
MAX_YAW_RATE = math.radians(30.0)
MIN_CLEARANCE = 0.3  # camera centre to any surface (m)

PLAN_CELL = 0.025
LOOP_LEVELS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5)  # candidate clearances of the walked loop, widest first
LOOP_COVERAGE = 0.9  # the loop must pass within reach of this share of the walkable floor
LOOP_REACH = 1.0
LOOP_ROUNDING = (0.3, 0.15)  # the loop turns no tighter than this where it rounds a corner (tried in turn)
SMOOTHING = (0.3, 0.15, 0.05)  # loop smoothing (m), tried in turn until the loop keeps its clearance
PATH_CLEARANCE = 0.45  # planned loop to any obstacle, in plan (before the exact check)
BASE_TURN = 1.3  # rad/m: the inward-looking yaw is smoothed until it turns at most this fast per metre
SWING_TURN = 0.7  # rad/m: the most the side swings add
YAW_MARGIN = 0.85  # of MAX_YAW_RATE, for the speed limit
MAX_SIDEWAYS_ACCELERATION = 0.5  # m/s^2: walking slows down in tight bends
STEP = 0.01  # arc-length resolution (m)
FULL_SCAN_ROUNDS = 2


@dataclass(frozen=True)
class Trajectory:
    poses: np.ndarray  # (N, 4, 4) camera-to-world, OpenCV axes
    timestamps: np.ndarray  # (N,) seconds
    loop_xy: np.ndarray  # (M, 2) the loop walked

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


def walk_setup(loop: np.ndarray, frames: int | None,
               rng: np.random.Generator) -> tuple[np.ndarray, "LoopPath", float, np.ndarray]:
    """The loop walked either way from a random start (two draws of `rng`, in this order): the
    reordered loop, its path, the length of a full scan and the distances, STEP apart, that a
    trajectory of `frames` frames (None: a full scan) may walk."""
    if rng.random() < 0.5:
        loop = loop[::-1]
    loop = np.roll(loop, -int(rng.integers(len(loop))), axis=0)
    path = LoopPath(loop)
    full_scan = FULL_SCAN_ROUNDS * path.perimeter
    reach = full_scan if frames is None else (frames - 1) / FPS * SPEED[1]
    return loop, path, full_scan, np.arange(0.0, reach + 1.0, STEP)


# --- the loop ------------------------------------------------------------------------------------


def plan_field(scene: Scene) -> tuple[FloorRaster, np.ndarray]:
    """The planning raster over the room and the clearance (m) from each of its cells to the obstacles."""
    raster = floor_raster(scene.room, PLAN_CELL, margin=0.3)
    return raster, clearance(obstacle_mask(scene.room, raster, scene.primitives), raster)


def walk_loop(
    scene: Scene,
    preferred_clearance: float = 0.7,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
    coverage_wanted: float = LOOP_COVERAGE,
) -> np.ndarray:
    """(M, 2) closed loop (first point not repeated) about 5 cm apart through the free floor,
    `preferred_clearance` from obstacles or, where the room is too tight for that, less; only
    through the floor where `keep` (of (..., 2) points) holds, if given."""
    raster, field = plan_field(scene)
    walkable = _largest(field >= LOOP_LEVELS[-1])
    if not walkable.any():
        raise RuntimeError(f"room {scene.seed}: no walkable floor")
    lower = [lv for lv in LOOP_LEVELS if lv < preferred_clearance]
    higher = [lv for lv in reversed(LOOP_LEVELS) if lv > preferred_clearance]
    allowed = walkable if keep is None else walkable & keep(raster.centres())
    best: tuple[float, np.ndarray] | None = None
    for level in [preferred_clearance, *lower, *higher]:
        for rounding in LOOP_ROUNDING:
            region, coverage = _loop_region(field, raster, walkable, level, rounding, allowed)
            if region is None:
                continue
            loop = _loop_around(region, field, raster)
            if loop is not None and coverage >= coverage_wanted:
                return loop
            if loop is not None and (best is None or coverage > best[0]):
                best = (coverage, loop)
    if best is None:
        raise RuntimeError(f"room {scene.seed}: found no loop through the free floor")
    return best[1]


def _loop_around(region: np.ndarray, field: np.ndarray, raster: FloorRaster) -> np.ndarray | None:
    """The region's outline, smoothed as much as the clearance allows (None: it does not)."""
    contour = max(measure.find_contours(region.astype(np.float32), 0.5), key=len)
    xy = np.asarray(raster.origin) + (contour + 0.5) * raster.cell
    for sigma in SMOOTHING:
        loop = _smooth_closed(xy, sigma)
        if sample(field, raster, loop).min() >= PATH_CLEARANCE:
            return loop
    return None


def _loop_region(
    field: np.ndarray, raster: FloorRaster, walkable: np.ndarray, level: float, rounding: float, allowed: np.ndarray
) -> tuple[np.ndarray | None, float]:
    """The `allowed` free floor at least `level` from obstacles with its narrow spikes removed (an
    opening by a disk of radius `rounding`), and the share of the walkable floor within reach of it."""
    core = _largest(allowed & (field >= level))
    if not core.any():
        return None, 0.0
    eroded = ndimage.distance_transform_edt(core) * raster.cell > rounding
    opened = _largest(ndimage.distance_transform_edt(~eroded) * raster.cell <= rounding)
    if not opened.any():
        return None, 0.0
    reach = ndimage.distance_transform_edt(~opened) * raster.cell
    return opened, float((reach[walkable] <= level - LOOP_LEVELS[-1] + LOOP_REACH).mean())


def _largest(mask: np.ndarray) -> np.ndarray:
    components, count = ndimage.label(mask)
    if count == 0:
        return mask
    sizes = np.bincount(components.ravel())[1:]
    return components == int(np.argmax(sizes)) + 1


def _smooth_closed(xy: np.ndarray, sigma: float, spacing: float = 0.05) -> np.ndarray:
    """Resample a closed polyline evenly, then low-pass it with a periodic Gaussian of `sigma` metres."""
    if np.allclose(xy[0], xy[-1]):
        xy = xy[:-1]
    loop = _resample_closed(xy, spacing)
    if sigma > 0:
        loop = ndimage.gaussian_filter1d(loop, sigma / spacing, axis=0, mode="wrap")
    return _resample_closed(loop, spacing)


def _resample_closed(xy: np.ndarray, spacing: float) -> np.ndarray:
    closed = np.concatenate([xy, xy[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    count = max(8, int(round(arc[-1] / spacing)))
    targets = np.linspace(0.0, arc[-1], count, endpoint=False)
    return np.stack([np.interp(targets, arc, closed[:, k]) for k in range(2)], axis=1)


class LoopPath:
    """A periodic cubic spline through the loop, parametrised by arc length."""

    def __init__(self, loop: np.ndarray) -> None:
        closed = np.concatenate([loop, loop[:1]])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        coarse = CubicSpline(arc, closed, bc_type="periodic")
        # One more pass with the spline's own arc length, so that speed along it is exact.
        fine = np.linspace(0.0, arc[-1], 20 * len(loop) + 1)
        points = coarse(fine)
        true_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        knots = np.linspace(0.0, true_arc[-1], 4 * len(loop) + 1)
        resampled = coarse(np.interp(knots, true_arc, fine))
        resampled[-1] = resampled[0]
        self.perimeter = float(true_arc[-1])
        self._spline = CubicSpline(knots, resampled, bc_type="periodic")

    def at(self, distance: np.ndarray) -> np.ndarray:
        return self._spline(np.mod(distance, self.perimeter))

    def direction(self, distance: np.ndarray) -> np.ndarray:
        """Unit tangents (N, 2) at the distances."""
        tangent = self._spline(np.mod(distance, self.perimeter), 1)
        return tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)


# --- where it looks, how fast it walks -----------------------------------------------------------


def yaw_along(path: LoopPath, distance: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Unwrapped yaw at each travelled distance: towards `target`, smoothed, plus side swings."""
    lap, lap_step = lap_distances(path)
    towards = target - path.at(np.append(lap, path.perimeter))
    return yaw_following(path, distance, np.unwrap(np.arctan2(towards[:, 1], towards[:, 0])), lap, lap_step, rng)


def lap_distances(path: LoopPath) -> tuple[np.ndarray, float]:
    """Distances along one lap, and their spacing: whole steps per lap, so that periodic residuals close up exactly."""
    samples = int(math.ceil(path.perimeter / STEP))
    return np.linspace(0.0, path.perimeter, samples, endpoint=False, retstep=True)


def yaw_following(
    path: LoopPath, distance: np.ndarray, raw: np.ndarray, lap: np.ndarray, lap_step: float, rng: np.random.Generator
) -> np.ndarray:
    """Unwrapped yaw at each travelled distance that follows `raw` (the unwrapped yaw wanted at the
    lap's distances and once more at its end), smoothed, plus side swings."""
    # Back at the start the view has turned a whole number of times (once round a loop that encloses the target).
    turns = round((raw[-1] - raw[0]) / (2 * math.pi))
    raw = raw[:-1]
    trend = 2 * math.pi * turns / path.perimeter
    residual = raw - raw[0] - trend * lap
    base = _smooth_periodic_until(residual, trend, lap_step)
    periodic = np.interp(np.mod(distance, path.perimeter), np.append(lap, path.perimeter), np.append(base, base[0]))
    base_yaw = raw[0] + trend * distance + periodic
    budget = max(0.0, min(SWING_TURN, BASE_TURN + SWING_TURN - _max_turn(base, trend, lap_step)))
    return base_yaw + _swings(distance, budget, rng)


def _smooth_periodic_until(residual: np.ndarray, trend: float, step: float) -> np.ndarray:
    """The residual smoothed just enough to turn at most BASE_TURN; zero (turning evenly) if it cannot be."""
    for sigma in (0.3, 0.6, 1.0, 1.5, 2.5, 4.0):
        smooth = ndimage.gaussian_filter1d(residual, sigma / step, mode="wrap")
        if _max_turn(smooth, trend, step) <= BASE_TURN:
            return smooth
    return np.zeros_like(residual)


def _max_turn(residual: np.ndarray, trend: float, step: float) -> float:
    """The fastest turn (rad/m) of trend + residual, the residual being periodic."""
    slope = (np.roll(residual, -1) - np.roll(residual, 1)) / (2 * step)
    return float(np.abs(slope + trend).max())


def _swings(distance: np.ndarray, budget: float, rng: np.random.Generator) -> np.ndarray:
    """Two slow sinusoidal swings of the view to the side, turning at most `budget` rad/m together."""
    swing = np.zeros_like(distance)
    for amplitude_range, share in (((0.2, 0.4), 0.45), ((0.3, 0.7), 0.55)):
        amplitude = float(rng.uniform(*amplitude_range))
        turn = budget * share
        if turn <= 0:
            continue
        wavelength = 2 * math.pi * amplitude / turn
        swing += amplitude * np.sin(2 * math.pi * distance / wavelength + rng.uniform(0, 2 * math.pi))
    return swing


def curvature_of(xy: np.ndarray) -> np.ndarray:
    """Curvature (1/m) of a path sampled every STEP metres."""
    velocity = np.gradient(xy, STEP, axis=0)
    acceleration = np.gradient(velocity, STEP, axis=0)
    cross = np.abs(velocity[:, 0] * acceleration[:, 1] - velocity[:, 1] * acceleration[:, 0])
    return cross / np.maximum(np.linalg.norm(velocity, axis=1) ** 3, 1e-9)


def speed_along(distance: np.ndarray, yaw: np.ndarray, curvature: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Walking speed at each distance: a slowly varying pace, slower where the view turns fast
    and where the path bends tightly."""
    pace = float(rng.uniform(0.28, 0.36)) + 0.06 * np.sin(
        2 * math.pi * distance / float(rng.uniform(3.0, 6.0)) + rng.uniform(0, 2 * math.pi)
    )
    turn = np.abs(np.gradient(yaw, STEP))
    limit = np.minimum(
        YAW_MARGIN * MAX_YAW_RATE / np.maximum(turn, 1e-6), np.sqrt(MAX_SIDEWAYS_ACCELERATION / np.maximum(curvature, 1e-6))
    )
    speed = np.minimum(pace, limit)
    # A minimum filter then a Gaussian no wider than it: smooth, and never above the limit.
    window = int(round(0.4 / STEP))
    speed = ndimage.minimum_filter1d(speed, 2 * window + 1, mode="nearest")
    speed = ndimage.gaussian_filter1d(speed, window / 4.0, mode="nearest", truncate=4.0)
    return np.clip(speed, SPEED[0] + 0.01, SPEED[1] - 0.04)


def wave(rng: np.random.Generator, times: np.ndarray, amplitude: float, period_range: tuple[float, float]) -> np.ndarray:
    """A sinusoid of `amplitude` over `times`, with a random period in `period_range` and a random phase."""
    period = float(rng.uniform(*period_range))
    return amplitude * np.sin(2 * math.pi * times / period + rng.uniform(0, 2 * math.pi))


def camera_poses(xy: np.ndarray, height: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses (OpenCV axes) at positions (xy, height), looking along
    `yaw` (about z, from x), `pitch` (up positive) and turned by `roll` about the optical axis."""
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    level_right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=1)
    level_down = np.cross(forward, level_right)
    right = np.cos(roll)[:, None] * level_right + np.sin(roll)[:, None] * level_down
    down = -np.sin(roll)[:, None] * level_right + np.cos(roll)[:, None] * level_down
    poses = np.tile(np.eye(4), (len(yaw), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, down, forward
    poses[:, :2, 3], poses[:, 2, 3] = xy, height
    return poses


# --- checks --------------------------------------------------------------------------------------


def yaw_of(poses: np.ndarray) -> np.ndarray:
    """Unwrapped heading of the optical axis in the horizontal plane."""
    forward = poses[:, :3, 2]
    return np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))


def trajectory_problems(scene: Scene, trajectory: Trajectory) -> list[str]:
    """Which ScanNet-like limits the trajectory breaks (empty: none)."""
    positions = trajectory.positions
    problems: list[str] = []
    dt = np.diff(trajectory.timestamps)
    if len(positions) > 1:
        speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt
        if speed.min() < SPEED[0] or speed.max() > SPEED[1]:
            problems.append(f"speed {speed.min():.3f}..{speed.max():.3f} m/s outside {SPEED}")
        yaw_rate = np.abs(np.diff(yaw_of(trajectory.poses))) / dt
        if yaw_rate.max() > MAX_YAW_RATE:
            problems.append(f"yaw rate {math.degrees(yaw_rate.max()):.1f} deg/s above 30")
    heights = positions[:, 2]
    if heights.min() < EYE_HEIGHT[0] or heights.max() > EYE_HEIGHT[1]:
        problems.append(f"eye height {heights.min():.2f}..{heights.max():.2f} m outside {EYE_HEIGHT}")
    if not scene.room.contains_xy(positions[:, :2]).all():
        problems.append("camera leaves the room")
    nearest = distance_to_primitives(positions, scene.primitives).min()
    if nearest < MIN_CLEARANCE:
        problems.append(f"camera comes {nearest:.3f} m from a surface (< {MIN_CLEARANCE})")
    return problems
