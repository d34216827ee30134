"""What every recorded-sequence reader provides; formats subclass `SequenceReader`.

A reader lists candidate frames cheaply (`_list_entries`), and loads and checks each one
only when iterated, so `--every K` and `--frames N` touch only the frames asked for.
A bad frame is skipped with one warning line naming its file, and counted by reason.
What makes the whole run impossible (no folder, no intrinsics, no usable frame) is a UserError.
"""

from __future__ import annotations

import abc
import functools
import logging
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import (
    UP_CHOICES,
    auto_up_axis,
    intrinsics_matrix,
    intrinsics_problem,
    pose_problem,
    world_to_map_for_up,
)
from scfusion_ti.sensor.depth_png import png_size, read_depth_png
from scfusion_ti.sensor.depth_units import DepthUnitsCheck
from scfusion_ti.sensor.colour import ColourProblem, decode_rgb, read_bytes
from scfusion_ti.sensor.frame import NO_POSE, ColourImage, Frame
from scfusion_ti.sensor.pose_text import read_pose_file
from scfusion_ti.sensor.skips import FrameSkip, SkipReason

log = logging.getLogger("scfusion")
# `extra=` of a warning that summary.md reports another way (counted): scfusion_ti/run/input_warnings.py,
# which puts every other warning of the input into summary.md, leaves it out.
IN_SUMMARY = {"in_summary": True}

# What a reader that needs poses says of a recording that has none.
ODOMETRY_HINT = "pass --odometry depth-icp to estimate the poses from the depth"

SIZE_VOTES = 5  # depth images whose size decides the sequence's image size
# A principal point more than this share of the image from its centre: intrinsics for another size.
PRINCIPAL_POINT_SLACK = 0.2


@dataclass(frozen=True)
class ReaderOptions:
    up: str | None = None  # None: the format's default
    every: int = 1
    frames: int | None = None  # at most this many frames after `every`
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy override
    trajectory: Path | None = None  # Redwood: which .log
    depth_scale: float | None = None  # raw depth units per metre, overriding the format's
    start_after: int | None = None  # only frames whose index is above this (resuming a run), before --frames
    format: str | None = None  # a registry name (sensor/registry.py): use that reader, do not detect
    colour: bool = False  # also read each frame's RGB image, where the format has registered colour
    # False: read the frames without their poses (frame.NO_POSE; none is skipped for its pose), and a
    # recording without any: for the odometry stage (sensor/odometry.py), which gives them poses.
    poses: bool = True
    # rosbag recordings (sensor/rosbag.py): the topics to read; None: detected from the bag.
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    pose_topic: str | None = None  # a PoseStamped or Odometry topic, or "tf" for /tf and /tf_static

    def __post_init__(self) -> None:
        if self.up is not None and self.up not in UP_CHOICES:
            raise UserError(f"--up: unknown axis '{self.up}' (expected one of {', '.join(UP_CHOICES)})")
        if self.every < 1:
            raise UserError(f"--every must be at least 1 (got {self.every})")
        if self.frames is not None and self.frames < 1:
            raise UserError(f"--frames must be at least 1 (got {self.frames})")
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4:
                raise UserError(f"--intrinsics: expected fx,fy,cx,cy (got {self.intrinsics})")
            problem = intrinsics_problem(intrinsics_matrix(*self.intrinsics))
            if problem is not None:
                raise UserError(f"--intrinsics: {problem} (got {self.intrinsics})")
        if self.depth_scale is not None and not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise UserError(f"--depth-scale must be a finite number of raw units per metre above 0 "
                            f"(got {self.depth_scale:g})")


