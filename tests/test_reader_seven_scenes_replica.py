"""The 7-Scenes and Replica (NICE-SLAM) readers on tiny folders written here, compared against the
values the builders wrote; their detection against the other formats'; and the same frames written
as a ScanNet export and as each of these formats giving the same frames and the same map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.config import Config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.redwood import RedwoodReader
from scfusion_ti.sensor.replica import ReplicaReader
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.scannet_writer import ScanNetWriter
from scfusion_ti.sensor.seven_scenes import SevenScenesReader
from scfusion_ti.sensor.skips import SkipReason
from scfusion_ti.sensor.tum import TumReader
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
from sequence_builders import build_redwood, build_scannet, build_tum, camera_pose, raw_depth, write_png

# z-up world -> y-up world (x, y, z) -> (x, z, -y): a world whose up axis is +y, as KinectFusion's often is.
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


# --- builders: each returns what it wrote -----------------------------------------------------


def seven_scenes_number(value: float) -> str:
    """A value as 7-Scenes pose files print it: 8 significant digits, a 3-digit exponent."""
    mantissa, exponent = f"{value:.7e}".split("e")
    return f"{mantissa}e{int(exponent):+04d}"


def seven_scenes_pose_text(pose: np.ndarray, number_format=seven_scenes_number) -> str:
    """Tab-separated rows, each with a trailing tab, as in the dataset's frame-NNNNNN.pose.txt."""
    return "".join("\t".join(number_format(value) for value in row) + "\t\n" for row in pose)


def seven_scenes_raw(number: int) -> tuple[np.ndarray, np.ndarray]:
    """(the file's uint16 with 65535 where there is no depth, the expected raw with holes 0)."""
    expected = raw_depth(number)
    written = expected.copy()
    written[expected == 0] = 65535
    return written, expected


