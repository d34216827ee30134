"""Recorded-sequence readers on the shared Redwood sample and on tiny ScanNet and TUM folders."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.redwood import RedwoodReader
from scfusion_ti.sensor.registry import READERS, open_source
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.sens_writer import write_sens
from scfusion_ti.sensor.skips import SkipReason
from scfusion_ti.sensor.tum import TumReader
from sequence_builders import SCANNET_INTRINSICS, build_redwood, build_scannet, build_tum, camera_pose, raw_depth
from sim_sensor.source import register as register_sim_source

register_sim_source()  # the `sim:SEED` scheme, as runners/__init__.py does for the CLI


def log_poses_by_hand(path: Path) -> list[np.ndarray]:
    """The sample's .log read independently of the reader: every fifth line is a record header."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    assert len(lines) % 5 == 0
    records = [lines[k + 1 : k + 5] for k in range(0, len(lines), 5)]
    return [np.array([[float(v) for v in row.split()] for row in rows]) for rows in records]


# --- the Redwood sample ---------------------------------------------------------------------


@pytest.mark.parametrize(("log_name", "expected_up"), [("trajectory.log", "y"), ("odometry.log", "-y")])
def test_redwood_sample_poses_depth_and_up_axis(redwood_sample: Path, log_name: str, expected_up: str) -> None:
    options = ReaderOptions(trajectory=Path(log_name)) if log_name != "trajectory.log" else ReaderOptions()
    reader = open_source(redwood_sample, options)
    assert isinstance(reader, RedwoodReader)
    assert Path(reader.pose_source).name == log_name
    frames = list(reader)
    expected_poses = log_poses_by_hand(redwood_sample / log_name)
    assert len(frames) == 5 and len(expected_poses) == 5 and reader.skipped.total == 0
    for frame, pose, number in zip(frames, expected_poses, range(5)):
        assert frame.index == number
        np.testing.assert_allclose(frame.pose, pose, atol=1e-12)
        raw = cv2.imread(str(redwood_sample / "depth" / f"{number:05d}.png"), cv2.IMREAD_UNCHANGED)
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (480, 640)
        np.testing.assert_array_equal(frame.depth == 0, raw == 0)
        np.testing.assert_allclose(frame.depth, raw / 1000.0, rtol=1e-6)
    assert 0.05 < np.mean([np.mean(frame.depth == 0) for frame in frames]) < 0.25  # README: about 13% holes
    assert reader.up_axis == expected_up
    # world_to_map takes the world's up axis to map +y
    up_vector = {"y": (0, 1, 0), "-y": (0, -1, 0)}[expected_up]
    np.testing.assert_allclose(reader.world_to_map[:3, :3] @ up_vector, (0, 1, 0))
    np.testing.assert_allclose(reader.intrinsics, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert reader.image_size() == (640, 480) and reader.floor_height is None


def test_redwood_every_and_frames_select_frames(redwood_sample: Path) -> None:
    def indices(**kwargs: int) -> list[int]:
        return [frame.index for frame in open_source(redwood_sample, ReaderOptions(**kwargs))]

    assert indices(every=2) == [0, 2, 4]
    assert indices(frames=2) == [0, 1]
    assert indices(every=2, frames=2) == [0, 2]


def test_redwood_up_and_intrinsics_options_override(redwood_sample: Path) -> None:
    reader = open_source(redwood_sample, ReaderOptions(up="-z", intrinsics=(500.0, 501.0, 300.0, 200.0)))
    assert reader.up_axis == "-z"
    np.testing.assert_allclose(reader.world_to_map[:3, :3] @ (0, 0, -1), (0, 1, 0))
    np.testing.assert_allclose(next(iter(reader)).intrinsics, [[500, 0, 300], [0, 501, 200], [0, 0, 1]])


# --- ScanNet ---------------------------------------------------------------------------------


def test_scannet_unpadded_names_sorted_numerically_and_inf_pose_skipped(tmp_path: Path, caplog) -> None:
    poses = build_scannet(tmp_path, numbers=(2, 10, 1), lost=(5,))
    reader = open_source(tmp_path, ReaderOptions())
    assert isinstance(reader, ScanNetReader) and reader.total_entries == 4
    frames = list(reader)
    assert [frame.index for frame in frames] == [1, 2, 10]
    assert dict(reader.skipped.reasons) == {SkipReason.LOST_TRACKING: 1}
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "principal point" not in r.getMessage()] == [
        f"skipping {tmp_path / 'pose' / '5.txt'}: pose is infinite (invalid tracking)"
    ]
    for frame in frames:
        np.testing.assert_allclose(frame.pose, poses[frame.index], atol=1e-8)
        np.testing.assert_allclose(frame.depth, raw_depth(frame.index) / 1000.0, rtol=1e-6)
        assert frame.depth[0, 0] == 0 and frame.depth.dtype == np.float32
        np.testing.assert_allclose(frame.intrinsics, SCANNET_INTRINSICS)
        assert frame.timestamp == pytest.approx(frame.index / 30.0)
    assert reader.up_axis == "z" and reader.floor_height == 0.0
    # (x, y, z) -> (x, z, -y): world up +z goes to map +y, world +y to map -z
    np.testing.assert_allclose(reader.world_to_map[:3, :3] @ (0, 0, 1), (0, 1, 0))
    np.testing.assert_allclose(reader.world_to_map[:3, :3] @ (0, 1, 0), (0, 0, -1))
    assert reader.image_size() == (16, 12)