@dataclass
class Entry:
    """One candidate frame: where its depth is, and its pose (or where to read it, or why it has none).

    Formats with one trajectory file (TUM, Redwood) know `pose` when listing; ScanNet keeps one
    file per pose, read only when the frame is loaded (`pose_path`).
    """

    index: int
    timestamp: float
    depth_path: Path
    pose: np.ndarray | None = None
    pose_path: Path | None = None
    pose_origin: str = ""  # where the pose came from, for warnings, e.g. "trajectory.log record 3"
    missing_pose: str | None = None  # why no pose was found for this depth image
    bad_pose: str | None = None  # why the pose found for it could not be parsed
    colour_path: Path | None = None  # its RGB image, where the format has one


@dataclass
class SkipCounter:
    """Frames skipped, by reason (the `SkipReason` values)."""

    reasons: Counter = field(default_factory=Counter)

    def add(self, skip: FrameSkip) -> None:
        self.reasons[skip.reason] += 1
        log.warning("skipping %s: %s", skip.path, skip.detail, extra=IN_SUMMARY)  # counted by reason

    @property
    def total(self) -> int:
        return sum(self.reasons.values())

    def summary(self) -> str:
        """e.g. '2 lost tracking (-inf pose), 1 unreadable depth'."""
        return ", ".join(f"{count} {reason}" for reason, count in sorted(self.reasons.items()))