def build_seven_scenes(
    root: Path, numbers: tuple[int, ...] = (0, 1, 2), world: np.ndarray = np.eye(4)
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """A 7-Scenes sequence folder; returns (pose, expected raw depth with holes 0) by frame number."""
    root.mkdir(parents=True, exist_ok=True)
    written = {}
    for number in numbers:
        depth, expected = seven_scenes_raw(number)
        pose = world @ camera_pose(number)
        write_png(root / f"frame-{number:06d}.depth.png", depth)
        write_png(root / f"frame-{number:06d}.color.png", np.zeros((12, 16, 3), np.uint8))
        (root / f"frame-{number:06d}.pose.txt").write_text(seven_scenes_pose_text(pose))
        written[number] = (pose, expected)
    return written


def replica_raw(number: int) -> np.ndarray:
    """uint16 depth around 1.5 to 2 m at 6553.5 units per metre, with raw_depth's holes."""
    return (raw_depth(number).astype(np.int64) * 10).astype(np.uint16)


def replica_line(pose: np.ndarray, fmt: str = "{:.18e}") -> str:
    return " ".join(fmt.format(value) for value in pose.reshape(-1))


def build_replica(
    root: Path, count: int = 3, lines: int | None = None, world: np.ndarray = np.eye(4)
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """A NICE-SLAM Replica scene folder with `count` frames and `lines` traj.txt lines (default: count);
    returns (pose, raw depth) by frame number."""
    written = {}
    for number in range(count):
        write_png(root / "results" / f"depth{number:06d}.png", replica_raw(number))
        write_png(root / "results" / f"frame{number:06d}.jpg", np.zeros((12, 16, 3), np.uint8))
        written[number] = (world @ camera_pose(number), replica_raw(number))
    lines = count if lines is None else lines
    text = "".join(replica_line(world @ camera_pose(number)) + "\n" for number in range(lines))
    (root / "traj.txt").write_text(text)
    return written


# --- 7-Scenes ---------------------------------------------------------------------------------


def test_seven_scenes_depth_holes_poses_and_defaults(tmp_path: Path) -> None:
    root = tmp_path / "chess" / "seq-01"
    written = build_seven_scenes(root, numbers=(0, 5, 12))
    reader = SevenScenesReader(root)
    assert reader.total_entries == 3 and len(reader) == 3
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 5, 12] and reader.skipped.total == 0
    for frame in frames:
        pose, expected_raw = written[frame.index]
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (12, 16)
        assert (expected_raw == 0).any()
        np.testing.assert_array_equal(frame.depth == 0, expected_raw == 0)  # 65535 is a hole
        np.testing.assert_array_equal(frame.depth, expected_raw.astype(np.float32) / np.float32(1000.0))
        np.testing.assert_allclose(frame.pose, pose, atol=1e-7)  # 8 significant digits in the file
        assert frame.pose.dtype == np.float64
        assert frame.timestamp == pytest.approx(frame.index / 30.0)
        np.testing.assert_allclose(frame.intrinsics, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert reader.intrinsics_source.startswith("7-Scenes")
    assert reader.depth_scale == 1000.0 and reader.depth_scale_source == "7scenes default"
    assert reader.image_size() == (16, 12) and reader.floor_height is None
    assert reader.up_axis == "z"  # camera_pose's camera y axis points along world -z
    assert [frame.index for frame in SevenScenesReader(root, ReaderOptions(every=2))] == [0, 12]


def test_seven_scenes_auto_up_follows_the_first_camera(tmp_path: Path) -> None:
    build_seven_scenes(tmp_path / "seq-01", world=Z_UP_TO_Y_UP)
    reader = SevenScenesReader(tmp_path / "seq-01")
    assert reader.up_axis == "y"
    np.testing.assert_allclose(reader.world_to_map[:3, :3] @ (0, 1, 0), (0, 1, 0))
    assert SevenScenesReader(tmp_path / "seq-01", ReaderOptions(up="-x")).up_axis == "-x"


def test_seven_scenes_intrinsics_and_depth_scale_options_override(tmp_path: Path) -> None:
    written = build_seven_scenes(tmp_path / "seq-02", numbers=(3,))
    options = ReaderOptions(intrinsics=(400.0, 410.0, 8.0, 6.0), depth_scale=500.0)
    reader = SevenScenesReader(tmp_path / "seq-02", options)
    assert reader.intrinsics_source == "--intrinsics" and reader.depth_scale_source == "--depth-scale"
    frame = next(iter(reader))
    np.testing.assert_allclose(frame.intrinsics, [[400, 0, 8], [0, 410, 6], [0, 0, 1]])
    expected_raw = written[3][1]
    np.testing.assert_array_equal(frame.depth, expected_raw.astype(np.float32) / np.float32(500.0))
    assert frame.depth[0, 0] == 0  # still a hole, whatever the scale
    assert SevenScenesReader.depth_scale == 1000.0  # the format's own scale is untouched


def test_seven_scenes_bad_frames_are_skipped_and_counted_by_reason(tmp_path: Path, caplog) -> None:
    root = tmp_path / "seq-01"
    build_seven_scenes(root, numbers=tuple(range(7)))
    (root / "frame-000001.pose.txt").unlink()
    (root / "frame-000002.pose.txt").write_text("this is not\na pose\n")
    (root / "frame-000003.pose.txt").write_text(seven_scenes_pose_text(np.full((4, 4), -np.inf), str))
    not_rigid = camera_pose(4)
    not_rigid[:3, :3] *= 2.0
    (root / "frame-000004.pose.txt").write_text(seven_scenes_pose_text(not_rigid))
    (root / "frame-000005.depth.png").write_bytes((root / "frame-000005.depth.png").read_bytes()[:40])
    reader = SevenScenesReader(root)
    assert reader.total_entries == 7
    assert [frame.index for frame in reader] == [0, 6]
    assert dict(reader.skipped.reasons) == {
        SkipReason.NO_POSE: 1,
        SkipReason.BAD_POSE: 2,
        SkipReason.LOST_TRACKING: 1,
        SkipReason.UNREADABLE_DEPTH: 1,
    }
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "principal point" not in r.getMessage()]
    assert len(warnings) == 5
    assert any("frame-000001.depth.png" in w and "no pose file frame-000001.pose.txt" in w for w in warnings)
    assert any("frame-000002.pose.txt" in w and "not a 4x4 pose matrix" in w for w in warnings)
    assert any("frame-000004.pose.txt" in w and "not a rigid transform" in w for w in warnings)
    assert reader.up_axis == "z"  # from frame 0, the first usable pose


def test_seven_scenes_scene_folder_is_a_one_line_error_naming_its_sequences(tmp_path: Path) -> None:
    scene = tmp_path / "chess"
    for name in ("seq-02", "seq-01", "seq-04"):
        build_seven_scenes(scene / name, numbers=(0,))
    (scene / "seq-03.zip").write_bytes(b"still zipped")
    (scene / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    assert SevenScenesReader.detect(scene, ReaderOptions())  # claimed, so that the error says what to pass
    with pytest.raises(UserError) as raised:
        SevenScenesReader(scene)
    message = str(raised.value)
    assert "\n" not in message and str(scene) in message
    assert "seq-01, seq-02, seq-04" in message and "seq-03" not in message


def test_seven_scenes_empty_folder_is_a_user_error(tmp_path: Path) -> None:
    (tmp_path / "seq-01").mkdir()
    assert not SevenScenesReader.detect(tmp_path / "seq-01", ReaderOptions())
    with pytest.raises(UserError, match="no depth frames found"):
        SevenScenesReader(tmp_path / "seq-01")
    with pytest.raises(UserError, match="folder not found"):
        SevenScenesReader(tmp_path / "seq-09")


# --- Replica (NICE-SLAM) ------------------------------------------------------------------------


def test_replica_depth_poses_and_defaults(tmp_path: Path) -> None:
    root = tmp_path / "Replica" / "room0"
    written = build_replica(root, count=3)
    reader = ReplicaReader(root)
    assert reader.total_entries == 3 and Path(reader.pose_source) == root / "traj.txt"
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 1, 2] and reader.skipped.total == 0
    for frame in frames:
        pose, raw = written[frame.index]
        np.testing.assert_array_equal(frame.depth == 0, raw == 0)
        np.testing.assert_array_equal(frame.depth, raw.astype(np.float32) / np.float32(6553.5))
        np.testing.assert_allclose(frame.depth[raw > 0], raw[raw > 0] / 6553.5, rtol=1e-6)
        np.testing.assert_array_equal(frame.pose, pose)  # %.18e: the very same doubles
        np.testing.assert_allclose(frame.intrinsics, [[600, 0, 599.5], [0, 600, 339.5], [0, 0, 1]])
        assert frame.timestamp == pytest.approx(frame.index / 30.0)
    assert reader.depth_scale == 6553.5 and reader.depth_scale_source == "replica default"
    assert reader.intrinsics_source.startswith("NICE-SLAM Replica")
    assert reader.up_axis == "z" and reader.floor_height is None


def test_replica_auto_up_and_options_override(tmp_path: Path) -> None:
    written = build_replica(tmp_path / "office0", count=2, world=Z_UP_TO_Y_UP)
    assert ReplicaReader(tmp_path / "office0").up_axis == "y"
    options = ReaderOptions(up="z", intrinsics=(30.0, 31.0, 7.5, 5.5), depth_scale=1000.0)
    reader = ReplicaReader(tmp_path / "office0", options)
    assert reader.up_axis == "z" and reader.depth_scale_source == "--depth-scale"
    frame = next(iter(reader))
    np.testing.assert_allclose(frame.intrinsics, [[30, 0, 7.5], [0, 31, 5.5], [0, 0, 1]])
    np.testing.assert_array_equal(frame.depth, written[0][1].astype(np.float32) / np.float32(1000.0))


def test_replica_bad_lines_and_frames_past_the_trajectory_are_skipped(tmp_path: Path, caplog) -> None:
    root = tmp_path / "room1"
    written = build_replica(root, count=7, lines=5)
    lines = (root / "traj.txt").read_text().splitlines()
    lines[1] = " ".join(["one"] * 16)
    lines[2] = " ".join(lines[2].split()[:15])  # 15 numbers
    not_rigid = camera_pose(3)
    not_rigid[:3, 3] = 0
    not_rigid[3] = (0.5, 0, 0, 1)  # a last row that is not (0, 0, 0, 1)
    lines[3] = replica_line(not_rigid)
    (root / "traj.txt").write_text("\n".join(lines) + "\n\n")  # trailing blank lines are no frames
    reader = ReplicaReader(root)
    assert reader.total_entries == 7
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 4]
    np.testing.assert_array_equal(frames[1].pose, written[4][0])
    assert dict(reader.skipped.reasons) == {SkipReason.BAD_POSE: 3, SkipReason.NO_POSE: 2}
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "principal point" not in r.getMessage()]
    assert any("depth000001.png" in w and "traj.txt line 2" in w and "not a number" in w for w in warnings)
    assert any("depth000002.png" in w and "expected 16 numbers, found 15 values" in w for w in warnings)
    assert any("depth000003.png" in w and "not a rigid transform (traj.txt line 4)" in w for w in warnings)
    assert any("depth000006.png" in w and "traj.txt has only 5 lines" in w for w in warnings)