def test_scannet_auto_up_reads_the_first_valid_camera(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(3, 4), lost=(1,))  # frame 1 is -inf: frame 3 decides
    reader = open_source(tmp_path, ReaderOptions(up="auto"))
    assert reader.up_axis == "z"  # camera_pose's y axis points along world -z
    assert reader.floor_height == 0.0


def test_selection_touches_only_the_chosen_frames(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=tuple(range(6)), lost=())
    for number in (1, 3, 5):  # unselected by --every 2: damage them
        (tmp_path / "depth" / f"{number}.png").write_bytes(b"not a png")
        (tmp_path / "pose" / f"{number}.txt").write_text("garbage")
    reader = open_source(tmp_path, ReaderOptions(every=2))
    assert [frame.index for frame in reader] == [0, 2, 4] and reader.skipped.total == 0


# --- TUM -------------------------------------------------------------------------------------


def test_tum_association_by_nearest_timestamp(tmp_path: Path, caplog) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    depth_times = [10.000, 10.033, 10.066, 10.500]
    pose_times = [10.005, 10.030, 10.062, 10.100]  # 10.500 has no pose within 20 ms
    poses = build_tum(root, depth_times, pose_times)
    reader = open_source(root, ReaderOptions())
    assert isinstance(reader, TumReader) and reader.total_entries == 4
    frames = list(reader)
    assert [frame.timestamp for frame in frames] == depth_times[:3]
    assert [frame.index for frame in frames] == [0, 1, 2]
    for frame, pose_time in zip(frames, pose_times[:3]):
        np.testing.assert_allclose(frame.pose, poses[pose_time], atol=1e-6)
        np.testing.assert_allclose(frame.depth, raw_depth(frame.index) / 5000.0, rtol=1e-6)
    assert dict(reader.skipped.reasons) == {SkipReason.NO_POSE: 1}
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "principal point" not in r.getMessage()]
    assert len(warnings) == 1 and "10.500000.png" in warnings[0] and "no pose within 20 ms" in warnings[0]
    np.testing.assert_allclose(frames[0].intrinsics, [[520.9, 0, 325.1], [0, 521.0, 249.7], [0, 0, 1]])
    assert reader.up_axis == "z" and reader.floor_height is None


