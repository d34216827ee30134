"""What every recorded-sequence reader provides; formats subclass `SequenceReader`.

A reader lists candidate frames cheaply (`_list_entries`), and loads and checks each one
only when iterated, so `--every K` and `--frames N` touch only the frames asked for.
A bad frame is skipped with one warning line naming its file, and counted by reason.
"""

from __future__ import annotations

import abc
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Iterator

import cv2
import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import UP_CHOICES, auto_up_axis, pose_problem, world_to_map_for_up
from scfusion_ti.sensor.frame import Frame

log = logging.getLogger("scfusion")


@dataclass(frozen=True)
class ReaderOptions:
    up: str | None = None  # None: the format's default
    every: int = 1
    frames: int | None = None  # at most this many frames after `every`
    intrinsics: tuple[float, float, float, float] | None = None  # fx, fy, cx, cy override
    trajectory: Path | None = None  # Redwood: which .log

    def __post_init__(self) -> None:
        if self.up is not None and self.up not in UP_CHOICES:
            raise UserError(f"--up: unknown axis '{self.up}' (expected one of {', '.join(UP_CHOICES)})")
        if self.every < 1:
            raise UserError(f"--every must be at least 1 (got {self.every})")
        if self.frames is not None and self.frames < 1:
            raise UserError(f"--frames must be at least 1 (got {self.frames})")


@dataclass
class Entry:
    """One candidate frame: where its depth is, and its pose or why it has none."""

    index: int
    timestamp: float
    depth_path: Path
    pose: np.ndarray | None
    pose_problem: str | None = None  # set when the pose is missing or unusable


@dataclass
class SkipCounter:
    """Frames skipped, by reason (e.g. 'invalid pose', 'corrupt depth')."""

    reasons: Counter = field(default_factory=Counter)

    def add(self, reason: str, path: Path | str, detail: str) -> None:
        self.reasons[reason] += 1
        log.warning("skipping %s: %s", path, detail)

    @property
    def total(self) -> int:
        return sum(self.reasons.values())


class SequenceReader(abc.ABC):
    format_name: ClassVar[str]
    default_up: ClassVar[str]
    floor_at_world_zero: ClassVar[bool] = False  # ScanNet and our simulator put the floor at height 0
    depth_scale: ClassVar[float]  # raw depth units per metre

    def __init__(self, root: Path, options: ReaderOptions = ReaderOptions()) -> None:
        self.root = Path(root)
        self.options = options
        self.skipped = SkipCounter()
        self.intrinsics = self._load_intrinsics()
        self._all_entries = self._list_entries()
        if not self._all_entries:
            raise UserError(f"{self.root}: no depth frames found ({self.format_name} layout)")
        self.entries = self._select(self._all_entries)
        self._up_axis: str | None = None

    # --- what a format provides -------------------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def detect(cls, root: Path) -> bool:
        """Whether this folder has this format's layout."""

    @abc.abstractmethod
    def _load_intrinsics(self) -> np.ndarray:
        """The 3x3 depth intrinsics, or a UserError naming the file."""

    @abc.abstractmethod
    def _list_entries(self) -> list[Entry]:
        """All candidate frames in order, without loading any image."""

    # --- shared behaviour -------------------------------------------------------------------
    def _select(self, entries: list[Entry]) -> list[Entry]:
        chosen = entries[:: self.options.every]
        if self.options.frames is not None:
            chosen = chosen[: self.options.frames]
        return chosen

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def up_axis(self) -> str:
        """The world up axis: the option, else the format's default; `auto` resolved on the first valid pose."""
        if self._up_axis is None:
            choice = self.options.up or self.default_up
            if choice == "auto":
                first = self.first_valid_pose()
                choice = auto_up_axis(first) if first is not None else "y"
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
        for entry in self._all_entries:
            if entry.pose is not None and pose_problem(entry.pose) is None:
                return entry.pose
        return None

    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the first readable depth image."""
        for entry in self.entries:
            depth = self._read_raw_depth(entry.depth_path)
            if isinstance(depth, np.ndarray):
                return int(depth.shape[1]), int(depth.shape[0])
        return None

    def __iter__(self) -> Iterator[Frame]:
        expected_size: tuple[int, int] | None = None
        for entry in self.entries:
            frame = self._load_frame(entry, expected_size)
            if frame is not None:
                expected_size = expected_size or (frame.height, frame.width)
                yield frame

    def _load_frame(self, entry: Entry, expected_size: tuple[int, int] | None) -> Frame | None:
        if entry.pose_problem is not None or entry.pose is None:
            self.skipped.add("invalid pose", entry.depth_path, entry.pose_problem or "no pose")
            return None
        problem = pose_problem(entry.pose)
        if problem is not None:
            self.skipped.add("invalid pose", entry.depth_path, problem)
            return None
        raw = self._read_raw_depth(entry.depth_path)
        if isinstance(raw, str):
            self.skipped.add("unreadable depth", entry.depth_path, raw)
            return None
        if expected_size is not None and raw.shape != expected_size:
            self.skipped.add(
                "wrong depth size",
                entry.depth_path,
                f"depth is {raw.shape[1]}x{raw.shape[0]}, the sequence is {expected_size[1]}x{expected_size[0]}",
            )
            return None
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        return Frame(
            index=entry.index,
            timestamp=entry.timestamp,
            depth=depth,
            intrinsics=self.intrinsics,
            pose=np.asarray(entry.pose, dtype=np.float64),
            source=str(entry.depth_path),
        )

    @staticmethod
    def _read_raw_depth(path: Path) -> np.ndarray | str:
        """A single-channel uint16 depth image, or why it cannot be used."""
        if not path.is_file():
            return "file not found"
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.size == 0:
            return "not a readable image (corrupt or truncated)"
        if raw.ndim != 2:
            return f"depth has {raw.shape[2]} channels, expected 1"
        if raw.dtype != np.uint16:
            return f"depth is {raw.dtype}, expected uint16"
        return raw
