"""The pyrender depth camera against analytic ray casting, the OpenCV/OpenGL flip, class images
against the ground-truth voxels, and the lazy simulated sequence. Small renders, one camera."""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest

from scfusion_ti import labels
from scfusion_ti.geometry import camera_rays
from sim_sensor.camera import DepthCamera, scannet_intrinsics
from sim_sensor.noise import KinectNoise
from sim_sensor.primitives import Box
from sim_sensor.rooms import Room, shell_primitives
from sim_sensor.scene import Scene, build_scene
from sim_sensor.sequence import SimulatedSequence
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.voxelize import voxelize_room

WIDTH, HEIGHT = 160, 120
ROOM = (4.0, 3.0, 2.6)  # width, depth, height of the empty room (m)


@pytest.fixture(scope="module")
def camera() -> DepthCamera:
    cam = DepthCamera(scannet_intrinsics(WIDTH, HEIGHT), WIDTH, HEIGHT)
    yield cam
    cam.close()


def _empty_room() -> Scene:
    width, depth, height = ROOM
    room = Room(
        polygon=((0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth)),
        rects=((0.0, 0.0, width, depth),),
        height=height, wall_thickness=0.2, floor_thickness=0.2, ceiling_thickness=0.2, openings=(),
    )
    return Scene(seed=0, room=room, room_type="empty", primitives=tuple(shell_primitives(room)), pieces=())


