"""TUM RGB-D (DESIGN.md section 7): `depth.txt` lists "timestamp file", depth PNG / 5000 = metres,
`groundtruth.txt` holds "t tx ty tz qx qy qz qw" camera-to-world, matched to depth by timestamp.
The folder has no intrinsics: they come from the sequence name (freiburg1/2/3) or --intrinsics.

Colour, read only when asked for: `rgb.txt` lists "timestamp file" as depth.txt does; each depth
image takes the nearest colour image within 20 ms, as it takes its pose. TUM's depth images are
registered to the colour camera (the published intrinsics are the colour camera's), so the colour
camera is the depth camera: same intrinsics, identity transform."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.sensor.base import ODOMETRY_HINT, Entry, ReaderOptions, SequenceReader
from scfusion_ti.sensor.colour import ColourProblem

log = logging.getLogger("scfusion")

# TUM's own associate.py matches within 20 ms; its depth and pose streams run at 30 and 100 Hz.
MAX_TIME_DIFFERENCE_S = 0.02
RGB_LIST = "rgb.txt"

# fx, fy, cx, cy of the TUM benchmark's three cameras.
FREIBURG_INTRINSICS = {
    "1": (517.3, 516.5, 318.6, 255.3),
    "2": (520.9, 521.0, 325.1, 249.7),
    "3": (535.4, 539.2, 320.1, 247.6),
}
_SEQUENCE_CAMERA = re.compile(r"(?:freiburg|fr)([123])", re.IGNORECASE)


@dataclass(frozen=True)
class TimedPose:
    timestamp: float
    pose: np.ndarray | None
    problem: str | None  # why the line's values are not a pose
    line: int


@dataclass
class TumEntry(Entry):
    """A TUM depth frame, with why it has no colour image (none within 20 ms), if so."""

    missing_colour: str | None = None


@dataclass(frozen=True)
class TimedFile:
    timestamp: float
    path: Path


def pose_from_tum(values: list[float]) -> np.ndarray:
    """4x4 camera-to-world from "tx ty tz qx qy qz qw" (a garbage quaternion gives a non-rigid matrix)."""
    tx, ty, tz, qx, qy, qz, qw = values
    norm = float(np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw))
    if abs(norm - 1.0) < 1e-2:  # printed to 4 decimals: renormalise, but do not hide a wrong one
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ]
    pose[:3, 3] = (tx, ty, tz)
    return pose


def tum_values(pose: np.ndarray) -> list[float]:
    """"tx ty tz qx qy qz qw" of a rigid 4x4 camera-to-world (the inverse of pose_from_tum; qw >= 0)."""
    rotation = np.asarray(pose, np.float64)[:3, :3]
    trace = float(np.trace(rotation))
    # Shepperd's method: divide by the largest of the four squared components, never by a small one.
    squares = [1 + trace, 1 + 2 * rotation[0, 0] - trace, 1 + 2 * rotation[1, 1] - trace, 1 + 2 * rotation[2, 2] - trace]
    largest = int(np.argmax(squares))
    root = 2.0 * np.sqrt(max(squares[largest], 1e-12))
    r = rotation
    if largest == 0:
        q = [(r[2, 1] - r[1, 2]) / root, (r[0, 2] - r[2, 0]) / root, (r[1, 0] - r[0, 1]) / root, root / 4]
    elif largest == 1:
        q = [root / 4, (r[0, 1] + r[1, 0]) / root, (r[0, 2] + r[2, 0]) / root, (r[2, 1] - r[1, 2]) / root]
    elif largest == 2:
        q = [(r[0, 1] + r[1, 0]) / root, root / 4, (r[1, 2] + r[2, 1]) / root, (r[0, 2] - r[2, 0]) / root]
    else:
        q = [(r[0, 2] + r[2, 0]) / root, (r[1, 2] + r[2, 1]) / root, root / 4, (r[1, 0] - r[0, 1]) / root]
    quaternion = np.array(q) / np.linalg.norm(q)
    if quaternion[3] < 0:
        quaternion = -quaternion
    return [float(value) for value in (*np.asarray(pose, np.float64)[:3, 3], *quaternion)]


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line number, fields) of the lines that are neither blank nor comments."""
    lines = path.read_text(errors="replace").splitlines()
    return [(n, line.split()) for n, line in enumerate(lines, 1) if line.strip() and not line.startswith("#")]


def _floats(fields: list[str]) -> list[float] | None:
    try:
        return [float(field) for field in fields]
    except ValueError:
        return None


def _timestamp(text: str) -> float | None:
    """A finite time in seconds, or None."""
    try:
        value = float(text)
    except ValueError:
        return None
    return value if np.isfinite(value) else None


def read_groundtruth(path: Path) -> list[TimedPose]:
    """The poses of groundtruth.txt sorted by time; a line whose values do not parse keeps its problem."""
    poses = []
    for number, fields in _data_lines(path):
        timestamp = _timestamp(fields[0])
        if timestamp is None:  # NaN would also break the sorted search for every other frame
            log.warning("ignoring %s line %d: no timestamp", path, number)
            continue
        values = _floats(fields[1:])
        if len(fields) != 8:
            problem = f"unreadable pose: expected 7 values after the timestamp, found {len(fields) - 1}"
            poses.append(TimedPose(timestamp, None, problem, number))
        elif values is None:
            poses.append(TimedPose(timestamp, None, "unreadable pose: a value is not a number", number))
        else:
            poses.append(TimedPose(timestamp, pose_from_tum(values), None, number))
    return sorted(poses, key=lambda timed: timed.timestamp)


