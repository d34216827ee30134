"""The odometry stage: poses estimated from the depth frames themselves, for recordings without
poses (`scfusion run --odometry depth-icp` or `kiss-icp`, the config's `odometry` section). It sits
between reading and mapping: `OdometryReader` wraps a reader opened with `ReaderOptions(poses=False)`
(which yields every frame, its pose `frame.NO_POSE`, and opens recordings without poses) and yields
the same frames with `pose` (camera-to-world) estimated by one of two methods: depth-icp
(sensor/depth_icp.py: projective point-to-plane ICP against keyframes, numpy and OpenCV) or
KISS-ICP. The readers never import KISS-ICP; this module imports it only when an `OdometryReader`
with method kiss-icp is made.

KISS-ICP (Vizzo et al., RA-L 2023; the `kiss-icp` package, the odometry extra) registers each
frame's point cloud to a local voxel map of the frames before it and returns the camera's pose in
the first frame's axes. The point cloud is the depth image back-projected through the intrinsics
(every `odometry.pixel_stride`-th pixel of each row and column, depth within
[`min_depth`, `max_depth`]), in the camera's OpenCV axes; no deskewing (a depth camera exposes a
frame at once). Its defaults are made for 360-degree LiDAR scans (2 m initial threshold, a map voxel
of max_range / 100); ours are for indoor depth cameras (docs/RESULTS.md has the accuracy on
simulated rooms).

The world: where the recording has a usable pose for its first selected frame, the estimated
trajectory starts there (`anchor`), so the map lies in the recording's world, with its up axis and
floor; the recorded poses of the later frames are not used. Otherwise the world is the first
camera's frame and the up axis, unless --up says otherwise, is minus its y axis (`auto`); the floor
is estimated from the map. Odometry runs in the thread that reads the frames (sensor playback),
before any frame can be dropped, so it sees every frame read.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from scfusion_ti.config import OdometryConfig
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import auto_up_axis, compose, world_to_map_for_up
from scfusion_ti.sensor.depth_icp import MIN_POINTS, DepthIcpOdometry, usable_depth, vertex_map
from scfusion_ti.sensor.frame import Frame

if TYPE_CHECKING:
    from scfusion_ti.sensor.base import SequenceReader

log = logging.getLogger("scfusion")

METHODS = ("depth-icp", "kiss-icp")
INSTALL_HINT = "pip install -c constraints.txt -e '.[odometry]' (make setup installs it)"


def import_kiss_icp() -> tuple[Any, Any]:
    """(KissICP, KISSConfig), or a one-line UserError naming the extra that installs them."""
    try:
        # Optional (the odometry extra): only when --odometry kiss-icp asks for it.
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as error:
        raise UserError(f"--odometry kiss-icp needs the kiss-icp package ({error}); install the odometry extra: "
                        f"{INSTALL_HINT}") from None
    return KissICP, KISSConfig


def depth_points(depth: np.ndarray, intrinsics: np.ndarray, stride: int = 1, min_depth: float = 0.0,
                 max_depth: float = np.inf) -> np.ndarray:
    """(N, 3) float64 points in the camera's OpenCV axes (x right, y down, z forward) of every
    `stride`-th pixel of each row and column whose depth (metres along the optical axis) is within
    [min_depth, max_depth]; holes (0) never count. depth-icp's back-projection, its valid pixels only."""
    points, valid = vertex_map(usable_depth(depth, min_depth, max_depth), intrinsics, stride)
    return np.ascontiguousarray(points[valid])


