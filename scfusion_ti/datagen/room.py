"""One simulated room into training sub-maps: the procedural room, a skip-frame scan of it rendered
with Kinect noise and fused by the real front-end, and its boxes (datagen.boxes). No file I/O."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before sim_sensor.camera imports pyrender

import numpy as np

from scfusion_ti.completion.shards import SubmapBatch
from scfusion_ti.config import Config
from scfusion_ti.datagen.boxes import SIMULATOR_UP, as_batch, candidate_anchors, sample_boxes, submap_origins
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from sim_sensor.camera import DepthCamera
from sim_sensor.noise import KinectNoise
from sim_sensor.scene import GENERATORS, build_scene
from sim_sensor.sequence import SimulatedSequence
from sim_sensor.trajectory import plan_trajectory

RANDOM_BOXES = 4  # per room, besides the covering boxes
# A random stream of our own, beside sim_sensor.scene's (1-4), so that sampling changes nothing in
# the room, its trajectory or its noise.
SAMPLING_STREAM = 11


@dataclass(frozen=True)
class RoomSettings:
    """What one room contributes. trajectory_frames None: a full-length scan. generator: the room
    generator of sim_sensor (v1, the benchmark's rooms, or v2, five families of varied rooms)."""

    every: int = 200
    trajectory_frames: int | None = None
    submaps_per_room: int = 12
    random_boxes: int = RANDOM_BOXES
    generator: str = "v1"

    def __post_init__(self) -> None:
        assert self.every >= 1 and self.submaps_per_room >= 1 and self.random_boxes >= 0, "bad room settings"
        assert self.generator in GENERATORS, f"generator must be one of {GENERATORS}"
        assert self.trajectory_frames is None or self.trajectory_frames >= 1, "trajectory_frames must be >= 1"


@dataclass(frozen=True)
class RoomSubmaps:
    """One room's kept sub-maps (batch, in the shard format's dtypes) and what it took.
    anchors: (N, 3) int32 min-corner voxel indices in the room's map; failure: why the room gave
    nothing (trajectory planning failed), else None."""

    seed: int
    batch: SubmapBatch
    anchors: np.ndarray
    fused_frames: int
    candidates: int
    examined: int
    seconds: dict[str, float]
    failure: str | None = None


class _StageClock:
    """Seconds spent per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start



class RoomMaps:
    """One OccupancyMap for a sequence of rooms, placed anew around each room's first camera, and
    the depth integrator that fills it.

    Placing one map anew is a little cheaper than a new map per room (which the pool, mapping/pool.py,
    would hand back as the same object anyway). tests/test_datagen.py checks that a reused map
    gives the same sub-maps as a fresh one.
    """

    def __init__(self, config: Config) -> None:
        self.config = config
        self.world_to_map = world_to_map_for_up(SIMULATOR_UP)
        self.integrator = DepthIntegrator(config.input, config.sensor_model)
        self._map: OccupancyMap | None = None

    def around(self, first_pose: np.ndarray) -> OccupancyMap:
        if self._map is None:
            self._map = OccupancyMap.around_camera(self.config.map, first_pose, self.world_to_map)
            return self._map
        self._map.reset_around_camera(first_pose)
        return self._map

    def close(self) -> None:
        if self._map is not None:
            self._map.release()
            self._map = None


def room_submaps(seed: int, config: Config, settings: RoomSettings, camera: DepthCamera,
                 maps: RoomMaps | None = None) -> RoomSubmaps:
    """Room `seed`'s training sub-maps. Needs Taichi initialised. `camera` and `maps` (default: a
    fresh map, released afterwards) are for reuse across rooms: the renderer and the map's
    kernels are slow to create. seconds: build (room and trajectory), render, fuse, cover,
    voxelize, extract, total."""
    started = time.perf_counter()
    clock = _StageClock()
    with clock("build"):
        scene = build_scene(seed, settings.generator)
        try:
            trajectory = plan_trajectory(scene, settings.trajectory_frames)
        except RuntimeError as error:  # the planner's documented failure: no loop through this room
            clock.seconds["total"] = time.perf_counter() - started
            return _failed_room(seed, config.submap.size, str(error), clock.seconds)
    sequence = SimulatedSequence(scene, trajectory, camera, every=settings.every, noise=KinectNoise())
    own_maps = maps is None
    maps = RoomMaps(config) if maps is None else maps
    assert maps.config == config, "the maps were made for another config"
    try:
        occupancy_map = maps.around(trajectory.poses[sequence.indices[0]])
        poses = _fuse(maps.integrator, occupancy_map, sequence, clock)
        rng = np.random.default_rng((seed, SAMPLING_STREAM))
        with clock("cover"):
            anchors = candidate_anchors(occupancy_map, poses, sequence.intrinsics, camera.width, camera.height,
                                        scene.room, settings.random_boxes, rng, config)
        kept, inputs, targets, examined = sample_boxes(occupancy_map, scene, anchors, settings.submaps_per_room, rng,
                                                       clock, config.submap.size, config.sensor_model.observed_weight)
        origins = submap_origins(occupancy_map, kept)
    finally:
        if own_maps:
            maps.close()
    batch = as_batch(inputs, targets, seed, origins, config.submap.size)
    clock.seconds["total"] = time.perf_counter() - started
    return RoomSubmaps(seed, batch, kept, len(poses), len(anchors), examined, clock.seconds)


def _fuse(integrator: DepthIntegrator, occupancy_map: OccupancyMap, sequence: SimulatedSequence,
          clock: _StageClock) -> list[np.ndarray]:
    """Render and integrate every chosen frame; returns the poses of the integrated ones."""
    poses = []
    for index in sequence.indices:
        with clock("render"):
            frame, _ = sequence.render(index)
        with clock("fuse"):
            stats = integrator.integrate(occupancy_map, frame.depth, frame.intrinsics, frame.pose)
        if stats.integrated:
            poses.append(frame.pose)
    return poses



def _failed_room(seed: int, size: int, reason: str, seconds: dict[str, float]) -> RoomSubmaps:
    batch = as_batch([], [], seed, np.zeros((0, 3)), size)
    return RoomSubmaps(seed, batch, np.zeros((0, 3), np.int32), 0, 0, 0, dict(seconds), failure=reason)