def read_file_list(path: Path, root: Path) -> list[TimedFile]:
    """The "timestamp file" lines of a TUM list (rgb.txt), sorted by time; lines that are not are ignored
    with a warning. Paths are relative to `root`."""
    files = []
    for number, fields in _data_lines(path):
        timestamp = _timestamp(fields[0])
        if timestamp is None or len(fields) < 2:
            log.warning("ignoring %s line %d: expected 'timestamp file'", path, number)
            continue
        files.append(TimedFile(timestamp, root / fields[1]))
    return sorted(files, key=lambda timed: timed.timestamp)


def nearest(times: np.ndarray, timestamp: float) -> int:
    """Index of the value in sorted `times` nearest to `timestamp`."""
    right = int(np.searchsorted(times, timestamp))
    candidates = [i for i in (right - 1, right) if 0 <= i < len(times)]
    return min(candidates, key=lambda i: abs(times[i] - timestamp))


def nearest_within(times: np.ndarray, timestamp: float, what: str) -> tuple[int, str | None]:
    """(index of the value in sorted, non-empty `times` nearest to `timestamp`, None), or (that index,
    why it is too far) when it is more than MAX_TIME_DIFFERENCE_S away (as TUM's associate.py)."""
    index = nearest(times, timestamp)
    gap = abs(float(times[index]) - timestamp)
    if gap > MAX_TIME_DIFFERENCE_S:
        limit_ms, gap_ms = MAX_TIME_DIFFERENCE_S * 1000, gap * 1000
        return index, f"no {what} within {limit_ms:.0f} ms (the nearest is {gap_ms:.0f} ms away)"
    return index, None


class TumReader(SequenceReader):
    format_name = "tum"
    default_up = "auto"
    depth_scale = 5000.0
    colour_registered = True
    colour_source = f"{RGB_LIST}, nearest within {MAX_TIME_DIFFERENCE_S * 1000:.0f} ms"
    _rgb_list_problem: str | None = None  # why rgb.txt could not be read

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        return (root / "depth.txt").is_file()

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        match = _SEQUENCE_CAMERA.search(self.root.resolve().name)
        if match is None:
            raise UserError(
                f"{self.root}: TUM intrinsics unknown (the folder name says no freiburg1/2/3): "
                "pass --intrinsics fx,fy,cx,cy"
            )
        camera = match.group(1)
        return intrinsics_matrix(*FREIBURG_INTRINSICS[camera]), f"TUM freiburg{camera} (from the folder name)"

    def _list_entries(self) -> list[Entry]:
        groundtruth = self.root / "groundtruth.txt"
        if not groundtruth.is_file() and self.options.poses:
            raise UserError(f"{groundtruth}: not found (TUM poses come from groundtruth.txt); {ODOMETRY_HINT}")
        self.pose_source = groundtruth
        poses = read_groundtruth(groundtruth) if groundtruth.is_file() else []
        times = np.array([timed.timestamp for timed in poses], dtype=np.float64)
        colours = self._colour_files()
        colour_times = np.array([timed.timestamp for timed in colours], dtype=np.float64)
        entries: list[Entry] = []
        for number, fields in _data_lines(self.root / "depth.txt"):
            timestamp = _timestamp(fields[0])
            if timestamp is None or len(fields) < 2:
                log.warning("ignoring %s line %d: expected 'timestamp file'", self.root / "depth.txt", number)
                continue
            entry = TumEntry(index=len(entries), timestamp=timestamp, depth_path=self.root / fields[1])
            self._associate(entry, poses, times)
            self._associate_colour(entry, colours, colour_times)
            entries.append(entry)
        return entries

    @staticmethod
    def _associate(entry: Entry, poses: list[TimedPose], times: np.ndarray) -> None:
        if len(poses) == 0:
            entry.missing_pose = "groundtruth.txt has no poses"
            return
        index, too_far = nearest_within(times, entry.timestamp, "pose")
        if too_far is not None:
            entry.missing_pose = too_far
            return
        match = poses[index]
        entry.pose, entry.bad_pose = match.pose, match.problem
        entry.pose_origin = f"groundtruth.txt line {match.line}"

    # --- colour -------------------------------------------------------------------------------
    def _colour_files(self) -> list[TimedFile]:
        """rgb.txt's images, or none if there is no readable rgb.txt (said once, if colour is asked for)."""
        path = self.root / RGB_LIST
        if not path.is_file():
            return []
        try:
            return read_file_list(path, self.root)
        except OSError as error:
            self._rgb_list_problem = f"cannot be read ({error.strerror or error})"
            return []

    def colour_unavailable(self) -> ColourProblem | None:
        path = self.root / RGB_LIST
        if self._rgb_list_problem is not None:
            return ColourProblem(path, self._rgb_list_problem)
        if not path.is_file():
            return ColourProblem(path, "not found (TUM lists its colour images there)")
        return None

    @staticmethod
    def _associate_colour(entry: TumEntry, colours: list[TimedFile], times: np.ndarray) -> None:
        if not colours:
            entry.missing_colour = f"{RGB_LIST} lists no colour images"
            return
        index, too_far = nearest_within(times, entry.timestamp, "colour image")
        if too_far is not None:
            entry.missing_colour = too_far
            return
        entry.colour_path = colours[index].path

    def _read_rgb(self, entry: Entry) -> np.ndarray:
        if isinstance(entry, TumEntry) and entry.missing_colour is not None:
            raise ColourProblem(entry.depth_path, entry.missing_colour)
        return super()._read_rgb(entry)
