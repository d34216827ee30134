"""Write frames as a ScanNet `.sens` file (version 4; the layout is in sensor/sens.py), which
`scfusion run FILE.sens` and ScanNet's own SensReader read.

Depth is stored as zlib-compressed uint16 (metres x depth_shift, rounded as ScanNetWriter rounds its
millimetre PNGs, holes and non-finite values 0), poses as float32 camera-to-world (a -inf pose stays
-inf: ScanNet's lost tracking), timestamps in microseconds. Colour is a grey JPEG of the depth size
per frame, so ScanNet's tools that decode colour still work (`color=False`: no colour bytes).

Converting a recording (any folder open_source reads) into one file:

    from scfusion_ti.sensor.registry import open_source
    from scfusion_ti.sensor.sens_writer import SensWriter

    reader = open_source("scans/scene0000_00")
    with SensWriter("scene0000_00.sens", reader.intrinsics, *reader.image_size(),
                    depth_shift=reader.depth_scale) as writer:  # the recording's raw units, not re-rounded
        for frame in reader:
            writer.write(frame)

Only usable frames are written (skipped ones are left out), and the poses keep the recording's
world: a .sens is read as z up with the floor at 0 (ScanNet's), so a converted TUM or Redwood
recording is run with `--up auto` (or its axis), as the folder would be.

A .sens numbers its frames by their place in the file: frames written with gaps in their indices
(skipped ones) read back as 0, 1, 2, ... The frame count in the header is written when the writer
closes; a writer that never closes leaves a file whose header lists no frames (the reader refuses it).
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path
from typing import BinaryIO, Iterable

import cv2
import numpy as np

from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.sens import DEPTH_ZLIB_USHORT, SENS_VERSION

COLOR_UNKNOWN, COLOR_JPEG = -1, 2
GREY = 128


def depth_to_raw(depth: np.ndarray, depth_shift: float) -> np.ndarray:
    """(H, W) float32 metres to uint16 raw units, exactly as ScanNetWriter makes its PNGs (in float32)."""
    scaled = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * float(depth_shift)
    return np.clip(np.round(scaled), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def _matrix_bytes(matrix: np.ndarray) -> bytes:
    return np.asarray(matrix, dtype="<f4").reshape(4, 4).tobytes(order="C")


def _microseconds(seconds: float) -> int:
    return int(round(seconds * 1e6)) if math.isfinite(seconds) and seconds > 0 else 0


class SensWriter:
    """Writes a .sens file frame by frame; use as a context manager, or call `close()`.

    intrinsics: the 3x3 depth (and colour) intrinsics; width, height: the depth images' size, which
    every frame must have; depth_shift: raw units per metre (ScanNet: 1000)."""

    def __init__(
        self,
        path: Path | str,
        intrinsics: np.ndarray,
        width: int,
        height: int,
        depth_shift: float = 1000.0,
        sensor_name: str = "scfusion-ti",
        color: bool = True,
        jpeg_quality: int = 90,
    ) -> None:
        if not (math.isfinite(depth_shift) and depth_shift > 0):
            raise ValueError(f"depth_shift must be a positive number of raw units per metre (got {depth_shift})")
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.depth_shift = float(depth_shift)
        self.count = 0
        self._color = b""
        if color:
            encoded, data = cv2.imencode(".jpg", np.full((self.height, self.width, 3), GREY, np.uint8),
                                         [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not encoded:
                raise ValueError(f"{self.path}: OpenCV could not encode a {self.width}x{self.height} JPEG")
            self._color = data.tobytes()
        intrinsic = np.eye(4)
        intrinsic[:3, :3] = intrinsics
        name = sensor_name.encode("utf-8")
        header = b"".join([
            struct.pack("<IQ", SENS_VERSION, len(name)), name,
            _matrix_bytes(intrinsic), _matrix_bytes(np.eye(4)),  # colour: the depth camera's
            _matrix_bytes(intrinsic), _matrix_bytes(np.eye(4)),
            struct.pack("<iiIIIIf", COLOR_JPEG if color else COLOR_UNKNOWN, DEPTH_ZLIB_USHORT,
                        self.width, self.height, self.width, self.height, self.depth_shift),
        ])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "wb")
        self._file.write(header)
        self._count_offset = self._file.tell()
        self._file.write(struct.pack("<Q", 0))  # the frame count, written on close

    def write(self, frame: Frame) -> None:
        """Append one frame (its depth must be width x height)."""
        assert self._file is not None, "the writer is closed"
        if (frame.width, frame.height) != (self.width, self.height):
            raise ValueError(f"{self.path}: frame {frame.index} is {frame.width}x{frame.height}, "
                             f"the file's depth is {self.width}x{self.height}")
        raw = depth_to_raw(frame.depth, self.depth_shift)
        depth = zlib.compress(raw.astype("<u2").tobytes(order="C"))
        stamp = _microseconds(frame.timestamp)
        self._file.write(_matrix_bytes(frame.pose))
        self._file.write(struct.pack("<QQQQ", stamp, stamp, len(self._color), len(depth)))
        self._file.write(self._color)
        self._file.write(depth)
        self.count += 1

    def close(self) -> None:
        """Write the frame count and the (empty) IMU section, and close the file."""
        if self._file is None:
            return
        file, self._file = self._file, None
        with file:
            file.write(struct.pack("<Q", 0))  # no IMU frames, as sensorData.h writes after the frames
            file.seek(self._count_offset)
            file.write(struct.pack("<Q", self.count))

    def __enter__(self) -> "SensWriter":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def write_sens(path: Path | str, frames: Iterable[Frame], intrinsics: np.ndarray, **options: object) -> int:
    """Write `frames` (all of one size) to a .sens file; returns how many. options: as SensWriter's."""
    writer: SensWriter | None = None
    try:
        for frame in frames:
            if writer is None:
                writer = SensWriter(path, intrinsics, frame.width, frame.height, **options)
            writer.write(frame)
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise ValueError(f"{path}: no frames to write")
    return writer.count
