"""A simulated sensor sequence that renders only the frames asked for, when they are asked for."""

from __future__ import annotations

from typing import Iterator, Protocol

import numpy as np

from scfusion_ti.sensor.frame import Frame
from sim_sensor.camera import DepthCamera
from sim_sensor.recording_spec import SCAN_PATHS
from sim_sensor.scene import NOISE_STREAM, Scene, build_scene
from sim_sensor.sensors import DEFAULT_SENSOR, sensor_model
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.trajectory_base import Trajectory
from sim_sensor.trajectory_spin import plan_spin


class DepthNoise(Protocol):
    """What a sequence needs of a noise model: KinectNoise, or a sensor of sim_sensor.sensors."""

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...


class SimulatedSequence:
    """Frames of `trajectory` through `scene` seen by `camera`: one in `every`, at most `frames`
    of them, each rendered only when it is reached.

    Each frame's noise is drawn from its own seeded stream (room seed, frame index), so a frame
    looks the same whichever frames are rendered around it.
    """

    def __init__(
        self,
        scene: Scene,
        trajectory: Trajectory,
        camera: DepthCamera,
        every: int = 1,
        frames: int | None = None,
        noise: DepthNoise | None = None,
    ) -> None:
        assert every >= 1, "every must be at least 1"
        assert frames is None or frames >= 1, "frames must be at least 1"
        self.scene, self.trajectory, self.camera, self.noise = scene, trajectory, camera, noise
        chosen = list(range(0, len(trajectory), every))
        self.indices: list[int] = chosen if frames is None else chosen[:frames]

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def intrinsics(self) -> np.ndarray:
        return self.camera.intrinsics

    def render(self, index: int) -> tuple[Frame, np.ndarray]:
        """Trajectory frame `index` as a Frame, and its class image (of the clean render)."""
        pose = self.trajectory.poses[index]
        if self.camera.scene is not self.scene:  # one camera can serve many rooms
            self.camera.set_scene(self.scene)
        depth, classes = self.camera.render(pose)
        if self.noise is not None:
            depth = self.noise.apply(depth, np.random.default_rng((self.scene.seed, NOISE_STREAM, index)))
        frame = Frame(
            index=index,
            timestamp=float(self.trajectory.timestamps[index]),
            depth=depth,
            intrinsics=self.camera.intrinsics.copy(),
            pose=pose.copy(),
            source=f"sim:{self.scene.seed}#{index}",
        )
        return frame, classes

    def with_labels(self) -> Iterator[tuple[Frame, np.ndarray]]:
        for index in self.indices:
            yield self.render(index)

    def __iter__(self) -> Iterator[Frame]:
        for frame, _ in self.with_labels():
            yield frame


def simulated_sequence(
    seed: int,
    trajectory_frames: int | None = None,
    every: int = 1,
    noise: bool = True,
    width: int | None = None,
    height: int | None = None,
    camera: DepthCamera | None = None,
    generator: str = "v1",
    sensor: str = DEFAULT_SENSOR,
    speed: float = 1.0,
    path: str = "walk",
) -> SimulatedSequence:
    """Room `seed` of `generator`, a trajectory of `trajectory_frames` (None: a full scan, two
    rounds of the room or two turns of a spin), seen by `sensor` (sim_sensor.sensors) at width x
    height (each not given: the sensor's default) with its intrinsics, or by `camera` (reused
    across rooms); the sensor's noise if asked; the camera `speed` times faster along the same path
    (trajectory.sped_up, trajectory_spin.plan_spin); `path` the hand-held walk (trajectory.py) or a standing spin
    (trajectory_spin.py); renders nothing yet."""
    model = sensor_model(sensor)
    width, height = model.resolution(width, height)
    scene = build_scene(seed, generator)
    trajectory = plan_path(scene, trajectory_frames, speed, path)
    camera = camera or DepthCamera(model.intrinsics(width, height), width, height)
    return SimulatedSequence(scene, trajectory, camera, every=every, noise=model if noise else None)


def plan_path(scene: Scene, frames: int | None, speed: float = 1.0, path: str = "walk") -> Trajectory:
    """The poses of scan path `path` (sim_sensor.recording_spec.SCAN_PATHS) through the room."""
    if path == "walk":
        return plan_trajectory(scene, frames, speed)
    if path == "spin":
        return plan_spin(scene, frames, speed)
    raise ValueError(f"unknown scan path {path!r} (choose from {', '.join(SCAN_PATHS)})")
