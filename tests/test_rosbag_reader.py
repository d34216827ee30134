"""The rosbag reader (scfusion_ti/sensor/rosbag.py): bags written here with rosbags' own writers from
a tiny simulated sequence; the same frames as a ScanNet export and as a bag give the same frames and
identical maps. Real bags from ../shared/data are read where there are any."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the rosbag extra (rosbags) is not installed")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from scfusion_ti.errors import UserError  # noqa: E402
from scfusion_ti.sensor.base import ReaderOptions  # noqa: E402
from scfusion_ti.sensor.depth_png import read_depth_png  # noqa: E402
from scfusion_ti.sensor.registry import detect_format, open_source  # noqa: E402
from scfusion_ti.sensor.tum import pose_from_tum  # noqa: E402

FRAMES = 6
DEPTH_TOPIC = "/camera/depth/image_raw"
INFO_TOPIC = "/camera/depth/camera_info"
OPTICAL = "camera_depth_optical_frame"
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


class Sequence:
    """Raw uint16 depth (mm), intrinsics, and camera-to-world poses given as quaternions, with the
    matrices the quaternions stand for (what any reader of them computes)."""

    def __init__(self, raws: list[np.ndarray], intrinsics: np.ndarray, quaternions: list[tuple[float, ...]]):
        self.raws, self.intrinsics, self.quaternions = raws, intrinsics, quaternions
        self.poses = [pose_from_tum(list(values)) for values in quaternions]
        self.stamps = [(100 + i // 30, (i % 30) * 33_333_333) for i in range(len(raws))]


@pytest.fixture(scope="module")
def sequence() -> Sequence:
    from scfusion_ti.api import open_sequence

    reader = open_sequence("sim:0", sim_frames=20)
    raws, quaternions = [], []
    for entry in reader.entries[:FRAMES]:
        raws.append(read_depth_png(entry.depth_path))
        pose = reader._pose_of(entry)
        qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
        quaternions.append((*map(float, pose[:3, 3]), float(qx), float(qy), float(qz), float(qw)))
    return Sequence(raws, reader.intrinsics.copy(), quaternions)


def write_scannet(root: Path, sequence: Sequence) -> Path:
    """A ScanNet export of the sequence, every number printed exactly (repr), so that it reads back bit for bit."""
    for folder in ("depth", "pose", "intrinsic"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = sequence.intrinsics
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", intrinsic, fmt="%.17g")
    for number, (raw, pose) in enumerate(zip(sequence.raws, sequence.poses)):
        assert cv2.imwrite(str(root / "depth" / f"{number}.png"), raw)
        np.savetxt(root / "pose" / f"{number}.txt", pose, fmt="%.17g")
    return root


def _messages(store, sequence: Sequence, ros1: bool, encoding: str, pose_kind: str):
    """(topic, msgtype, timestamp ns, message) of the sequence: camera_info, depth, and the poses as
    pose_kind: "pose" (PoseStamped of the optical frame), "odometry" (Odometry of camera_link, tf_static
    camera_link -> optical identity), "tf" (/tf world -> camera_link, /tf_static camera_link -> optical)."""
    types = store.types
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]

    def header(i: int, frame: str):
        stamp = Time(sec=sequence.stamps[i][0], nanosec=sequence.stamps[i][1])
        return Header(seq=i, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    height, width = sequence.raws[0].shape
    K = sequence.intrinsics.reshape(-1).astype(np.float64)
    info_fields = {"D": np.zeros(5), "K": K, "R": np.eye(3).reshape(-1), "P": np.zeros(12)} if ros1 else \
        {"d": np.zeros(5), "k": K, "r": np.eye(3).reshape(-1), "p": np.zeros(12)}
    roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    Point, Quaternion = types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Quaternion"]
    Vector3 = types["geometry_msgs/msg/Vector3"]
    Pose, Transform = types["geometry_msgs/msg/Pose"], types["geometry_msgs/msg/Transform"]
    TransformStamped = types["geometry_msgs/msg/TransformStamped"]
    identity = Transform(translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    out = []
    body = OPTICAL if pose_kind == "pose" else "camera_link"
    if pose_kind in ("odometry", "tf"):
        static = TransformStamped(header=header(0, "camera_link"), child_frame_id=OPTICAL, transform=identity)
        out.append(("/tf_static", "tf2_msgs/msg/TFMessage", 0, types["tf2_msgs/msg/TFMessage"](transforms=[static])))
    for i, raw in enumerate(sequence.raws):
        time_ns = sequence.stamps[i][0] * 1_000_000_000 + sequence.stamps[i][1]
        out.append((INFO_TOPIC, "sensor_msgs/msg/CameraInfo", time_ns, types["sensor_msgs/msg/CameraInfo"](
            header=header(i, OPTICAL), height=height, width=width, distortion_model="plumb_bob", **info_fields,
            binning_x=0, binning_y=0, roi=roi)))
        if encoding == "16UC1":
            data, step = raw.astype("<u2").view(np.uint8).reshape(-1), width * 2
        else:
            metres = raw.astype(np.float32) / np.float32(1000.0)
            metres[raw == 0] = np.nan
            data, step = metres.astype("<f4").view(np.uint8).reshape(-1), width * 4
        out.append((DEPTH_TOPIC, "sensor_msgs/msg/Image", time_ns, types["sensor_msgs/msg/Image"](
            header=header(i, OPTICAL), height=height, width=width, encoding=encoding, is_bigendian=0, step=step,
            data=data)))
        tx, ty, tz, qx, qy, qz, qw = sequence.quaternions[i]
        pose = Pose(position=Point(x=tx, y=ty, z=tz), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))
        if pose_kind == "pose":
            out.append(("/camera/pose", "geometry_msgs/msg/PoseStamped", time_ns,
                        types["geometry_msgs/msg/PoseStamped"](header=header(i, "world"), pose=pose)))
        elif pose_kind == "odometry":
            covariance = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
            twist = types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=Vector3(x=0.0, y=0.0, z=0.0),
                                                       angular=Vector3(x=0.0, y=0.0, z=0.0)),
                covariance=np.zeros(36))
            out.append(("/odom", "nav_msgs/msg/Odometry", time_ns, types["nav_msgs/msg/Odometry"](
                header=header(i, "world"), child_frame_id=body, pose=covariance, twist=twist)))
        elif pose_kind == "tf":
            moving = TransformStamped(header=header(i, "world"), child_frame_id="camera_link", transform=Transform(
                translation=Vector3(x=tx, y=ty, z=tz), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
            out.append(("/tf", "tf2_msgs/msg/TFMessage", time_ns, types["tf2_msgs/msg/TFMessage"](transforms=[moving])))
    return out


def _ros1_store():
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return store


def write_bag(path: Path, sequence: Sequence, encoding: str = "16UC1", pose_kind: str = "pose") -> Path:
    """The sequence as a ROS 1 .bag (path ends .bag) or a ROS 2 bag folder of .mcap or .db3 storage
    (path ends .mcap or .db3: the folder's name); returns what to open."""
    ros1 = path.suffix == ".bag"
    store = _ros1_store() if ros1 else get_typestore(Stores.ROS2_HUMBLE)
    messages = _messages(store, sequence, ros1, encoding, pose_kind)
    if ros1:
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if path.suffix == ".mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path.with_suffix(""), version=9, storage_plugin=plugin)
    connections = {}
    with writer:
        for topic, msgtype, time_ns, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            data = store.serialize_ros1(message, msgtype) if ros1 else store.serialize_cdr(message, msgtype)
            writer.write(connections[topic], time_ns, data)
    if ros1:
        return path
    folder = path.with_suffix("")
    return folder


def _frames(source: Path, **options) -> list:
    return list(open_source(source, ReaderOptions(**options)))


def _assert_same_frames(left: list, right: list) -> None:
    assert len(left) == len(right) == FRAMES
    for a, b in zip(left, right):
        assert np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.intrinsics, b.intrinsics)
        assert np.array_equal(a.pose, b.pose)


