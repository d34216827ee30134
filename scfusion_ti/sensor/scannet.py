"""ScanNet export (DESIGN.md section 7): `depth/<i>.png` uint16 mm, `pose/<i>.txt` camera-to-world,
`intrinsic/intrinsic_depth.txt` 4x4. Names are not zero-padded; the world is z up with the floor at 0.
Our simulator records this layout too.

Colour, read only when asked for: `color/<i>.jpg` (or `.png`) per depth frame, taken with the camera
of `intrinsic/intrinsic_color.txt` (4x4 or 3x3) placed by `intrinsic/extrinsic_color.txt` and
`extrinsic_depth.txt` (identity where absent): depth_to_colour = inv(extrinsic_color) @ extrinsic_depth.
Without intrinsic_color.txt the colour images are taken as the depth camera's only if they are the
depth images' size (as our simulator writes them); otherwise the recording is read without colour."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_problem
from scfusion_ti.sensor.base import (
    ODOMETRY_HINT,
    Entry,
    ReaderOptions,
    SequenceReader,
    matching_files,
    numbered_files,
)
from scfusion_ti.sensor.colour import ColourProblem, depth_to_colour_transform

INTRINSICS_FILE = Path("intrinsic") / "intrinsic_depth.txt"
COLOUR_INTRINSICS_FILE = Path("intrinsic") / "intrinsic_color.txt"
EXTRINSIC_COLOUR_FILE = Path("intrinsic") / "extrinsic_color.txt"
EXTRINSIC_DEPTH_FILE = Path("intrinsic") / "extrinsic_depth.txt"
COLOUR_FOLDER = "color"
COLOUR_SUFFIXES = (".jpg", ".png")  # the first wins where a frame has both
_COLOUR_NAME = re.compile(r"^(\d+)(\.jpg|\.png)$")


def read_matrix_text(path: Path) -> np.ndarray:
    """The float64 matrix a text file holds, one row per non-blank line; ValueError or OSError if
    it does not parse (rows of different lengths included)."""
    rows = [line.split() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return np.array([[float(value) for value in row] for row in rows], dtype=np.float64)


def colour_files(folder: Path) -> dict[int, Path]:
    """The colour image of each frame number in `folder` (`<i>.jpg`, else `<i>.png`), from one listing."""
    found: dict[int, Path] = {}
    rank = {suffix: position for position, suffix in enumerate(COLOUR_SUFFIXES)}
    for number, path in matching_files(folder, _COLOUR_NAME):
        if number not in found or rank[path.suffix] < rank[found[number].suffix]:
            found[number] = path
    return found


class ScanNetReader(SequenceReader):
    format_name = "scannet"
    default_up = "z"
    floor_at_world_zero = True
    depth_scale = 1000.0
    pose_source = "pose/<i>.txt"
    colour_registered = True

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        """depth/ and pose/; or depth/ and intrinsic/intrinsic_depth.txt without poses (a depth-only
        recording, read with --odometry)."""
        return (root / "depth").is_dir() and ((root / "pose").is_dir() or (root / INTRINSICS_FILE).is_file())

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        path = self.root / INTRINSICS_FILE
        if not path.is_file():
            raise UserError(f"{path}: intrinsics file not found (or pass --intrinsics fx,fy,cx,cy)")
        try:
            matrix = read_matrix_text(path)
        except (ValueError, OSError) as error:
            raise UserError(f"{path}: unreadable intrinsics ({str(error).splitlines()[0]})") from None
        if matrix.shape not in ((4, 4), (3, 3)):
            raise UserError(f"{path}: unreadable intrinsics (expected a 4x4 or 3x3 matrix of numbers)")
        problem = intrinsics_problem(matrix[:3, :3])
        if problem is not None:
            raise UserError(f"{path}: unusable intrinsics ({problem})")
        return matrix[:3, :3].copy(), str(INTRINSICS_FILE)

    def _list_entries(self) -> list[Entry]:
        if not (self.root / "pose").is_dir() and self.options.poses:
            raise UserError(f"{self.root}: no poses recorded (no pose/ folder); {ODOMETRY_HINT}")
        pose_files = dict(numbered_files(self.root / "pose", ".txt"))
        colours = colour_files(self.root / COLOUR_FOLDER)
        # A frame without colour is named as the others are, so its warning names the file it lacks.
        suffix = Counter(path.suffix for path in colours.values()).most_common(1)[0][0] if colours else ".jpg"
        self.colour_source = f"{COLOUR_FOLDER}/<i>{suffix}"
        entries = []
        for number, depth_path in numbered_files(self.root / "depth", ".png"):
            pose_path = pose_files.get(number)
            entries.append(
                Entry(
                    index=number,
                    timestamp=number / self.nominal_rate_hz,
                    depth_path=depth_path,
                    pose_path=pose_path,
                    missing_pose=None if pose_path else f"no pose file pose/{number}.txt",
                    colour_path=colours.get(number, self.root / COLOUR_FOLDER / f"{number}{suffix}"),
                )
            )
        return entries

    # --- colour -------------------------------------------------------------------------------
    def colour_unavailable(self) -> ColourProblem | None:
        if not (self.root / COLOUR_FOLDER).is_dir():
            return ColourProblem(self.root / COLOUR_FOLDER, "no colour folder (ScanNet's RGB images are color/<i>.jpg)")
        return self._colour_calibration_problem()

    def _load_colour_calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """(colour intrinsics, depth_to_colour) from the intrinsic/ files, or ColourProblem naming one."""
        intrinsics = self._colour_intrinsics()
        extrinsic_colour = self._extrinsic(EXTRINSIC_COLOUR_FILE)
        extrinsic_depth = self._extrinsic(EXTRINSIC_DEPTH_FILE)
        transform = depth_to_colour_transform(extrinsic_colour, extrinsic_depth, self.root / EXTRINSIC_COLOUR_FILE)
        return intrinsics, transform

    def _colour_intrinsics(self) -> np.ndarray:
        path = self.root / COLOUR_INTRINSICS_FILE
        if not path.is_file():
            return self._depth_sized_colour_intrinsics(path)
        matrix = self._matrix(path, ((4, 4), (3, 3)))[:3, :3]
        problem = intrinsics_problem(matrix)
        if problem is not None:
            raise ColourProblem(path, f"unusable colour intrinsics ({problem})")
        self.colour_camera_source = str(COLOUR_INTRINSICS_FILE)
        return matrix.copy()

    def _depth_sized_colour_intrinsics(self, missing: Path) -> np.ndarray:
        """The depth intrinsics, for colour images of the depth images' size (the simulator writes no
        intrinsic_color.txt); for another size the colour camera is unknown: ColourProblem."""
        colour_size, depth_size = self.colour_image_size(), self.image_size()
        if colour_size is None or colour_size != depth_size:
            shown = f"{colour_size[0]}x{colour_size[1]}" if colour_size else "unreadable"
            expected = f"{depth_size[0]}x{depth_size[1]}" if depth_size else "unknown"
            raise ColourProblem(missing, f"not found, and the colour images ({shown}) are not the size of the "
                                         f"depth images ({expected}): the colour camera is unknown")
        self.colour_camera_source = "the depth camera (no intrinsic_color.txt; colour images are depth-sized)"
        return self.intrinsics.copy()

    def _extrinsic(self, name: Path) -> np.ndarray:
        path = self.root / name
        return self._matrix(path, ((4, 4),)) if path.is_file() else np.eye(4)

    @staticmethod
    def _matrix(path: Path, shapes: tuple[tuple[int, int], ...]) -> np.ndarray:
        try:
            matrix = read_matrix_text(path)
        except (ValueError, OSError) as error:
            raise ColourProblem(path, f"unreadable ({str(error).splitlines()[0]})") from None
        if matrix.shape not in shapes:
            expected = " or ".join(f"{rows}x{columns}" for rows, columns in shapes)
            raise ColourProblem(path, f"unreadable (expected a {expected} matrix of numbers)")
        return matrix
