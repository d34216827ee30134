"""The family rooms' scans (generator v2): the basic rooms' hand-held walk (trajectory_survey.py),
varied: walk-throughs, standing spins, hand shake, and looks up at the ceiling now and then.

Each room's scan draws its style from the seed. A survey walks the basic walk's loop round the
room looking towards its middle; a walk-through walks a loop through the middle of the room (the
outline of the free floor on one side of a random line across it) looking where it goes. Every few
metres the walker may stop for a standing spin: turning on the spot, the camera held out at arm's
length goes once round a small circle beside the path and sees the room all round. Hand shake
adds small fast wobbles of the position (across the path and up and down only, so the speed
stays within bounds) and of the view; now and then the camera tilts up to the ceiling for a few
seconds. All of the basic walk's limits (trajectory_base.trajectory_problems) hold, and a longer
trajectory begins with the shorter one: spins, looks up and shake are drawn in order along the
path and in time, each from its own random stream. Built on trajectory_base.py, as the survey is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_sensor.freespace import FloorRaster, sample
from sim_sensor.scene import GENERATORS, TRAJECTORY_STREAM, Scene, stream
from sim_sensor.trajectory_base import (
    FPS,
    PATH_CLEARANCE,
    STEP,
    LoopPath,
    Trajectory,
    camera_poses,
    curvature_of,
    lap_distances,
    plan_field,
    speed_along,
    trajectory_problems,
    walk_loop,
    walk_setup,
    wave,
    yaw_along,
    yaw_following,
)

WALK_THROUGH = 0.6  # share of rooms scanned by walking through them rather than round them
WALK_THROUGH_COVERAGE = 0.4  # a walk-through's loop passes within reach of this share of the floor ...
WALK_THROUGH_LENGTH = 5.0  # ... and is at least this long (m), or the room is surveyed instead
LOOK_ASIDE = 0.5  # rad: a walk-through looks ahead, turned up to this far to one side
SPIN_RADIUS = (0.55, 0.7)  # m: turning 1/r rad per metre, so walking pace keeps the yaw rate in bounds
SPIN_FIRST, SPIN_GAP = (2.0, 8.0), (6.0, 18.0)  # m walked before the first chance of a spin, between chances
SPIN_CHANCE = 0.7
LOOK_UP_FIRST, LOOK_UP_GAP = (3.0, 15.0), (10.0, 30.0)  # s before the first look up, between looks up
LOOK_UP_PITCH = (math.radians(25.0), math.radians(55.0))
LOOK_UP_RISE, LOOK_UP_HOLD = (2.0, 3.0), (1.0, 3.0)  # s: tilting up (and back down), looking at the ceiling
SHAKE_POSITION = 0.003  # m: the most the hand shakes the camera, across the path and up and down
SHAKE_ANGLE = math.radians(0.25)  # ... and its view (yaw, pitch, roll)
SHAKE_HZ = (0.5, 2.0)
SHAKE_WAVES = 3  # sinusoids per shaken quantity
# Sub-streams of the trajectory stream, so that the events of one kind do not move the others.
SPIN_STREAM, LOOK_UP_STREAM, SHAKE_STREAM = 1, 2, 3


@dataclass(frozen=True)
class _Spin:
    index: int  # where along the walk (in STEPs) it starts and ends
    xy: np.ndarray  # (n, 2) the circle, from the walk's point round to just before it
    turn: np.ndarray  # (n,) the yaw turned since the spin began
    sign: int  # +1 counter-clockwise, -1 clockwise


def plan_varied_scan(scene: Scene, frames: int | None = None) -> Trajectory:
    """`frames` poses at 30 Hz for a family (v2) room (None: a full scan, two rounds of its loop and the
    spins on the way). Raises RuntimeError where no scan keeps to the limits."""
    if frames is not None and frames < 1:
        raise ValueError(f"a trajectory needs at least one frame (got {frames})")
    trajectory = _plan(scene, frames, spins_allowed=True)
    problems = trajectory_problems(scene, trajectory)
    if problems:  # a spin too near something tall, say: walk without spins
        trajectory = _plan(scene, frames, spins_allowed=False)
        problems = trajectory_problems(scene, trajectory)
    if problems:
        raise RuntimeError(f"room {scene.seed}: trajectory planning failed: {problems[0]}")
    return trajectory


def _sub_stream(scene: Scene, kind: int) -> np.random.Generator:
    return np.random.default_rng((scene.seed, TRAJECTORY_STREAM, GENERATORS.index(scene.generator), kind))


def _plan(scene: Scene, frames: int | None, spins_allowed: bool) -> Trajectory:
    rng = stream(scene.seed, TRAJECTORY_STREAM, scene.generator)
    raster, field = plan_field(scene)
    preferred = float(rng.choice([0.6, 0.7, 0.8]))
    walk_through = rng.random() < WALK_THROUGH
    line = (rng.uniform(-0.5, 0.5, size=2), float(rng.uniform(0, 2 * math.pi)))  # through the room's middle
    aside = float(rng.uniform(-LOOK_ASIDE, LOOK_ASIDE))
    loop = _walk_through_loop(scene, preferred, *line) if walk_through else None
    walk_through = loop is not None
    loop = walk_loop(scene, preferred) if loop is None else loop
    loop, path, full_walk, walked = walk_setup(loop, frames, rng)
    if walk_through:
        yaw = _yaw_ahead(path, walked, aside, rng)
    else:
        yaw = yaw_along(path, walked, scene.room.centroid_xy(), rng)
    spins = _spins(scene, path, yaw, raster, field, walked[-1]) if spins_allowed else []
    xy, yaw, walked_at = _with_spins(path.at(walked), yaw, walked, spins)
    if frames is not None:  # the walk with its spins reaches further than needed: cut it back
        keep = len(walked)
        xy, yaw, walked_at = xy[:keep], yaw[:keep], walked_at[:keep]
    distance = np.arange(len(xy)) * STEP
    speed = speed_along(distance, yaw, curvature_of(xy), rng)
    elapsed = np.concatenate([[0.0], np.cumsum(STEP / speed[:-1])])
    if frames is None:
        end = int(np.searchsorted(walked_at, full_walk))
        frames = int(elapsed[min(end, len(elapsed) - 1)] * FPS) + 1
    times = np.arange(frames) / FPS
    travelled = np.interp(times, elapsed, distance)
    poses = _poses(scene, xy, yaw, distance, travelled, times, rng)
    return Trajectory(poses=poses, timestamps=times, loop_xy=loop)


# --- the path ------------------------------------------------------------------------------------


def _walk_through_loop(scene: Scene, preferred: float, shift: np.ndarray, angle: float) -> np.ndarray | None:
    """A loop through the free floor on one side of the line through the room's centroid (moved by
    `shift`) at `angle`: it crosses the room along the line. None where no such loop is found."""
    point = scene.room.centroid_xy() + shift
    normal = np.array([math.cos(angle), math.sin(angle)])
    try:
        loop = walk_loop(scene, preferred, keep=lambda xy: (xy - point) @ normal >= 0.0, coverage_wanted=WALK_THROUGH_COVERAGE)
    except RuntimeError:
        return None
    length = np.linalg.norm(np.diff(loop, axis=0, append=loop[:1]), axis=1).sum()
    return loop if length >= WALK_THROUGH_LENGTH else None


def _yaw_ahead(path: LoopPath, distance: np.ndarray, aside: float, rng: np.random.Generator) -> np.ndarray:
    """Unwrapped yaw looking where the walk goes (turned `aside`), smoothed, plus side swings."""
    lap, lap_step = lap_distances(path)
    heading = path.direction(np.append(lap, path.perimeter))
    return yaw_following(path, distance, np.unwrap(np.arctan2(heading[:, 1], heading[:, 0])) + aside, lap, lap_step, rng)


def _spins(scene: Scene, path: LoopPath, yaw: np.ndarray, raster: FloorRaster, field: np.ndarray, end: float) -> list[_Spin]:
    """Standing spins along the walk up to `end`: a chance every few metres, taken where a circle
    beside the path keeps PATH_CLEARANCE from everything. The circle goes round on the side that
    keeps the view closest to looking out from its centre, as a person spinning on the spot sees."""
    rng = _sub_stream(scene, SPIN_STREAM)
    spins: list[_Spin] = []
    at = float(rng.uniform(*SPIN_FIRST))
    while at < end:
        steps = int(round(2 * math.pi * rng.uniform(*SPIN_RADIUS) / STEP))  # a whole number of steps round
        taken = rng.random() < SPIN_CHANCE
        index = int(round(at / STEP))
        at += float(rng.uniform(*SPIN_GAP))
        if not taken or index >= len(yaw):
            continue
        spin = _spin_at(scene, path, index, float(yaw[index]), steps, raster, field)
        if spin is not None:
            spins.append(spin)
    return spins


def _spin_at(
    scene: Scene, path: LoopPath, index: int, view: float, steps: int, raster: FloorRaster, field: np.ndarray
) -> _Spin | None:
    radius = steps * STEP / (2 * math.pi)
    point, tangent = path.at(index * STEP), path.direction(np.array([index * STEP]))[0]
    left = np.array([-tangent[1], tangent[0]])
    options = []
    for sign in (1, -1):  # counter-clockwise round a centre on the left, clockwise round one on the right
        centre = point + sign * radius * left
        start = math.atan2(point[1] - centre[1], point[0] - centre[0])
        turn = sign * np.arange(steps) * STEP / radius
        xy = centre + radius * np.stack([np.cos(start + turn), np.sin(start + turn)], axis=1)
        off_radial = abs((view - start + math.pi) % (2 * math.pi) - math.pi)
        options.append((off_radial, _Spin(index, xy, turn, sign)))
    for _, spin in sorted(options, key=lambda option: option[0]):
        if scene.room.contains_xy(spin.xy).all() and sample(field, raster, spin.xy).min() >= PATH_CLEARANCE:
            return spin
    return None


def _with_spins(
    xy: np.ndarray, yaw: np.ndarray, walked: np.ndarray, spins: list[_Spin]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The walk's samples (every STEP) with the spins' circles spliced in; the yaw after a spin
    carries the whole turn it made. Also: how far along the walk each sample is."""
    parts_xy, parts_yaw, parts_walked = [], [], []
    turned, start = 0.0, 0
    for spin in spins:
        parts_xy += [xy[start : spin.index], spin.xy]
        parts_yaw += [yaw[start : spin.index] + turned, yaw[spin.index] + turned + spin.turn]
        parts_walked += [walked[start : spin.index], np.full(len(spin.xy), walked[spin.index])]
        turned += spin.sign * 2 * math.pi
        start = spin.index
    parts_xy.append(xy[start:])
    parts_yaw.append(yaw[start:] + turned)
    parts_walked.append(walked[start:])
    return np.concatenate(parts_xy), np.concatenate(parts_yaw), np.concatenate(parts_walked)