@pytest.mark.parametrize("name, encoding, pose_kind", [
    ("ros1.bag", "16UC1", "pose"),
    ("ros2.mcap", "32FC1", "tf"),
    ("ros2.db3", "16UC1", "odometry"),
])
def test_bag_frames_equal_the_scannet_export(tmp_path, sequence, name, encoding, pose_kind):
    scannet = _frames(write_scannet(tmp_path / "scannet", sequence), up="z")
    bag = write_bag(tmp_path / name, sequence, encoding, pose_kind)
    assert detect_format(bag, ReaderOptions()) == "rosbag"
    _assert_same_frames(scannet, _frames(bag, up="z"))
    if name.endswith(".mcap") or name.endswith(".db3"):  # the storage file itself opens too
        storage = next(bag.glob(f"*{Path(name).suffix}"))
        _assert_same_frames(scannet, _frames(storage, up="z"))


def _map_arrays(reader) -> dict[str, np.ndarray]:
    from scfusion_ti.api import reconstruction
    from scfusion_ti.config import load_config

    config = load_config(overrides=["pipeline.completion=false"])
    with reconstruction(config, reader) as system:
        for frame in reader:
            system.integrate(frame)
        system.finish()
        return system.export()


def test_bag_and_scannet_export_give_identical_maps(tmp_path, sequence):
    scannet = open_source(write_scannet(tmp_path / "scannet", sequence), ReaderOptions(up="z"))
    expected = _map_arrays(scannet)
    assert int(np.count_nonzero(expected["state"] == 2)) > 1000  # occupied voxels: a real map, not an empty one
    for name, encoding, pose_kind in (("ros1.bag", "16UC1", "pose"), ("ros2.mcap", "32FC1", "tf")):
        bag = open_source(write_bag(tmp_path / name, sequence, encoding, pose_kind), ReaderOptions(up="z"))
        got = _map_arrays(bag)
        assert sorted(got) == sorted(expected)
        for key in expected:
            assert np.array_equal(got[key], expected[key]), f"{name}: {key} differs"