def test_replica_poses_go_by_frame_number_and_extra_lines_are_ignored(tmp_path: Path) -> None:
    root = tmp_path / "room2"
    written = build_replica(root, count=4, lines=9)
    (root / "results" / "depth000001.png").unlink()  # a missing image does not shift the later poses
    reader = ReplicaReader(root)
    frames = list(reader)
    assert [frame.index for frame in frames] == [0, 2, 3] and reader.skipped.total == 0
    for frame in frames:
        np.testing.assert_array_equal(frame.pose, written[frame.index][0])


def test_replica_needs_traj_and_depth_images(tmp_path: Path) -> None:
    root = tmp_path / "room3"
    build_replica(root, count=1)
    (root / "traj.txt").unlink()
    assert not ReplicaReader.detect(root, ReaderOptions())
    with pytest.raises(UserError, match="traj.txt: not found"):
        ReplicaReader(root)
    (root / "traj.txt").write_text("")
    for path in (root / "results").glob("depth*.png"):
        path.unlink()
    assert not ReplicaReader.detect(root, ReaderOptions())


# --- detection is strict both ways ------------------------------------------------------------


@pytest.fixture
def every_layout(tmp_path: Path) -> dict[str, Path]:
    build_scannet(tmp_path / "scannet")
    build_tum(tmp_path / "tum_fr1", [1.0], [1.0])
    build_redwood(tmp_path / "redwood")
    build_seven_scenes(tmp_path / "7scenes" / "seq-01")
    build_replica(tmp_path / "replica", count=2)
    return {
        "scannet": tmp_path / "scannet",
        "tum": tmp_path / "tum_fr1",
        "redwood": tmp_path / "redwood",
        "7scenes": tmp_path / "7scenes" / "seq-01",
        "7scenes scene": tmp_path / "7scenes",
        "replica": tmp_path / "replica",
    }