def test_tum_quaternion_convention_against_scipy(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_office"
    rotation = Rotation.from_euler("xyz", (20, -35, 110), degrees=True)
    qx, qy, qz, qw = rotation.as_quat()
    build_tum(root, [1.0], [])
    (root / "groundtruth.txt").write_text(f"1.0 0.5 -1.0 2.0 {qx} {qy} {qz} {qw}\n")
    frame = next(iter(open_source(root, ReaderOptions())))
    np.testing.assert_allclose(frame.pose[:3, :3], rotation.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(frame.pose[:3, 3], (0.5, -1.0, 2.0))
    np.testing.assert_allclose(frame.intrinsics[0], (535.4, 0, 320.1))


def test_tum_intrinsics_option_for_any_sequence_name(tmp_path: Path) -> None:
    root = tmp_path / "my_own_recording"
    build_tum(root, [1.0], [1.0])
    reader = open_source(root, ReaderOptions(intrinsics=(400.0, 410.0, 8.0, 6.0)))
    np.testing.assert_allclose(reader.intrinsics, [[400, 0, 8], [0, 410, 6], [0, 0, 1]])
    assert reader.intrinsics_source == "--intrinsics"


# --- registry --------------------------------------------------------------------------------


def test_registry_detects_each_format(tmp_path: Path) -> None:
    build_scannet(tmp_path / "scannet")
    build_tum(tmp_path / "tum_fr1", [1.0], [1.0])
    build_redwood(tmp_path / "redwood")
    write_sens(tmp_path / "sens" / "scene.sens", list(open_source(tmp_path / "scannet")), SCANNET_INTRINSICS)
    # 7-Scenes and Replica: their own builders, tests/test_reader_seven_scenes_replica.py
    assert set(READERS) == {"scannet", "tum", "redwood", "7scenes", "replica", "sens", "rosbag"}  # rosbag: its own tests
    for name in ("scannet", "tum", "redwood", "sens"):
        folder = next(tmp_path.glob(f"{name}*"))
        assert type(open_source(folder)) is READERS[name]
    assert type(open_source(tmp_path / "sens" / "scene.sens")) is READERS["sens"]  # the file itself too


def test_redwood_poses_follow_the_log_order(tmp_path: Path) -> None:
    poses = build_redwood(tmp_path, count=3, log_names=("only_one.log",))
    frames = list(open_source(tmp_path))
    assert [frame.index for frame in frames] == [0, 1, 2]
    for frame, pose in zip(frames, poses):
        np.testing.assert_allclose(frame.pose, pose, atol=1e-8)
    np.testing.assert_allclose(frames[2].pose, camera_pose(2), atol=1e-8)


def test_sim_source_opens_the_cached_recording_as_scannet(tmp_path: Path, monkeypatch) -> None:
    build_scannet(tmp_path / "recording")
    calls = []

    def recording_for(spec) -> Path:
        calls.append((spec.seed, spec.frames, spec.noise, spec.every))
        return tmp_path / "recording"

    monkeypatch.setitem(sys.modules, "sim_sensor.cache", types.SimpleNamespace(recording_for=recording_for))
    reader = open_source("sim:7", ReaderOptions(frames=2), frames=120, noise=False)
    assert calls == [(7, 120, False, 1)]
    assert isinstance(reader, ScanNetReader) and [frame.index for frame in reader] == [1, 2]
    # --every is rendered by the simulator (only the frames asked for), not selected from a full render.
    reader = open_source("sim:7", ReaderOptions(every=200), frames=None, noise=True)
    assert calls[-1] == (7, None, True, 200) and reader.options.every == 1


def test_format_option_forces_a_reader_and_names_the_known_ones(tmp_path: Path) -> None:
    build_scannet(tmp_path / "scan")
    write_sens(tmp_path / "scan" / "scene.sens", list(open_source(tmp_path / "scan")), SCANNET_INTRINSICS)
    assert type(open_source(tmp_path / "scan")) is ScanNetReader  # detected: the export wins
    assert type(open_source(tmp_path / "scan", ReaderOptions(format="sens"))).__name__ == "SensReader"
    with pytest.raises(UserError, match=r"--format: unknown format 'kinect' \(known: scannet, tum, redwood"):
        open_source(tmp_path / "scan", ReaderOptions(format="kinect"))
    with pytest.raises(UserError, match="not a folder"):
        open_source(tmp_path / "scan" / "scene.sens", ReaderOptions(format="tum"))


def test_intrinsics_made_for_another_image_size_are_warned_of_once(tmp_path: Path, caplog) -> None:
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    build_tum(root, [1.0, 2.0], [1.0, 2.0])  # 16x12 images, freiburg1's intrinsics are for 640x480
    reader = open_source(root)
    with caplog.at_level("WARNING", logger="scfusion"):
        list(reader)
        list(reader)  # a second pass: no second warning
    warnings = [r.getMessage() for r in caplog.records if "principal point" in r.getMessage()]
    assert len(warnings) == 1 and "(318.6, 255.3)" in warnings[0] and "16x12" in warnings[0]
    assert "--intrinsics" in warnings[0] and warnings[0].startswith(str(root))
    fitting = open_source(root, ReaderOptions(intrinsics=(20.0, 20.0, 7.5, 5.5)))
    assert fitting.intrinsics_problem_for_size() is None
    build_scannet(tmp_path / "scannet")  # its intrinsics file fits its images
    assert open_source(tmp_path / "scannet").intrinsics_problem_for_size() is None
