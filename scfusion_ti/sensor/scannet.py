"""ScanNet export (DESIGN.md section 7): `depth/<i>.png` uint16 mm, `pose/<i>.txt` camera-to-world,
`intrinsic/intrinsic_depth.txt` 4x4. Names are not zero-padded; the world is z up with the floor at 0.
Our simulator records this layout too."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_problem
from scfusion_ti.sensor.base import Entry, ReaderOptions, SequenceReader, numbered_files

INTRINSICS_FILE = Path("intrinsic") / "intrinsic_depth.txt"


class ScanNetReader(SequenceReader):
    format_name = "scannet"
    default_up = "z"
    floor_at_world_zero = True
    depth_scale = 1000.0
    pose_source = "pose/<i>.txt"

    @classmethod
    def detect(cls, root: Path, options: ReaderOptions) -> bool:
        return (root / "depth").is_dir() and (root / "pose").is_dir()

    def _load_intrinsics(self) -> tuple[np.ndarray, str]:
        path = self.root / INTRINSICS_FILE
        if not path.is_file():
            raise UserError(f"{path}: intrinsics file not found (or pass --intrinsics fx,fy,cx,cy)")
        try:
            rows = [line.split() for line in path.read_text(errors="replace").splitlines() if line.strip()]
            matrix = np.array([[float(value) for value in row] for row in rows], dtype=np.float64)
        except (ValueError, OSError) as error:
            raise UserError(f"{path}: unreadable intrinsics ({str(error).splitlines()[0]})") from None
        if matrix.shape not in ((4, 4), (3, 3)):
            raise UserError(f"{path}: unreadable intrinsics (expected a 4x4 or 3x3 matrix of numbers)")
        problem = intrinsics_problem(matrix[:3, :3])
        if problem is not None:
            raise UserError(f"{path}: unusable intrinsics ({problem})")
        return matrix[:3, :3].copy(), str(INTRINSICS_FILE)

    def _list_entries(self) -> list[Entry]:
        pose_files = dict(numbered_files(self.root / "pose", ".txt"))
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
                )
            )
        return entries
