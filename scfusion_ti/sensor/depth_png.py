"""Reading one 16-bit depth PNG, refusing anything damaged instead of returning part of an image.

The chunk structure and CRCs are checked before decoding: a truncated file then fails here with
a clear reason, rather than depending on what the installed libpng does with a short file (some
versions hand back a partially decoded image) and without libpng printing its own error lines.
So are the header (a 16-bit grey image of a sane size: a 200-byte file claiming 999999 x 1000
RGBA would make OpenCV allocate gigabytes first) and the image data's zlib stream, its length and
its rows' filter bytes, which libpng would otherwise report on stderr itself.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from scfusion_ti.sensor.skips import FrameSkip, SkipReason

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MAX_SIDE = 16384  # pixels; depth cameras give at most a few thousand
GREY, GREY_ALPHA, RGB, PALETTE, RGBA = 0, 4, 2, 3, 6  # PNG colour types
CHANNELS = {GREY: 1, GREY_ALPHA: 2, RGB: 3, PALETTE: 1, RGBA: 4}


def png_problem(data: bytes) -> str | None:
    """Why these bytes are not a complete, undamaged PNG file, or None if they are."""
    if not data.startswith(PNG_SIGNATURE):
        return "not a PNG file"
    offset = len(PNG_SIGNATURE)
    chunks: list[tuple[bytes, bytes]] = []
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset : offset + 8])
        end = offset + 8 + length + 4
        if end > len(data):
            return "truncated PNG (a chunk runs past the end of the file)"
        crc = struct.unpack(">I", data[end - 4 : end])[0]
        if zlib.crc32(data[offset + 4 : end - 4]) != crc:
            return f"corrupt PNG (bad CRC in the {kind.decode('latin-1')!r} chunk)"
        if kind == b"IEND":
            return _content_problem(chunks)
        chunks.append((kind, data[offset + 8 : end - 4]))
        offset = end
    return "truncated PNG (no IEND chunk)"


def _content_problem(chunks: list[tuple[bytes, bytes]]) -> str | None:
    """Why a PNG with sound chunks is not a usable depth image: its header, or its image data."""
    if not chunks or chunks[0][0] != b"IHDR" or len(chunks[0][1]) != 13:
        return "corrupt PNG (no image header first)"
    width, height, bit_depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        return f"PNG of {width} x {height} pixels (depth images are at most {MAX_SIDE} a side)"
    if colour not in CHANNELS or bit_depth not in (1, 2, 4, 8, 16) or interlace > 1:
        return f"corrupt PNG (colour type {colour}, bit depth {bit_depth}, interlace {interlace})"
    if interlace == 1:
        return None  # Adam7: libpng checks the passes itself (depth cameras write no interlaced PNGs)
    try:
        # At most the expected size plus one byte, so a zlib bomb costs nothing.
        rows = zlib.decompressobj().decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"),
                                               _filtered_size(width, height, bit_depth, colour) + 1)
    except zlib.error as error:
        return f"corrupt PNG image data ({error})"
    stride = _filtered_size(width, 1, bit_depth, colour)
    if len(rows) != stride * height:
        return f"corrupt PNG image data ({len(rows)} bytes for {height} rows of {stride})"
    if max(rows[::stride]) > 4:
        return "corrupt PNG image data (an unknown row filter)"
    return None


def _filtered_size(width: int, height: int, bit_depth: int, colour: int) -> int:
    """Bytes of a non-interlaced image's decompressed data: each row a filter byte and its pixels."""
    return height * (1 + (width * CHANNELS[colour] * bit_depth + 7) // 8)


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
    try:
        raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as error:  # e.g. out of memory for a large image
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, path, f"the PNG does not decode ({str(error).strip()[:80]})") from None
    if raw is None or raw.size == 0:
        raise FrameSkip(SkipReason.UNREADABLE_DEPTH, path, "the PNG does not decode")
    if raw.ndim != 2:
        raise FrameSkip(SkipReason.BAD_DEPTH_FORMAT, path, f"depth has {raw.shape[2]} channels, expected 1")
    if raw.dtype != np.uint16:
        raise FrameSkip(SkipReason.BAD_DEPTH_FORMAT, path, f"depth is {raw.dtype}, expected uint16")
    return raw
