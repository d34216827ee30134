"""Microsoft RGB-D 7-Scenes: one sequence folder (`chess/seq-01/`) holds, per frame,
`frame-NNNNNN.depth.png` (uint16 millimetres, 65535 = no depth, read as a hole 0),
`frame-NNNNNN.pose.txt` (a 4x4 camera-to-world matrix as text) and `frame-NNNNNN.color.png`
(never read, even when colour is asked for: the dataset's own notes say its colour and depth
cameras were not calibrated to each other, so no pixel of one is known to match a pixel of the
other; colouring the map with them would smear colours across edges). The folder has no
intrinsics: the dataset's documented depth camera, fx = fy = 585, cx = 320, cy = 240 (640x480),
unless --intrinsics. Up axis `auto` (the world is KinectFusion's,
not gravity aligned by construction). A scene folder (`chess/`, holding several `seq-XX/`) is
refused with a one-line error naming its sequences."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.sensor.base import Entry, ReaderOptions, SequenceReader, matching_files

DEPTH_INTRINSICS = (585.0, 585.0, 320.0, 240.0)  # fx, fy, cx, cy, as the dataset's page documents
NO_DEPTH = 65535  # the dataset's value for a pixel without depth
_DEPTH_NAME = re.compile(r"^frame-(\d+)\.depth\.png$")
_SEQUENCE_NAME = re.compile(r"^seq-\d+$")


def depth_files(folder: Path) -> list[tuple[int, Path]]:
    """(number, path) of the folder's `frame-NNNNNN.depth.png` files, sorted by number."""
    return matching_files(folder, _DEPTH_NAME)


def _has_depth_file(folder: Path) -> bool:
    return bool(depth_files(folder))


def sequence_folders(scene: Path) -> list[Path]:
    """The `seq-XX` folders of a scene folder that hold 7-Scenes depth frames, sorted by name."""
    try:
        children = sorted(scene.iterdir())
    except OSError:
        return []
    return [child for child in children if _SEQUENCE_NAME.match(child.name) and child.is_dir()
            and _has_depth_file(child)]


def _other_format_marker(root: Path) -> bool:
    """Whether the folder has what a ScanNet export, a Redwood folder (depth/) or a TUM folder
    (depth.txt) has: such a folder is never claimed, whatever the detection order."""
    return (root / "depth").is_dir() or (root / "depth.txt").is_file()


class SevenScenesReader(SequenceReader):
    format_name = "7scenes"
    default_up = "auto"
    depth_scale = 1000.0
    pose_source = "frame-<n>.pose.txt"
    colour_registered = False  # frame-NNNNNN.color.png exists but is not registered to the depth
    colour_source = "frame-NNNNNN.color.png"

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        """A sequence folder with `frame-NNNNNN.depth.png` files, or a scene folder of `seq-XX/`
        ones (claimed so that opening it says which sequences to choose from)."""
        if not root.is_dir() or _other_format_marker(root):
            return False
        return _has_depth_file(root) or bool(sequence_folders(root))

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        return (
            intrinsics_matrix(*DEPTH_INTRINSICS),
            "7-Scenes documented depth camera: the folder has no intrinsics; --intrinsics overrides",
        )

    def _list_entries(self) -> list[Entry]:
        if not self.root.is_dir():
            raise UserError(f"{self.root}: folder not found (a 7-Scenes sequence folder, e.g. chess/seq-01)")
        found = depth_files(self.root)
        if not found:
            sequences = sequence_folders(self.root)
            if sequences:
                listed = ", ".join(path.name for path in sequences)
                raise UserError(f"{self.root}: a 7-Scenes scene folder holding {listed}: "
                                f"pass one sequence folder, e.g. {sequences[0]}")
            return []
        names = {path.name for path in self.root.iterdir()}  # one listing, not a stat per frame
        entries = []
        for number, depth_path in found:
            digits = _DEPTH_NAME.match(depth_path.name).group(1)  # type: ignore[union-attr]  # depth_files matched it
            pose_name = f"frame-{digits}.pose.txt"
            has_pose = pose_name in names
            entries.append(
                Entry(
                    index=number,
                    timestamp=number / self.nominal_rate_hz,
                    depth_path=depth_path,
                    pose_path=self.root / pose_name if has_pose else None,
                    missing_pose=None if has_pose else f"no pose file {pose_name}",
                )
            )
        return entries

    def _read_raw_depth(self, entry: Entry) -> np.ndarray:
        raw = super()._read_raw_depth(entry)
        raw[raw == NO_DEPTH] = 0  # the base class divides by the scale: 65535 would be 65.5 m
        return raw
