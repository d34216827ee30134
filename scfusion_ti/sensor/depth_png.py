"""Reading one 16-bit depth PNG, refusing anything damaged instead of returning part of an image.

The chunk structure and CRCs are checked before decoding: a truncated file then fails here with
a clear reason, rather than depending on what the installed libpng does with a short file (some
versions hand back a partially decoded image) and without libpng printing its own error lines.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from scfusion_ti.sensor.skips import FrameSkip, SkipReason

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_problem(data: bytes) -> str | None:
    """Why these bytes are not a complete, undamaged PNG file, or None if they are."""
    if not data.startswith(PNG_SIGNATURE):
        return "not a PNG file"
    offset = len(PNG_SIGNATURE)
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset : offset + 8])
        end = offset + 8 + length + 4
        if end > len(data):
            return "truncated PNG (a chunk runs past the end of the file)"
        crc = struct.unpack(">I", data[end - 4 : end])[0]
        if zlib.crc32(data[offset + 4 : end - 4]) != crc:
            return f"corrupt PNG (bad CRC in the {kind.decode('latin-1')!r} chunk)"
        if kind == b"IEND":
            return None
        offset = end
    return "truncated PNG (no IEND chunk)"


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's header (its first 24 bytes), or None if there is none."""
    try:
        with open(path, "rb") as file:
            head = file.read(24)
    except OSError:
        return None
    if len(head) < 24 or not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return int(width), int(height)


def read_depth_png(path: Path) -> np.ndarray:
    """The (H, W) uint16 raw depth of a PNG, or FrameSkip naming the file and the problem."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, path, error.strerror or "cannot be read") from None
    problem = png_problem(data)
    if problem is not None:
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, path, problem)
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, path, "the PNG does not decode")
    if raw.ndim != 2:
        raise FrameSkip(SkipReason.BAD_DEPTH_FORMAT, path, f"depth has {raw.shape[2]} channels, expected 1")
    if raw.dtype != np.uint16:
        raise FrameSkip(SkipReason.BAD_DEPTH_FORMAT, path, f"depth is {raw.dtype}, expected uint16")
    return raw