def _pose(position: tuple[float, float, float], yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """OpenCV camera-to-world looking along yaw (from +x), pitched (negative: down), rolled."""
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    right, down = math.cos(roll) * right + math.sin(roll) * down, -math.sin(roll) * right + math.cos(roll) * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def _analytic_depth(pose: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Depth along z of the first interior face of the box room hit by each pixel's ray."""
    rays = camera_rays(intrinsics, WIDTH, HEIGHT) @ pose[:3, :3].T  # world directions, camera z = 1
    centre = pose[:3, 3]
    best = np.full(rays.shape[:2], np.inf)
    for axis, limit in enumerate(ROOM):
        for plane in (0.0, limit):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (plane - centre[axis]) / rays[..., axis]
            best = np.where((t > 0) & (t < best), t, best)
    return best


@pytest.mark.parametrize(
    "position, yaw, pitch, roll",
    [((2.0, 1.5, 1.4), 0.3, -0.2, 0.0), ((0.8, 2.2, 1.6), -1.9, -0.45, 0.05), ((3.1, 0.7, 1.2), 2.4, 0.1, -0.08)],
)
def test_empty_room_depth_matches_ray_plane_distances(camera: DepthCamera, position, yaw, pitch, roll) -> None:
    camera.set_scene(_empty_room())
    pose = _pose(position, yaw, pitch, roll)
    depth, classes = camera.render(pose)
    assert depth.dtype == np.float32 and depth.shape == (HEIGHT, WIDTH)
    expected = _analytic_depth(pose, camera.intrinsics)
    assert np.abs(depth - expected).max() < 1e-3
    assert set(np.unique(classes)) <= {labels.FLOOR, labels.CEILING, labels.WALL}


def test_box_right_of_and_below_the_axis_appears_right_and_low(camera: DepthCamera) -> None:
    pose = _pose((1.0, 2.0, 1.5), yaw=0.7, pitch=-0.3, roll=0.1)
    offset_in_camera = np.array([0.6, 0.45, 2.5])  # OpenCV: x right, y down, z forward
    centre = pose[:3, :3] @ offset_in_camera + pose[:3, 3]
    box = Box(center=tuple(centre), half_size=(0.1, 0.1, 0.1), label=labels.TV)
    camera.set_scene(Scene(seed=0, room=_empty_room().room, room_type="box", primitives=(box,), pieces=()))
    depth, classes = camera.render(pose)
    rows, cols = np.nonzero(classes == labels.TV)
    assert len(rows) > 20
    k = camera.intrinsics
    assert cols.min() > k[0, 2] and rows.min() > k[1, 2]  # entirely in the right, lower quarter
    expected_u = k[0, 2] + k[0, 0] * offset_in_camera[0] / offset_in_camera[2]
    expected_v = k[1, 2] + k[1, 1] * offset_in_camera[1] / offset_in_camera[2]
    assert abs(cols.mean() - expected_u) < 2.0 and abs(rows.mean() - expected_v) < 2.0
    # Nothing else in the scene: no hit is depth 0 and class empty.
    assert np.all((depth > 0) == (classes == labels.TV))
    assert depth[classes == labels.TV].min() == pytest.approx(2.5 - 0.1, abs=0.08)


@pytest.fixture(scope="module")
def furnished() -> tuple[Scene, np.ndarray, np.ndarray]:
    scene = build_scene(0)
    grid, origin = voxelize_room(scene, 0.05)
    return scene, grid, origin


def _nearest_solid_label(grid: np.ndarray, origin: np.ndarray, voxel: float, points: np.ndarray) -> np.ndarray:
    """The label of the filled voxel whose centre is nearest each point, among the 27 around it."""
    offsets = np.array(list(itertools.product((-1, 0, 1), repeat=3)))
    index = np.floor((points - origin) / voxel).astype(int)[:, None, :] + offsets[None]
    index = np.clip(index, 0, np.array(grid.shape) - 1)
    near = grid[index[..., 0], index[..., 1], index[..., 2]]
    distance = np.linalg.norm(origin + (index + 0.5) * voxel - points[:, None, :], axis=2)
    distance[near == labels.EMPTY] = np.inf
    return near[np.arange(len(points)), distance.argmin(axis=1)]


def test_class_images_agree_with_ground_truth_voxels_at_the_surface(camera: DepthCamera, furnished) -> None:
    scene, grid, origin = furnished
    camera.set_scene(scene)
    trajectory = plan_trajectory(scene, 300)
    agree = total = 0
    seen: set[int] = set()
    rays = camera_rays(camera.intrinsics, WIDTH, HEIGHT).reshape(-1, 3)
    for pose in trajectory.poses[::60]:
        depth, classes = camera.render(pose)
        assert np.all(depth > 0)  # a closed room: every ray hits something
        points = (rays * depth.reshape(-1, 1)) @ pose[:3, :3].T + pose[:3, 3]
        truth = _nearest_solid_label(grid, origin, 0.05, points)
        agree += int((truth == classes.ravel()).sum())
        total += truth.size
        seen |= set(np.unique(classes).tolist())
    assert agree / total > 0.97
    assert len(seen) >= 5


class _CountingCamera:
    """Stands in for DepthCamera and records which poses it was asked to render."""

    def __init__(self) -> None:
        self.intrinsics = scannet_intrinsics(WIDTH, HEIGHT)
        self.scene = None
        self.rendered: list[np.ndarray] = []

    def set_scene(self, scene: Scene) -> None:
        self.scene = scene

    def render(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.rendered.append(pose)
        return np.full((HEIGHT, WIDTH), 2.0, np.float32), np.zeros((HEIGHT, WIDTH), np.uint8)


def test_sequence_renders_only_the_frames_asked_for(furnished) -> None:
    scene = furnished[0]
    trajectory = plan_trajectory(scene, 1000)
    fake = _CountingCamera()
    sequence = SimulatedSequence(scene, trajectory, fake, every=200)  # type: ignore[arg-type]
    assert len(sequence) == 5 and fake.rendered == []  # nothing rendered before iterating
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 200, 400, 600, 800]
    assert len(fake.rendered) == 5
    for frame in frames:
        np.testing.assert_array_equal(frame.pose, trajectory.poses[frame.index])
        assert frame.timestamp == pytest.approx(frame.index / 30.0)
        assert frame.depth.dtype == np.float32 and frame.intrinsics.shape == (3, 3)
    limited = SimulatedSequence(scene, trajectory, fake, every=3, frames=4)  # type: ignore[arg-type]
    assert [f.index for f in limited] == [0, 3, 6, 9]


def test_same_seed_renders_the_same_depth(camera: DepthCamera) -> None:
    renders = []
    for _ in range(2):
        scene = build_scene(11)
        pose = plan_trajectory(scene, 60).poses[45]
        camera.set_scene(scene)
        renders.append(camera.render(pose))
    np.testing.assert_array_equal(renders[0][0], renders[1][0])
    np.testing.assert_array_equal(renders[0][1], renders[1][1])


def test_a_frame_looks_the_same_whichever_frames_are_rendered(camera: DepthCamera, furnished) -> None:
    scene = furnished[0]
    trajectory = plan_trajectory(scene, 30)
    noise = KinectNoise()
    every_frame = {f.index: f.depth for f in SimulatedSequence(scene, trajectory, camera, every=1, noise=noise)}
    sparse = list(SimulatedSequence(scene, trajectory, camera, every=10, noise=noise))
    assert [f.index for f in sparse] == [0, 10, 20]
    for frame in sparse:
        np.testing.assert_array_equal(frame.depth, every_frame[frame.index])
        assert (frame.depth == 0).mean() < 0.2 and frame.source == f"sim:{scene.seed}#{frame.index}"
    assert not np.array_equal(every_frame[0], every_frame[1])  # each frame has its own noise


def test_renders_only_from_the_thread_that_rendered_first(camera: DepthCamera) -> None:
    camera.set_scene(_empty_room())
    camera.render(_pose((2.0, 1.5, 1.4), 0.0, 0.0))
    errors: list[BaseException] = []

    def render_elsewhere() -> None:
        try:
            camera.render(_pose((2.0, 1.5, 1.4), 0.0, 0.0))
        except RuntimeError as error:
            errors.append(error)

    worker = threading.Thread(target=render_elsewhere)
    worker.start()
    worker.join()
    assert len(errors) == 1 and "thread" in str(errors[0])