def test_each_reader_claims_only_its_own_layout(every_layout: dict[str, Path]) -> None:
    claims = {
        "scannet": ScanNetReader, "tum": TumReader, "redwood": RedwoodReader,
        "7scenes": SevenScenesReader, "7scenes scene": SevenScenesReader, "replica": ReplicaReader,
    }
    for layout, folder in every_layout.items():
        for reader in (ScanNetReader, TumReader, RedwoodReader, SevenScenesReader, ReplicaReader):
            assert reader.detect(folder, ReaderOptions()) == (reader is claims[layout]), (layout, reader)


def test_other_formats_with_stray_seven_scenes_or_replica_files_are_not_claimed(every_layout) -> None:
    for layout in ("scannet", "tum", "redwood"):
        folder = every_layout[layout]
        write_png(folder / "frame-000000.depth.png", raw_depth(0))
        write_png(folder / "results" / "depth000000.png", raw_depth(0))
        (folder / "traj.txt").write_text(replica_line(camera_pose(0)) + "\n")
        assert not SevenScenesReader.detect(folder, ReaderOptions()), layout
        assert not ReplicaReader.detect(folder, ReaderOptions()), layout


# --- the same frames in two formats -----------------------------------------------------------

ROOM_WIDTH, ROOM_HEIGHT, ROOM_FRAMES = 80, 60, 6
ROOM_K = np.array([[72.0, 0.0, 39.5], [0.0, 72.0, 29.5], [0.0, 0.0, 1.0]])
SAME_OPTIONS = ReaderOptions(up="z", intrinsics=(72.0, 72.0, 39.5, 29.5), depth_scale=1000.0)


