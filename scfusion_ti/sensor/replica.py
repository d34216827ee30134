"""Replica as distributed with NICE-SLAM: a scene folder (`Replica/room0/`) holds
`results/depthNNNNNN.png` (uint16, raw / 6553.5 = metres, 0 = no depth), `results/frameNNNNNN.jpg`
(colour, rendered with the depth camera, so registered to it: read, when asked for, as the frame of
the same number) and `traj.txt`, line i the camera-to-world pose of frame i as 16 numbers, a
row-major 4x4 in OpenCV camera axes (NICE-SLAM flips its y and z columns for its OpenGL renderer;
we use them as they are). The folder has no intrinsics: the default is NICE-SLAM's Replica config,
1200x680 with fx = fy = 600.0, cx = 599.5, cy = 339.5; --intrinsics overrides. Up axis `auto`.

Depth image NNNNNN takes traj.txt line NNNNNN + 1 (by number, so a missing image does not shift
the poses of the ones after it); a line that does not parse skips its frame, as does a depth image
beyond the trajectory's last line; trajectory lines beyond the last image are ignored."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.sensor.base import Entry, ReaderOptions, SequenceReader, matching_files
from scfusion_ti.sensor.colour import ColourProblem

log = logging.getLogger("scfusion")

NICE_SLAM_INTRINSICS = (600.0, 600.0, 599.5, 339.5)  # fx, fy, cx, cy for 1200x680 images
TRAJECTORY = "traj.txt"
RESULTS = "results"
_DEPTH_NAME = re.compile(r"^depth(\d+)\.png$")
_COLOUR_NAME = re.compile(r"^frame(\d+)\.jpg$")


@dataclass(frozen=True)
class TrajLine:
    pose: np.ndarray | None
    problem: str | None  # why the line is not 16 numbers


def read_traj(path: Path) -> list[TrajLine]:
    """One TrajLine per line of traj.txt, in order (trailing blank lines dropped; a blank line
    inside the file is a frame without a readable pose, so later lines keep their frame)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as error:
        raise UserError(f"{path}: {error.strerror or 'cannot be read'}") from None
    while lines and not lines[-1].strip():
        lines.pop()
    poses = []
    for line in lines:
        fields = line.split()
        if len(fields) != 16:
            poses.append(TrajLine(None, f"unreadable pose: expected 16 numbers, found {len(fields)} values"))
            continue
        try:
            values = [float(field) for field in fields]
        except ValueError:
            poses.append(TrajLine(None, "unreadable pose: a value is not a number"))
            continue
        poses.append(TrajLine(np.array(values, dtype=np.float64).reshape(4, 4), None))
    return poses


def depth_files(folder: Path) -> list[tuple[int, Path]]:
    """(number, path) of the folder's `depthNNNNNN.png` files, sorted by number."""
    return matching_files(folder, _DEPTH_NAME)


def _has_depth_file(folder: Path) -> bool:
    return bool(depth_files(folder))


class ReplicaReader(SequenceReader):
    format_name = "replica"
    default_up = "auto"
    depth_scale = 6553.5
    colour_registered = True  # rendered from the same virtual camera as the depth
    colour_source = f"{RESULTS}/frameNNNNNN.jpg"
    _colour_count = 0  # colour images listed

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        """traj.txt and results/depthNNNNNN.png; never a folder with what a ScanNet export, a
        Redwood folder (depth/) or a TUM folder (depth.txt) has, whatever the detection order."""
        if (root / "depth").is_dir() or (root / "depth.txt").is_file():
            return False
        return (root / TRAJECTORY).is_file() and _has_depth_file(root / RESULTS)

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        return (
            intrinsics_matrix(*NICE_SLAM_INTRINSICS),
            "NICE-SLAM Replica config (1200x680): the folder has no intrinsics; --intrinsics overrides",
        )

    def _list_entries(self) -> list[Entry]:
        trajectory = self.root / TRAJECTORY
        if not trajectory.is_file():
            raise UserError(f"{trajectory}: not found (Replica poses come from traj.txt)")
        self.pose_source = trajectory
        poses = read_traj(trajectory)
        found = depth_files(self.root / RESULTS)
        colours = dict(matching_files(self.root / RESULTS, _COLOUR_NAME))
        self._colour_count = len(colours)
        if found and len(poses) > found[-1][0] + 1:
            log.info("%s: %d lines for depth images up to %d; the extra lines are ignored",
                     trajectory, len(poses), found[-1][0])
        entries = []
        for number, depth_path in found:
            digits = _DEPTH_NAME.match(depth_path.name).group(1)  # type: ignore[union-attr]  # frameNNNNNN has the depth image's digits
            entry = Entry(index=number, timestamp=number / self.nominal_rate_hz, depth_path=depth_path,
                          colour_path=colours.get(number, depth_path.with_name(f"frame{digits}.jpg")))
            if number < len(poses):
                line = poses[number]
                entry.pose, entry.bad_pose = line.pose, line.problem
                entry.pose_origin = f"{TRAJECTORY} line {number + 1}"
            else:
                entry.missing_pose = f"{TRAJECTORY} has only {len(poses)} lines"
            entries.append(entry)
        return entries

    def colour_unavailable(self) -> ColourProblem | None:
        if self._colour_count == 0:
            return ColourProblem(self.root / RESULTS, "no colour images (Replica's are results/frameNNNNNN.jpg)")
        return None