class SequenceReader(abc.ABC):
    """A recorded sequence: iterate for `Frame`s (depth in metres, holes 0; 3x3 intrinsics; 4x4
    camera-to-world pose), with `len()`, `.intrinsics`, `.image_size()`, `.up_axis`, `.world_to_map`,
    `.floor_height` and `.skipped` (the last pass's skipped frames, by reason). No Taichi here:
    any thread may read frames."""

    format_name: ClassVar[str]
    default_up: ClassVar[str]
    accepts_file: ClassVar[bool] = False  # whether `root` may be a single file (a ScanNet .sens), not a folder
    floor_at_world_zero: ClassVar[bool] = False  # ScanNet and our simulator put the floor at height 0
    depth_scale: float  # raw depth units per metre: the format's (class attribute), or the instance's --depth-scale
    nominal_rate_hz: ClassVar[float] = 30.0  # gives timestamps to formats that have none
    pose_source: Path | str = ""  # the trajectory file, or the pattern of per-frame pose files
    # Whether the format's RGB images are registered to its depth (a known colour camera and
    # depth-to-colour transform); None: the format has no colour at all.
    colour_registered: ClassVar[bool | None] = None
    colour_source: str = ""  # where the RGB images are, for `scfusion inspect`, e.g. "color/<i>.jpg"
    colour_camera_source: str = "the depth camera (registered)"  # where the colour camera comes from

    def __init__(self, root: Path, options: ReaderOptions = ReaderOptions()) -> None:
        self.root = Path(root)
        self.options = options
        self.skipped = SkipCounter()
        if options.depth_scale is not None:
            self.depth_scale = float(options.depth_scale)  # the instance's scale shadows the format's
            self.depth_scale_source = "--depth-scale"
        else:
            self.depth_scale_source = f"{self.format_name} default"
        self.depth_warning: str | None = None  # the last pass's DepthUnitsCheck warning, if any
        self.colour_problems = 0  # frames of the last pass integrated without their unreadable colour
        self._colour_calibration: tuple[np.ndarray, np.ndarray] | None = None  # colour_camera(), loaded on first use
        if options.intrinsics is not None:
            self.intrinsics = intrinsics_matrix(*options.intrinsics)
            self.intrinsics_source = "--intrinsics"
        else:
            self.intrinsics, self.intrinsics_source = self._load_intrinsics()
        self._all_entries = self._list_entries()
        if not self._all_entries:
            raise UserError(f"{self.root}: no depth frames found ({self.format_name} layout)")
        self.entries = self._select(self._all_entries)
        self._up_axis: str | None = None
        self._image_size: tuple[int, int] | None = None
        self._intrinsics_checked = False  # warned once per reader, not per pass

    # --- what a format provides -------------------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        """Whether this folder has this format's layout."""

    @abc.abstractmethod
    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        """The 3x3 depth intrinsics and where they came from, or a UserError naming the file."""

    @abc.abstractmethod
    def _list_entries(self) -> list[Entry]:
        """All candidate frames in order, without loading any image."""

    # --- shared behaviour -------------------------------------------------------------------
    def _select(self, entries: list[Entry]) -> list[Entry]:
        chosen = entries[:: self.options.every]  # --every keeps its phase when a run is resumed
        if self.options.start_after is not None:
            chosen = [entry for entry in chosen if entry.index > self.options.start_after]
        if self.options.frames is not None:
            chosen = chosen[: self.options.frames]
        return chosen

    def __len__(self) -> int:
        """The number of selected entries (frames that may still be skipped when read)."""
        return len(self.entries)

    @property
    def total_entries(self) -> int:
        """Every depth frame the folder lists, before --every and --frames."""
        return len(self._all_entries)

    @property
    def up_axis(self) -> str:
        """The world up axis: the option, else the format's default; `auto` from the first valid pose."""
        if self._up_axis is None:
            choice = self.options.up or self.default_up
            if choice == "auto":
                first = self.first_valid_pose()
                if first is None:
                    raise UserError(f"{self.root}: no valid pose to choose the up axis from (pass --up)")
                choice = auto_up_axis(first)
            self._up_axis = choice
        return self._up_axis

    @property
    def world_to_map(self) -> np.ndarray:
        return world_to_map_for_up(self.up_axis)

    @property
    def floor_height(self) -> float | None:
        """Map-frame floor height where the format defines one (0 for z-up formats with floor at 0)."""
        return 0.0 if self.floor_at_world_zero and self.up_axis == self.default_up else None

    def first_valid_pose(self) -> np.ndarray | None:
        """The first selected frame's usable pose (reads pose files only, no images)."""
        for entry in self.entries:
            try:
                return self._pose_of(entry)
            except FrameSkip:
                continue
        return None

    def recorded_poses(self) -> dict[int, np.ndarray]:
        """The usable recorded camera-to-world poses of the selected frames, by frame index (pose
        files only, no images): the reference an odometry's trajectory is compared with."""
        poses = {}
        for entry in self.entries:
            pose = self._recorded_pose_or_none(entry)
            if pose is not None:
                poses[entry.index] = pose
        return poses

    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the sequence: the most common size among the first few selected depth
        images (PNG headers only), so one odd image at the start does not condemn all the others."""
        if self._image_size is None:
            sizes = [self._depth_size(entry) for entry in self.entries[:SIZE_VOTES]]
            votes = Counter(size for size in sizes if size is not None)
            self._image_size = votes.most_common(1)[0][0] if votes else None
        return self._image_size

    def __iter__(self) -> Iterator[Frame]:
        """The usable selected frames in order; skips are counted afresh on each pass.

        Raises UserError at the end of a full pass that yielded nothing, naming the reasons. Depth
        implausible for its units (all zero, mostly under 5 cm or over 20 m) is warned of once, from
        the first frames (`depth_warning`).
        """
        self.skipped = SkipCounter()
        self.colour_problems = 0
        self._warn_if_intrinsics_do_not_fit()
        units = DepthUnitsCheck(str(self.root), self.depth_scale, self.depth_scale_source)
        yielded = 0
        for entry in self.entries:
            try:
                frame = self._load_frame(entry)
            except FrameSkip as skip:
                self.skipped.add(skip)
                continue
            yielded += 1
            units.add(frame.depth)
            self.depth_warning = units.warning
            yield frame
        units.finish()
        self.depth_warning = units.warning
        if yielded == 0:
            raise UserError(
                f"{self.root}: no usable frame among {len(self.entries)} selected ({self.skipped.summary()})"
            )

    def intrinsics_problem_for_size(self) -> str | None:
        """Why the intrinsics look made for another image size (the principal point far from the
        centre of the sequence's images: a default for 640x480 on 1200x680 images, say), or None."""
        size = self.image_size()
        if size is None:
            return None
        width, height = size
        cx, cy = float(self.intrinsics[0, 2]), float(self.intrinsics[1, 2])
        if abs(cx / width - 0.5) <= PRINCIPAL_POINT_SLACK and abs(cy / height - 0.5) <= PRINCIPAL_POINT_SLACK:
            return None
        return (f"{self.root}: the principal point ({cx:g}, {cy:g}) of the intrinsics ({self.intrinsics_source}) is far "
                f"from the centre of the {width}x{height} depth images: they look made for another image size; "
                "pass --intrinsics fx,fy,cx,cy")

    def _warn_if_intrinsics_do_not_fit(self) -> None:
        if not self._intrinsics_checked:
            self._intrinsics_checked = True
            problem = self.intrinsics_problem_for_size()
            if problem is not None:
                log.warning("%s", problem)

    # --- how depth is stored: one 16-bit PNG per frame, unless a format says otherwise ------------
    def _depth_size(self, entry: Entry) -> tuple[int, int] | None:
        """(width, height) of the entry's depth image, cheaply (a PNG's header), or None if unknown."""
        return png_size(entry.depth_path)

    def _read_raw_depth(self, entry: Entry) -> np.ndarray:
        """The entry's (H, W) raw depth (uint16, 0 = hole), or FrameSkip naming the file and the problem."""
        return read_depth_png(entry.depth_path)

    def _load_frame(self, entry: Entry) -> Frame:
        pose = self._pose_of(entry) if self.options.poses else NO_POSE  # the odometry stage gives it one
        raw = self._read_raw_depth(entry)
        size = self.image_size()
        if size is not None and (raw.shape[1], raw.shape[0]) != size:
            raise FrameSkip(
                SkipReason.WRONG_DEPTH_SIZE,
                entry.depth_path,
                f"depth is {raw.shape[1]}x{raw.shape[0]}, the sequence is {size[0]}x{size[1]}",
            )
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        return Frame(
            index=entry.index,
            timestamp=entry.timestamp,
            depth=depth,
            intrinsics=self.intrinsics.copy(),
            pose=pose,
            source=str(entry.depth_path),
            colour=self._colour_of(entry) if self.reads_colour else None,
        )

    # --- colour: read only when asked for, never a reason to skip a frame ----------------------
    @property
    def reads_colour(self) -> bool:
        """Whether frames come with their RGB image: asked for, the format's is registered, and this
        recording has colour at all (`colour_unavailable`, checked and warned of once per reader)."""
        return self.options.colour and bool(self.colour_registered) and self._colour_unavailable_once is None

    def why_no_colour(self) -> str | None:
        """Why frames asked for colour come without it, in words; None if they come with it."""
        if self.colour_registered is None:
            return f"the {self.format_name} format has no colour images"
        if not self.colour_registered:
            return f"the {self.format_name} format's colour images are not registered to its depth"
        problem = self._colour_unavailable_once
        return None if problem is None else f"{problem.path}: {problem.detail}"

    def colour_unavailable(self) -> ColourProblem | None:
        """Why no frame of this recording can have colour (no colour images at all, an unknown colour
        camera), or None. One warning for the whole recording, not one per frame; by default None."""
        return None

    @functools.cached_property
    def _colour_unavailable_once(self) -> ColourProblem | None:
        problem = self.colour_unavailable()
        if problem is not None:
            log.warning("%s: %s; frames are read without colour", problem.path, problem.detail, extra=IN_SUMMARY)
        return problem

    def colour_image_size(self) -> tuple[int, int] | None:
        """(width, height) of the first readable colour image among the first few selected frames, or
        None (one image decoded, where the first is readable; whether or not colour was asked for)."""
        for entry in self.entries[:SIZE_VOTES]:
            try:
                rgb = self._read_rgb(entry)
            except ColourProblem:
                continue
            return rgb.shape[1], rgb.shape[0]
        return None

    def colour_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(3x3 colour intrinsics, 4x4 depth-to-colour transform), loaded once
        (`_load_colour_calibration`), or ColourProblem naming the file at fault."""
        if self._colour_calibration is None:
            self._colour_calibration = self._load_colour_calibration()
        return self._colour_calibration

    def _load_colour_calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """What a format reads its colour camera from; by default the depth camera's (registered)."""
        return self.intrinsics, np.eye(4)

    def _colour_calibration_problem(self) -> ColourProblem | None:
        """Why the colour camera cannot be loaded, or None (for `colour_unavailable`)."""
        try:
            self.colour_camera()
        except ColourProblem as problem:
            return problem
        return None

    def _colour_of(self, entry: Entry) -> ColourImage | None:
        """The entry's RGB image, or None with a warning (counted in `colour_problems`): the depth of a
        frame whose colour is missing or damaged is still good, so the frame is kept."""
        try:
            rgb = self._read_rgb(entry)
            intrinsics, depth_to_colour = self.colour_camera()
        except ColourProblem as problem:
            self.colour_problems += 1
            log.warning("%s: %s; frame %d is integrated without colour", problem.path, problem.detail, entry.index,
                        extra=IN_SUMMARY)  # counted in colour_problems
            return None
        return ColourImage(rgb, np.array(intrinsics, np.float64), np.array(depth_to_colour, np.float64))

    def _read_rgb(self, entry: Entry) -> np.ndarray:
        """The entry's (H, W, 3) uint8 RGB image from its `colour_path` (JPEG or PNG), or ColourProblem."""
        if entry.colour_path is None:
            raise ColourProblem(entry.depth_path, "no colour image for this depth image")
        return decode_rgb(entry.colour_path, read_bytes(entry.colour_path))

    def _recorded_pose_or_none(self, entry: Entry) -> np.ndarray | None:
        """The entry's usable recorded pose, or None."""
        try:
            return self._pose_of(entry)
        except FrameSkip:
            return None

    def _pose_of(self, entry: Entry) -> np.ndarray:
        """The entry's camera-to-world pose, or FrameSkip saying why it has no usable one."""
        if entry.missing_pose is not None:
            raise FrameSkip(SkipReason.NO_POSE, entry.depth_path, entry.missing_pose)
        if entry.bad_pose is not None:
            raise FrameSkip(SkipReason.BAD_POSE, entry.depth_path, f"{entry.bad_pose} ({entry.pose_origin})")
        if entry.pose is not None:
            pose = entry.pose
        elif entry.pose_path is not None:
            pose = read_pose_file(entry.pose_path)
        else:
            raise FrameSkip(SkipReason.NO_POSE, entry.depth_path, "no pose")
        problem = pose_problem(pose)
        if problem is None:
            return np.array(pose, dtype=np.float64)
        reason = SkipReason.LOST_TRACKING if np.isinf(pose).any() else SkipReason.BAD_POSE
        if entry.pose_path is not None:
            raise FrameSkip(reason, entry.pose_path, problem)
        raise FrameSkip(reason, entry.depth_path, f"{problem} ({entry.pose_origin})" if entry.pose_origin else problem)


def numbered_files(folder: Path, suffix: str) -> list[tuple[int, Path]]:
    """(number, path) of the files `<number><suffix>` (`12.png`, `00012.png`) in a folder, sorted
    numerically: ScanNet names are not zero-padded, so `10.png` sorts after `2.png`."""
    return matching_files(folder, re.compile(rf"^(\d+){re.escape(suffix)}$"))


def matching_files(folder: Path, pattern: re.Pattern[str]) -> list[tuple[int, Path]]:
    """(number, path) of the files whose name `pattern` matches, its first group the number, sorted
    numerically; none if the folder cannot be listed."""
    try:
        children = list(folder.iterdir())
    except OSError:
        return []
    found = [(int(match.group(1)), path) for path in children if (match := pattern.match(path.name)) is not None]
    return sorted(found)
