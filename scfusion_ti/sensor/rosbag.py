"""rosbag recordings (DESIGN.md section 7), read with the `rosbags` package (pure Python, the rosbag
extra): a ROS 1 `.bag` file, a ROS 2 `.db3` or `.mcap` file, or a ROS 2 bag folder (metadata.yaml).

What is read:

- depth: a sensor_msgs/Image topic, encoding 16UC1 or mono16 (raw units, 1000 per metre by default:
  millimetres, as ROS's OpenNI and RealSense drivers publish) or 32FC1 (metres; NaN, infinite and
  negative values are holes); `--depth-scale` replaces either unit. The frame's timestamp is its
  header stamp (the bag's receive time where the stamp is 0).
- intrinsics: the first sensor_msgs/CameraInfo message of the depth camera's topic (its K), unless
  `--intrinsics`.
- poses (camera-to-world, the depth image's optical frame in the world): one of
  - a geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic: the pose of the depth image's
    frame itself (header.frame_id of the images) in the pose's frame;
  - a nav_msgs/Odometry topic: the pose of its child_frame_id, followed by the tf transforms from
    that frame to the image's frame where the two differ;
  - `tf`: /tf and /tf_static, from the root of the image frame's transform tree to the image's frame.
  A pose between two messages is interpolated (position linearly, rotation by slerp) when they are
  at most MAX_INTERPOLATION_GAP_S apart, else the nearest message within MAX_TIME_DIFFERENCE_S is
  used; a frame with neither is skipped (depth without a pose). No pose source at all is a one-line
  error unless the reader is opened for odometry (ReaderOptions.poses False).

Topics are chosen with `--depth-topic`, `--camera-info-topic` and `--pose-topic` (a topic or `tf`);
by default: the only Image topic whose name has "depth" in it (else the only Image topic); the
CameraInfo topic beside it (`<namespace>/camera_info`), else the only one; the only pose-typed topic,
else tf where /tf reaches the image's frame, else none. Where a choice is ambiguous the error lists
the candidates. The up axis is `auto` (ROS worlds are z up, REP 103, but a SLAM system's may not
be); no floor is assumed.

The bag is read twice: once when opened (every message of the chosen topics, to list the depth
frames and gather the poses), and once per pass over the frames, streamed in order.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_problem
from scfusion_ti.sensor.base import ODOMETRY_HINT, Entry, ReaderOptions, SequenceReader
from scfusion_ti.sensor.skips import FrameSkip, SkipReason
from scfusion_ti.sensor.tum import pose_from_tum

log = logging.getLogger("scfusion")

ROSBAG_SUFFIXES = (".bag", ".db3", ".mcap")
INSTALL_HINT = "pip install -c constraints.txt -e '.[rosbag]' (make setup installs it)"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_TYPES = (POSE_STAMPED, POSE_COVARIANCE, ODOMETRY)
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
TF = "tf"  # --pose-topic tf
UNSIGNED_ENCODINGS = ("16uc1", "mono16")
FLOAT_ENCODINGS = ("32fc1",)
MAX_INTERPOLATION_GAP_S = 0.2  # two poses at most this far apart bracket a frame: interpolated
MAX_TIME_DIFFERENCE_S = 0.02  # otherwise the nearest pose, within this (as TUM's association)


def import_rosbags() -> Any:
    """The rosbags modules this reader uses (a namespace), or a one-line UserError naming the extra."""
    try:
        from rosbags import highlevel, typesys  # optional: the rosbag extra
    except ImportError as error:
        raise UserError(f"reading a rosbag needs the rosbags package ({error}); install the rosbag extra: "
                        f"{INSTALL_HINT}") from None
    return _Modules(highlevel, typesys)


@dataclass(frozen=True)
class _Modules:
    highlevel: Any
    typesys: Any


def is_rosbag(root: Path) -> bool:
    """A .bag, .db3 or .mcap file, or a ROS 2 bag folder (metadata.yaml beside .db3 or .mcap files)."""
    if root.is_file():
        return root.suffix.lower() in ROSBAG_SUFFIXES
    return (root / "metadata.yaml").is_file() and any(
        path.suffix.lower() in (".db3", ".mcap") for path in root.iterdir())


def stamp_seconds(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def transform_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """4x4 from a geometry_msgs translation (x, y, z) and quaternion (x, y, z, w)."""
    return pose_from_tum([float(translation.x), float(translation.y), float(translation.z), float(rotation.x),
                          float(rotation.y), float(rotation.z), float(rotation.w)])


@dataclass
class TimedPoses:
    """4x4 transforms at increasing times (seconds), looked up by interpolation or nearest."""

    times: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)

    def add(self, time: float, pose: np.ndarray) -> None:
        self.times.append(time)
        self.poses.append(pose)

    def sort(self) -> None:
        order = sorted(range(len(self.times)), key=self.times.__getitem__)
        self.times = [self.times[i] for i in order]
        self.poses = [self.poses[i] for i in order]

    def at(self, time: float) -> tuple[np.ndarray | None, str]:
        """(the transform at `time`, "") or (None, why there is none)."""
        if not self.times:
            return None, "no pose messages"
        times = np.asarray(self.times)
        after = int(np.searchsorted(times, time))
        if after < len(times) and times[after] == time:
            return self.poses[after], ""
        if 0 < after < len(times) and times[after] - times[after - 1] <= MAX_INTERPOLATION_GAP_S:
            return _interpolate(self.poses[after - 1], self.poses[after],
                                (time - times[after - 1]) / (times[after] - times[after - 1])), ""
        nearest = min((i for i in (after - 1, after) if 0 <= i < len(times)), key=lambda i: abs(times[i] - time))
        gap = abs(float(times[nearest]) - time)
        if gap <= MAX_TIME_DIFFERENCE_S:
            return self.poses[nearest], ""
        return None, f"no pose within {MAX_TIME_DIFFERENCE_S * 1000:.0f} ms (the nearest is {gap * 1000:.0f} ms away)"


def _interpolate(before: np.ndarray, after: np.ndarray, share: float) -> np.ndarray:
    # scipy takes about a second to import, and the registry loads this module at every start-up.
    from scipy.spatial.transform import Rotation, Slerp

    rotations = Rotation.from_matrix(np.stack([before[:3, :3], after[:3, :3]]))
    pose = np.eye(4)
    pose[:3, :3] = Slerp([0.0, 1.0], rotations)([share]).as_matrix()[0]
    pose[:3, 3] = (1.0 - share) * before[:3, 3] + share * after[:3, 3]
    return pose


class TransformTree:
    """/tf and /tf_static: each child frame's parent and the transform parent-from-child (static:
    one; dynamic: timed)."""

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.dynamic: dict[str, TimedPoses] = {}

    def add(self, message: Any, static: bool) -> None:
        for transform in message.transforms:
            child = transform.child_frame_id.lstrip("/")
            self.parent[child] = transform.header.frame_id.lstrip("/")
            matrix = transform_matrix(transform.transform.translation, transform.transform.rotation)
            if static:
                self.static[child] = matrix
            else:
                self.dynamic.setdefault(child, TimedPoses()).add(stamp_seconds(transform.header.stamp), matrix)

    def finish(self) -> None:
        for timed in self.dynamic.values():
            timed.sort()

    def chain(self, frame: str) -> list[str]:
        """The frames from `frame` up to its tree's root (frame first)."""
        chain, seen = [frame], {frame}
        while chain[-1] in self.parent:
            parent = self.parent[chain[-1]]
            if parent in seen:  # a cycle: stop rather than loop
                break
            chain.append(parent)
            seen.add(parent)
        return chain

    def moves(self, frame: str) -> bool:
        """Whether a dynamic transform lies between `frame` and its root."""
        return any(link in self.dynamic for link in self.chain(frame)[:-1])

    def lookup(self, ancestor: str, frame: str, time: float) -> tuple[np.ndarray | None, str]:
        """ancestor-from-frame at `time` (ancestor must be on frame's chain), or (None, why)."""
        pose = np.eye(4)
        link = frame
        while link != ancestor:
            if link not in self.parent:
                return None, f"no tf transform from {ancestor!r} to {frame!r}"
            step, why = (self.static[link], "") if link in self.static else self.dynamic[link].at(time)
            if step is None:
                return None, f"tf {self.parent[link]} -> {link}: {why}"
            pose = step @ pose
            link = self.parent[link]
        return pose, ""


