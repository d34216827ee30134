"""Parsing 4x4 pose matrices written as text (ScanNet pose files, Redwood .log records)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scfusion_ti.sensor.skips import FrameSkip, SkipReason


def parse_matrix_rows(rows: list[str]) -> np.ndarray:
    """A 4x4 float64 matrix from four lines of four numbers (`-inf` and `nan` parse; a word does not).

    Raises ValueError saying what is wrong. Whether the matrix is a usable pose is checked elsewhere.
    """
    if len(rows) != 4:
        raise ValueError(f"expected 4 rows of 4 numbers, found {len(rows)} rows")
    values = []
    for row in rows:
        fields = row.split()
        if len(fields) != 4:
            raise ValueError(f"expected 4 numbers in the row '{row.strip()}'")
        try:
            values.append([float(field) for field in fields])
        except ValueError:
            raise ValueError(f"not a number in the row '{row.strip()}'") from None
    return np.array(values, dtype=np.float64)


def read_pose_file(path: Path) -> np.ndarray:
    """The 4x4 matrix of a pose text file, or FrameSkip naming the file."""
    try:
        text = Path(path).read_text(errors="replace")
    except OSError as error:
        raise FrameSkip(SkipReason.BAD_POSE, path, f"pose file {error.strerror or 'cannot be read'}") from None
    rows = [line for line in text.splitlines() if line.strip()]
    try:
        return parse_matrix_rows(rows)
    except ValueError as error:
        raise FrameSkip(SkipReason.BAD_POSE, path, f"not a 4x4 pose matrix: {error}") from None