class KissIcpOdometry:
    """One pass of KISS-ICP over a sequence: `register(depth, intrinsics)` returns the frame's
    camera-to-first-camera pose (the identity for the first frame registered)."""

    def __init__(self, settings: OdometryConfig) -> None:
        kiss_icp, kiss_config = import_kiss_icp()
        config = kiss_config()
        config.data.min_range = float(settings.min_depth)
        config.data.max_range = float(settings.max_depth)
        config.data.deskew = False
        config.mapping.voxel_size = float(settings.voxel_size)
        config.registration.max_num_threads = int(settings.threads)
        config.adaptive_threshold.initial_threshold = float(settings.initial_threshold)
        config.adaptive_threshold.min_motion_th = float(settings.min_motion)
        self.settings = settings
        self._icp = kiss_icp(config)
        self.registered = 0
        self.seconds = 0.0  # spent registering
        self.coasted = 0  # frames with too few valid depth pixels: the previous pose kept

    def register(self, depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
        settings = self.settings
        start = time.perf_counter()
        points = depth_points(depth, intrinsics, settings.pixel_stride, settings.min_depth, settings.max_depth)
        if len(points) < MIN_POINTS:
            self.coasted += 1
            return np.array(self._icp.last_pose, np.float64)
        self._icp.register_frame(points, np.zeros(0))
        self.seconds += time.perf_counter() - start
        self.registered += 1
        return np.array(self._icp.last_pose, np.float64)


def make_odometry(settings: OdometryConfig) -> KissIcpOdometry | DepthIcpOdometry:
    """A fresh odometry of `settings.method` for one pass over a sequence."""
    if settings.method == "depth-icp":
        return DepthIcpOdometry(settings)
    return KissIcpOdometry(settings)


class OdometryReader:
    """`reader`'s frames with poses from the odometry of `settings` (settings.method must not be
    none). `reader` is opened with ReaderOptions(poses=False). Everything else a reader has
    (`len()`, `.intrinsics`, `.image_size()`, `.skipped`, `.root`, ...) is the wrapped reader's; the
    up axis, map frame, floor and first pose follow the world described in the module docstring.
    `trajectory`: the last pass's (frame index, timestamp, camera-to-world) of every frame yielded."""

    def __init__(self, reader: SequenceReader, settings: OdometryConfig) -> None:
        if settings.method not in METHODS:
            raise UserError(f"odometry.method: unknown method {settings.method!r} (known: {', '.join(METHODS)})")
        if reader.options.poses:
            raise ValueError("OdometryReader wraps a reader opened with ReaderOptions(poses=False)")
        if settings.method == "kiss-icp":
            import_kiss_icp()  # a missing package fails here, before any frame is read
        self.reader = reader
        self.settings = settings
        self.trajectory: list[tuple[int, float, np.ndarray]] = []
        self.odometry: KissIcpOdometry | DepthIcpOdometry | None = None  # the last pass's
        self._anchor: np.ndarray | None = None
        self._anchored_on_recording = False
        self._up_axis: str | None = None

    def __getattr__(self, name: str) -> Any:  # the wrapped reader's attributes, for what is not overridden
        if name == "reader":  # not set yet (a failed __init__): never recurse
            raise AttributeError(name)
        return getattr(self.reader, name)

    def __len__(self) -> int:
        return len(self.reader)

    @property
    def pose_source(self) -> str:
        return f"estimated by {self.settings.method} from the depth"

    @property
    def anchor(self) -> np.ndarray:
        """The first frame's camera-to-world: its recorded pose where usable, else the identity."""
        if self._anchor is None:
            reader = self.reader
            recorded = reader._recorded_pose_or_none(reader.entries[0]) if reader.entries else None
            self._anchored_on_recording = recorded is not None
            self._anchor = np.eye(4) if recorded is None else np.array(recorded, np.float64)
        return self._anchor

    @property
    def anchored_on_recording(self) -> bool:
        """Whether the trajectory starts at the recording's own first pose (the map in its world)."""
        _ = self.anchor  # computed once, with where it came from
        return self._anchored_on_recording

    def first_valid_pose(self) -> np.ndarray:
        return self.anchor.copy()

    @property
    def up_axis(self) -> str:
        if self._up_axis is None:
            if self.anchored_on_recording:
                self._up_axis = self.reader.up_axis
            else:
                choice = self.reader.options.up or "auto"
                self._up_axis = auto_up_axis(self.anchor) if choice == "auto" else choice
        return self._up_axis

    @property
    def world_to_map(self) -> np.ndarray:
        return world_to_map_for_up(self.up_axis)

    @property
    def floor_height(self) -> float | None:
        return self.reader.floor_height if self.anchored_on_recording else None

    def __iter__(self) -> Iterator[Frame]:
        """The wrapped reader's frames, each with its estimated camera-to-world pose; a fresh
        odometry on each pass."""
        odometry = self.odometry = make_odometry(self.settings)
        self.trajectory = []
        anchor = self.anchor
        for frame in self.reader:
            pose = compose(anchor, odometry.register(frame.depth, frame.intrinsics))  # no BLAS per frame (geometry)
            self.trajectory.append((frame.index, frame.timestamp, pose))
            yield replace(frame, pose=pose)
        if odometry.coasted:
            kept = "the constant-velocity guess" if self.settings.method == "depth-icp" else "the previous pose"
            log.warning("odometry: %d of %d frames had fewer than %d valid depth pixels (or unusable intrinsics) "
                        "and kept %s", odometry.coasted, odometry.coasted + odometry.registered, MIN_POINTS, kept)

    def describe(self) -> str:
        """One line for the run's report: the method and where its world is."""
        world = ("starting at the recording's first pose" if self.anchored_on_recording
                 else f"in the first camera's frame, up {self.up_axis}")
        settings = self.settings
        if settings.method == "depth-icp":
            return (f"poses estimated by depth-icp (projective point-to-plane ICP against keyframes, depth "
                    f"{settings.min_depth:g}-{settings.max_depth:g} m), {world}")
        return (f"poses estimated by {settings.method} (voxel {settings.voxel_size:g} m, pixel stride "
                f"{settings.pixel_stride}, depth {settings.min_depth:g}-{settings.max_depth:g} m), {world}")


def odometry_stage(reader: SequenceReader, settings: OdometryConfig) -> SequenceReader | OdometryReader:
    """`reader` itself with odometry off (settings.method none), else an OdometryReader around it
    (open `reader` with ReaderOptions(poses=False) then)."""
    if settings.method == "none":
        return reader
    return OdometryReader(reader, settings)