@dataclass
class RosEntry(Entry):
    width: int = 0
    height: int = 0
    encoding: str = ""


@dataclass
class _Topics:
    depth: str
    camera_info: str | None
    pose: str | None  # a topic, TF, or None


class RosbagReader(SequenceReader):
    format_name = "rosbag"
    default_up = "auto"
    accepts_file = True
    depth_scale = 1000.0  # 16UC1 millimetres; 32FC1 bags: 1 (metres), set when the encoding is known
    pose_source = ""
    colour_registered: ClassVar[bool | None] = None

    def __init__(self, root: Path, options: ReaderOptions = ReaderOptions()) -> None:
        self._modules = import_rosbags()
        self._chosen: _Topics | None = None
        self._all_topics: dict[str, str] | None = None  # topic -> message type
        self._stream: Iterator[tuple[int, Any]] | None = None
        self._stream_at = -1
        super().__init__(root, options)

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        return is_rosbag(root)

    # --- the bag ----------------------------------------------------------------------------
    @contextmanager
    def _open(self) -> Iterator[Any]:
        """The bag, opened (rosbags' AnyReader), closed on leaving; a one-line UserError if it cannot be."""
        modules = self._modules
        typesys = modules.typesys
        try:
            bag = modules.highlevel.AnyReader(
                [self.root], default_typestore=typesys.get_typestore(typesys.Stores.ROS2_HUMBLE))
            bag.open()
        except Exception as error:  # rosbags' reader errors, a damaged file, an unknown storage
            raise UserError(f"{self.root}: cannot open the rosbag ({_first_line(error)})") from None
        try:
            yield bag
        finally:
            bag.close()

    def _messages(self, bag: Any, topics: tuple[str, ...]) -> Iterator[tuple[str, int, Any]]:
        """(topic, bag time ns, deserialized message) of `topics`, in bag time order."""
        connections = [connection for connection in bag.connections if connection.topic in topics]
        if not connections:
            return
        try:
            for connection, timestamp, raw in bag.messages(connections=connections):
                yield connection.topic, timestamp, bag.deserialize(raw, connection.msgtype)
        except UserError:
            raise
        except Exception as error:
            raise UserError(f"{self.root}: cannot read the rosbag's {', '.join(topics)} "
                            f"({_first_line(error)})") from None

    def topic_types(self) -> dict[str, str]:
        """Every topic of the bag and its message type (for `scfusion inspect`)."""
        if self._all_topics is None:
            with self._open() as bag:
                self._all_topics = {name: info.msgtype or "?" for name, info in sorted(bag.topics.items())}
        return self._all_topics

    def topics(self) -> _Topics:
        """The depth, camera_info and pose topics, chosen (options) or detected (module docstring)."""
        if self._chosen is None:
            types = self.topic_types()
            depth = self._depth_topic(types)
            self._chosen = _Topics(depth, self._camera_info_topic(types, depth), self._pose_topic(types))
        return self._chosen

    def _depth_topic(self, types: dict[str, str]) -> str:
        images = [name for name, kind in types.items() if kind == IMAGE]
        chosen = self.options.depth_topic
        if chosen is not None:
            if types.get(chosen) != IMAGE:
                raise UserError(f"{self.root}: --depth-topic {chosen}: {_not_a(types, chosen, 'sensor_msgs/Image')} "
                                f"(Image topics: {_listed(images)})")
            return chosen
        named = [name for name in images if "depth" in name.lower()]
        if len(named) == 1:
            return named[0]
        if len(named) > 1:
            raise UserError(f"{self.root}: several depth image topics ({_listed(named)}): pass --depth-topic")
        if len(images) == 1:
            return images[0]
        if images:
            raise UserError(f"{self.root}: several Image topics and none named depth ({_listed(images)}): "
                            "pass --depth-topic")
        raise UserError(f"{self.root}: no sensor_msgs/Image topic (topics: {_listed(list(types))})")

    def _camera_info_topic(self, types: dict[str, str], depth: str) -> str | None:
        infos = [name for name, kind in types.items() if kind == CAMERA_INFO]
        chosen = self.options.camera_info_topic
        if chosen is not None:
            if types.get(chosen) != CAMERA_INFO:
                raise UserError(f"{self.root}: --camera-info-topic {chosen}: "
                                f"{_not_a(types, chosen, 'sensor_msgs/CameraInfo')} (CameraInfo topics: {_listed(infos)})")
            return chosen
        namespace = depth.rsplit("/", 1)[0]
        beside = f"{namespace}/camera_info"
        if beside in infos:
            return beside
        under = [name for name in infos if name.startswith(namespace + "/")]
        if len(under) == 1:
            return under[0]
        return infos[0] if len(infos) == 1 else None

    def _pose_topic(self, types: dict[str, str]) -> str | None:
        poses = [name for name, kind in types.items() if kind in POSE_TYPES]
        chosen = self.options.pose_topic
        if chosen is not None:
            if chosen == TF:
                if TF_TOPIC not in types:
                    raise UserError(f"{self.root}: --pose-topic tf: the bag has no {TF_TOPIC} topic")
                return TF
            if types.get(chosen) not in POSE_TYPES:
                kind = _not_a(types, chosen, "PoseStamped, PoseWithCovarianceStamped or Odometry")
                raise UserError(f"{self.root}: --pose-topic {chosen}: {kind} (pose topics: {_listed(poses)}; or tf)")
            return chosen
        if len(poses) == 1:
            return poses[0]
        if len(poses) > 1:
            raise UserError(f"{self.root}: several pose topics ({_listed(poses)}): pass --pose-topic (or tf)")
        return TF if TF_TOPIC in types else None

    # --- what a format provides -------------------------------------------------------------
    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        topic = self.topics().camera_info
        if topic is None:
            raise UserError(f"{self.root}: no CameraInfo topic for {self.topics().depth}: pass --camera-info-topic "
                            "or --intrinsics fx,fy,cx,cy")
        with self._open() as bag:
            for _, _, message in self._messages(bag, (topic,)):
                values = getattr(message, "k", None)
                values = getattr(message, "K", None) if values is None else values
                matrix = np.asarray(values, np.float64).reshape(3, 3)
                problem = intrinsics_problem(matrix)
                if problem is not None:
                    raise UserError(f"{self.root}: {topic}: unusable intrinsics ({problem}); pass --intrinsics")
                return matrix, f"{topic} (K of its first message)"
        raise UserError(f"{self.root}: {topic} has no message: pass --intrinsics fx,fy,cx,cy")

    def _list_entries(self) -> list[Entry]:
        topics = self.topics()
        entries: list[RosEntry] = []
        frame_ids: list[str] = []
        with self._open() as bag:
            for _, timestamp, image in self._messages(bag, (topics.depth,)):
                stamp = stamp_seconds(image.header.stamp)
                entries.append(RosEntry(
                    index=len(entries), timestamp=stamp if stamp > 0 else timestamp * 1e-9,
                    depth_path=Path(f"{self.root}:{topics.depth}#{len(entries)}"),
                    width=int(image.width), height=int(image.height), encoding=str(image.encoding),
                ))
                frame_ids.append(image.header.frame_id.lstrip("/"))
        if not entries:
            return []
        self._set_depth_units(entries[0].encoding, topics.depth)
        self.image_frame = frame_ids[0]
        self._attach_poses(entries, topics)
        return list(entries)

    def _set_depth_units(self, encoding: str, topic: str) -> None:
        kind = encoding.lower()
        if kind not in UNSIGNED_ENCODINGS + FLOAT_ENCODINGS:
            raise UserError(f"{self.root}: {topic} has {encoding!r} images; depth is 16UC1 (or mono16) or 32FC1 "
                            "(pass --depth-topic for another topic)")
        self.encoding = encoding  # the sequence's (its first image's): others are skipped
        if self.options.depth_scale is None:
            self.depth_scale = 1.0 if kind in FLOAT_ENCODINGS else 1000.0
            self.depth_scale_source = f"rosbag {encoding} default"

    def _attach_poses(self, entries: list[RosEntry], topics: _Topics) -> None:
        if topics.pose is None:
            if self.options.poses:
                raise UserError(f"{self.root}: no poses recorded (no PoseStamped, Odometry or /tf topic); {ODOMETRY_HINT}")
            for entry in entries:
                entry.missing_pose = "the rosbag has no pose topic"
            return
        tree = TransformTree()
        timed = TimedPoses()
        body = self.image_frame
        wanted = (TF_TOPIC, TF_STATIC_TOPIC) if topics.pose == TF else (topics.pose, TF_TOPIC, TF_STATIC_TOPIC)
        with self._open() as bag:
            for topic, _, message in self._messages(bag, wanted):
                if topic in (TF_TOPIC, TF_STATIC_TOPIC):
                    tree.add(message, static=topic == TF_STATIC_TOPIC)
                    continue
                pose = message.pose.pose if hasattr(message.pose, "pose") else message.pose  # Odometry, WithCovariance
                timed.add(stamp_seconds(message.header.stamp), transform_matrix(pose.position, pose.orientation))
                child = getattr(message, "child_frame_id", "").lstrip("/")
                if child:
                    body = child
        tree.finish()
        timed.sort()
        if topics.pose == TF:
            self._poses_from_tree(entries, tree)
        else:
            self._poses_from_topic(entries, topics.pose, timed, tree, body)

    def _poses_from_tree(self, entries: list[RosEntry], tree: TransformTree) -> None:
        frame = self.image_frame
        root = tree.chain(frame)[-1]
        if root == frame or not tree.moves(frame):
            problem = (f"no tf transform reaches the depth images' frame {frame!r}" if root == frame
                       else f"the tf transforms from {root!r} to the depth images' frame {frame!r} never change")
            if self.options.poses:
                raise UserError(f"{self.root}: {problem}; pass --pose-topic, or {ODOMETRY_HINT}")
            for entry in entries:
                entry.missing_pose = problem
            return
        self.pose_source = f"tf {root} -> {frame}"
        for entry in entries:
            entry.pose, why = tree.lookup(root, frame, entry.timestamp)
            entry.missing_pose = why or None
            entry.pose_origin = f"{self.pose_source} at {entry.timestamp:.3f} s"

    def _poses_from_topic(self, entries: list[RosEntry], topic: str, timed: TimedPoses, tree: TransformTree,
                          body: str) -> None:
        frame = self.image_frame
        mount: np.ndarray | None = None  # body-from-image, where the pose is of another frame
        if body != frame:
            if body not in tree.chain(frame):
                raise UserError(f"{self.root}: {topic} gives the pose of {body!r}, and no tf transform leads from it "
                                f"to the depth images' frame {frame!r}")
            if not any(link in tree.dynamic for link in tree.chain(frame)[:tree.chain(frame).index(body)]):
                mount, _ = tree.lookup(body, frame, 0.0)
        self.pose_source = topic if body == frame else f"{topic} ({body}) and tf {body} -> {frame}"
        for entry in entries:
            pose, why = timed.at(entry.timestamp)
            if pose is not None and body != frame:
                link, why = (mount, "") if mount is not None else tree.lookup(body, frame, entry.timestamp)
                pose = None if link is None else pose @ link
            entry.pose, entry.missing_pose = pose, (why or None) if pose is None else None
            entry.pose_origin = f"{topic} at {entry.timestamp:.3f} s"

    # --- depth, streamed in order -------------------------------------------------------------
    def _depth_size(self, entry: Entry) -> tuple[int, int] | None:
        assert isinstance(entry, RosEntry)
        return (entry.width, entry.height) if entry.width > 0 and entry.height > 0 else None

    def _depth_messages(self) -> Iterator[tuple[int, Any]]:
        topic = self.topics().depth
        with self._open() as bag:
            for index, (_, _, image) in enumerate(self._messages(bag, (topic,))):
                yield index, image

    def _read_raw_depth(self, entry: Entry) -> np.ndarray:
        assert isinstance(entry, RosEntry)
        if self._stream is None or self._stream_at >= entry.index:  # a new pass, or going back
            self._stream = self._depth_messages()
            self._stream_at = -1
        for index, image in self._stream:
            self._stream_at = index
            if index == entry.index:
                return self._decode(entry, image)
        self._stream = None
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, entry.depth_path, "the message is no longer in the bag")

    def _decode(self, entry: RosEntry, image: Any) -> np.ndarray:
        encoding = str(image.encoding).lower()
        if encoding != self.encoding.lower():
            raise FrameSkip(SkipReason.BAD_DEPTH_FORMAT, entry.depth_path,
                            f"encoding {image.encoding!r}, the sequence's is {self.encoding!r}")
        dtype = np.dtype(np.uint16 if encoding in UNSIGNED_ENCODINGS else np.float32)
        dtype = dtype.newbyteorder(">" if image.is_bigendian else "<")
        height, width, step = int(image.height), int(image.width), int(image.step)
        data = np.asarray(image.data, np.uint8)
        if width <= 0 or height <= 0 or step < width * dtype.itemsize or data.size < step * height:
            raise FrameSkip(SkipReason.UNREADABLE_DEPTH, entry.depth_path,
                            f"{width}x{height} image, step {step}, with {data.size} bytes")
        rows = data[: step * height].reshape(height, step)[:, : width * dtype.itemsize]
        raw: np.ndarray = np.ascontiguousarray(rows).view(dtype).reshape(height, width).astype(dtype.newbyteorder("="))
        if raw.dtype == np.float32:  # metres: NaN, infinite and negative values are holes
            raw = np.where(np.isfinite(raw) & (raw > np.float32(0)), raw, np.float32(0)).astype(np.float32)
        return raw

    def __iter__(self) -> Iterator:
        self._stream = None  # each pass streams the bag from its start
        try:
            yield from super().__iter__()
        finally:
            self._stream = None


def _first_line(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


def _listed(names: list[str]) -> str:
    return ", ".join(names) if names else "none"


def _not_a(types: dict[str, str], topic: str, kind: str) -> str:
    return "no such topic" if topic not in types else f"a {types[topic]} topic, not {kind}"