@pytest.fixture(scope="module")
def room_in_three_formats(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The analytic room (z up) with holes punched in, as a ScanNet export (ScanNetWriter), a 7-Scenes
    folder (holes 65535, tab-separated poses) and a Replica folder (millimetres, read with
    --depth-scale 1000), each quantised as ScanNetWriter does: depth to 1 mm, poses to 9 decimals."""
    base = tmp_path_factory.mktemp("room_formats")
    room = box_room()
    scannet = ScanNetWriter(base / "scannet", ROOM_K)
    seven = base / "chess" / "seq-01"
    seven.mkdir(parents=True)
    replica = base / "Replica" / "room0"
    traj_lines = []
    for index, pose in enumerate(orbit_trajectory(ROOM_FRAMES)):
        depth = room.render_depth(pose, ROOM_K, ROOM_WIDTH, ROOM_HEIGHT).copy()
        depth[index % 5 :: 7, index % 3 :: 4] = 0.0  # holes, differently placed in each frame
        scannet.write(Frame(index, index / 30.0, depth, ROOM_K, pose))
        millimetres = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        assert (millimetres == 0).any() and not (millimetres == 65535).any()
        write_png(seven / f"frame-{index:06d}.depth.png", np.where(millimetres == 0, 65535, millimetres))
        (seven / f"frame-{index:06d}.pose.txt").write_text(seven_scenes_pose_text(pose, "{:.9f}".format))
        write_png(replica / "results" / f"depth{index:06d}.png", millimetres)
        traj_lines.append(replica_line(pose, "{:.9f}"))
    (replica / "traj.txt").write_text("\n".join(traj_lines) + "\n")
    return {"scannet": base / "scannet", "7scenes": seven, "replica": replica}


@pytest.mark.parametrize(("name", "reader_class"), [("7scenes", SevenScenesReader), ("replica", ReplicaReader)])
def test_the_same_frames_read_the_same_as_from_a_scannet_export(room_in_three_formats, name, reader_class) -> None:
    reference = list(ScanNetReader(room_in_three_formats["scannet"], SAME_OPTIONS))
    ours = list(reader_class(room_in_three_formats[name], SAME_OPTIONS))
    assert len(ours) == len(reference) == ROOM_FRAMES
    for theirs, mine in zip(reference, ours):
        assert mine.index == theirs.index and mine.timestamp == theirs.timestamp
        assert mine.depth.dtype == theirs.depth.dtype and np.array_equal(mine.depth, theirs.depth)
        assert (mine.depth == 0).any()
        assert np.array_equal(mine.pose, theirs.pose) and np.array_equal(mine.intrinsics, theirs.intrinsics)


@pytest.mark.slow
def test_a_seven_scenes_folder_maps_bit_identically_to_the_scannet_export(
    taichi_cpu, room_in_three_formats, tmp_path: Path
) -> None:
    from scfusion_ti.run.folder import RunFolderLock
    from scfusion_ti.run.session import RunSession

    config = replace(Config(), pipeline={"completion": False})
    states = {}
    for name, reader_class in (("scannet", ScanNetReader), ("7scenes", SevenScenesReader)):
        reader = reader_class(room_in_three_formats[name], SAME_OPTIONS)
        out = tmp_path / name
        out.mkdir()
        with RunFolderLock(out):
            result = RunSession(reader, config, out, str(room_in_three_formats[name]), progress=False).run()
        assert result.timings["frames"]["integrated"] == ROOM_FRAMES
        with np.load(out / "map_state.npz") as arrays:
            states[name] = {key: arrays[key] for key in arrays.files}
    scannet, seven = states["scannet"], states["7scenes"]
    assert set(scannet) == set(seven)
    log_odds = [key for key in scannet if "log_odds" in key]
    assert log_odds, sorted(scannet)
    assert np.count_nonzero(scannet[log_odds[0]]) > 1000
    for key in scannet:
        np.testing.assert_array_equal(seven[key], scannet[key], err_msg=key)


# --- registry: fails until the lead adds the two readers to sensor/registry.py READERS -------------


def test_registry_detects_seven_scenes_and_replica(every_layout: dict[str, Path]) -> None:
    from scfusion_ti.sensor.registry import READERS, detect_format, open_source

    for layout in ("scannet", "tum", "redwood", "7scenes", "replica"):
        assert detect_format(every_layout[layout], ReaderOptions()) == layout
    assert READERS["7scenes"] is SevenScenesReader and READERS["replica"] is ReplicaReader
    assert type(open_source(every_layout["replica"])) is ReplicaReader
    with pytest.raises(UserError, match="seq-01"):
        open_source(every_layout["7scenes scene"])