# --- the camera ----------------------------------------------------------------------------------


def _poses(
    scene: Scene,
    xy: np.ndarray,
    yaw: np.ndarray,
    distance: np.ndarray,
    travelled: np.ndarray,
    times: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Camera poses along the path at the travelled distances: the survey's slow height, pitch and
    roll changes, the looks up, and the hand shake."""
    height = float(rng.uniform(1.33, 1.52)) + wave(rng, times, float(rng.uniform(0.03, 0.1)), (12.0, 25.0))
    pitch = float(rng.uniform(-0.38, -0.12)) + wave(rng, times, float(rng.uniform(0.05, 0.15)), (8.0, 16.0))
    roll = wave(rng, times, float(rng.uniform(0.0, 0.04)), (5.0, 10.0))
    pitch = _looking_up(_sub_stream(scene, LOOK_UP_STREAM), times, pitch)
    shake = _sub_stream(scene, SHAKE_STREAM)
    strength = float(shake.uniform(0.2, 1.0))
    positions = np.stack([np.interp(travelled, distance, xy[:, k]) for k in range(2)], axis=1)
    heading = np.gradient(xy, axis=0)
    heading = np.stack([np.interp(travelled, distance, heading[:, k]) for k in range(2)], axis=1)
    across = np.stack([-heading[:, 1], heading[:, 0]], axis=1) / np.linalg.norm(heading, axis=1, keepdims=True)
    positions = positions + across * _shake(shake, times, strength * SHAKE_POSITION)[:, None]
    height = height + _shake(shake, times, strength * SHAKE_POSITION)
    view = np.interp(travelled, distance, yaw) + _shake(shake, times, strength * SHAKE_ANGLE)
    pitch = pitch + _shake(shake, times, strength * SHAKE_ANGLE)
    roll = roll + _shake(shake, times, strength * SHAKE_ANGLE)
    return camera_poses(positions, height, view, pitch, roll)


def _shake(rng: np.random.Generator, times: np.ndarray, amplitude: float) -> np.ndarray:
    """A wobble of at most `amplitude`: SHAKE_WAVES sinusoids of random frequency and phase."""
    share = rng.uniform(0.3, 1.0, size=SHAKE_WAVES)
    share *= amplitude / share.sum()
    hz, phase = rng.uniform(*SHAKE_HZ, size=SHAKE_WAVES), rng.uniform(0, 2 * math.pi, size=SHAKE_WAVES)
    return (share[:, None] * np.sin(2 * math.pi * hz[:, None] * times[None] + phase[:, None])).sum(axis=0)


def _look_up_events(rng: np.random.Generator, until: float) -> list[tuple[float, float, float, float]]:
    """(start, rise, hold, pitch) of each look up that begins before `until` seconds, in order."""
    events, start = [], float(rng.uniform(*LOOK_UP_FIRST))
    while start < until:
        rise, hold = float(rng.uniform(*LOOK_UP_RISE)), float(rng.uniform(*LOOK_UP_HOLD))
        events.append((start, rise, hold, float(rng.uniform(*LOOK_UP_PITCH))))
        start += 2 * rise + hold + float(rng.uniform(*LOOK_UP_GAP))
    return events


def _looking_up(rng: np.random.Generator, times: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """`pitch` (at `times`) with the looks up: a smooth tilt to each look's pitch, a hold, and back."""
    for start, rise, hold, up in _look_up_events(rng, float(times[-1])):
        t = times - start
        ramp = np.clip(np.minimum(t, 2 * rise + hold - t) / rise, 0.0, 1.0)
        weight = 0.5 - 0.5 * np.cos(math.pi * ramp)
        pitch = pitch + weight * (up - pitch)
    return pitch