def test_topics_are_chosen_by_flag_or_detected(tmp_path, sequence):
    bag = write_bag(tmp_path / "ros1.bag", sequence)
    reader = open_source(bag, ReaderOptions(up="z"))
    chosen = reader.topics()
    assert (chosen.depth, chosen.camera_info, chosen.pose) == (DEPTH_TOPIC, INFO_TOPIC, "/camera/pose")
    assert reader.intrinsics_source.startswith(INFO_TOPIC)
    with pytest.raises(UserError, match=r"--depth-topic /nope: no such topic \(Image topics: /camera/depth/image_raw\)$"):
        open_source(bag, ReaderOptions(depth_topic="/nope"))
    with pytest.raises(UserError, match=r"--pose-topic /camera/depth/camera_info: a sensor_msgs/msg/CameraInfo topic, "
                                        r"not PoseStamped"):
        open_source(bag, ReaderOptions(pose_topic=INFO_TOPIC))
    with pytest.raises(UserError, match=r"--pose-topic tf: the bag has no /tf topic$"):
        open_source(bag, ReaderOptions(pose_topic="tf"))
    fixed = open_source(bag, ReaderOptions(up="z", intrinsics=(500.0, 500.0, 319.5, 239.5)))
    assert fixed.intrinsics[0, 0] == 500.0


def test_a_bag_without_poses_needs_odometry(tmp_path, sequence):
    bag = write_bag(tmp_path / "ros1.bag", sequence, pose_kind="none")
    with pytest.raises(UserError, match=r"no poses recorded .*; pass --odometry depth-icp to estimate the poses"):
        open_source(bag, ReaderOptions())
    frames = _frames(bag, poses=False)
    assert len(frames) == FRAMES and all(np.isnan(frame.pose).all() for frame in frames)  # frame.NO_POSE


def test_unsupported_encoding_and_damaged_bag_are_one_line_errors(tmp_path, sequence):
    bag = write_bag(tmp_path / "ros1.bag", sequence, encoding="rgb8")
    with pytest.raises(UserError, match=r"has 'rgb8' images; depth is 16UC1 \(or mono16\) or 32FC1"):
        open_source(bag, ReaderOptions())
    damaged = tmp_path / "damaged.bag"
    damaged.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    with pytest.raises(UserError) as error:
        open_source(damaged, ReaderOptions())
    assert "cannot open the rosbag" in str(error.value) and "\n" not in str(error.value)


def test_missing_rosbags_package_names_the_extra(tmp_path, sequence, monkeypatch):
    import builtins

    bag = write_bag(tmp_path / "ros1.bag", sequence)
    real_import = builtins.__import__

    def no_rosbags(name, *args, **kwargs):
        if name == "rosbags" or name.startswith("rosbags."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    with pytest.raises(UserError, match=r"needs the rosbags package .*install the rosbag extra"):
        open_source(bag, ReaderOptions())


def _shared_bags() -> list[Path]:
    if not SHARED.is_dir():
        return []
    found = [path for path in sorted(SHARED.rglob("*")) if path.suffix in (".bag", ".db3", ".mcap")]
    folders = {path.parent for path in found if (path.parent / "metadata.yaml").is_file()}
    return [path for path in found if path.parent not in folders] + sorted(folders)


@pytest.mark.skipif(not _shared_bags(), reason=f"no rosbag sample (.bag, .db3, .mcap) in {SHARED}")
@pytest.mark.parametrize("bag", _shared_bags() or [None])
def test_shared_bag_samples_read(bag):
    reader = open_source(bag, ReaderOptions(frames=5, poses=False))
    frames = list(reader)
    assert frames and all(frame.depth.dtype == np.float32 and frame.depth.max() > 0 for frame in frames)


def test_inspect_lists_the_topics_and_the_ones_read(tmp_path, sequence):
    bag = write_bag(tmp_path / "ros1.bag", sequence, pose_kind="tf")
    done = subprocess.run([sys.executable, "-m", "runners.cli", "inspect", str(bag)], cwd=Path(__file__).parents[1],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "COLUMNS": "200"})
    assert done.returncode == 0, done.stderr
    assert "rosbag (detected)" in done.stdout and "tf world -> camera_depth_optical_frame" in done.stdout
    assert f"{DEPTH_TOPIC}  sensor_msgs/msg/Image  <- depth" in done.stdout
    assert "/tf_static  tf2_msgs/msg/TFMessage  <- poses" in done.stdout
