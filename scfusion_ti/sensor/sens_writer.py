"""Write frames as a ScanNet `.sens` file (version 4; the layout is in sensor/sens.py), which
`scfusion run FILE.sens` and ScanNet's own SensReader read.

Depth is stored as zlib-compressed uint16 (metres x depth_shift, rounded as ScanNetWriter rounds its
millimetre PNGs, holes and non-finite values 0), poses as float32 camera-to-world (a -inf pose stays
-inf: ScanNet's lost tracking), timestamps in microseconds. A frame's colour (`Frame.colour`, as
readers give it with ReaderOptions(colour=True)) is stored as JPEG (or PNG, or raw RGB: `color_format`);
a frame without colour gets a grey image, so ScanNet's tools that decode colour still work
(`color=False`: no colour bytes at all). The header's colour camera is the writer's `color_intrinsics`,
`color_size` and `depth_to_color` (default: the depth camera's); write_sens takes them from the first
frame's colour when not given.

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
from typing import Any, BinaryIO, Iterable

import cv2
import numpy as np

from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.sens import COLOR_JPEG, COLOR_PNG, COLOR_RAW, DEPTH_ZLIB_USHORT, SENS_VERSION

COLOR_UNKNOWN = -1
COLOR_FORMATS = {"jpeg": COLOR_JPEG, "png": COLOR_PNG, "raw": COLOR_RAW}
GREY = 128


def depth_to_raw(depth: np.ndarray, depth_shift: float) -> np.ndarray:
    """(H, W) float32 metres to uint16 raw units, exactly as ScanNetWriter makes its PNGs (in float32)."""
    scaled = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * float(depth_shift)
    return np.clip(np.round(scaled), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def _matrix_bytes(matrix: np.ndarray) -> bytes:
    return np.asarray(matrix, dtype="<f4").reshape(4, 4).tobytes(order="C")


def _microseconds(seconds: float) -> int:
    return int(round(seconds * 1e6)) if math.isfinite(seconds) and seconds > 0 else 0


def encode_colour(rgb: np.ndarray, color_format: str, jpeg_quality: int) -> bytes:
    """(H, W, 3) uint8 RGB as a .sens stores it: JPEG or PNG bytes, or the raw RGB bytes row by row."""
    if color_format == "raw":
        return np.ascontiguousarray(rgb, np.uint8).tobytes(order="C")
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2BGR)
    if color_format == "jpeg":
        encoded, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        encoded, data = cv2.imencode(".png", bgr)
    if not encoded:
        raise ValueError(f"OpenCV could not encode a {rgb.shape[1]}x{rgb.shape[0]} image as {color_format}")
    return data.tobytes()


class SensWriter:
    """Writes a .sens file frame by frame; use as a context manager, or call `close()`.

    intrinsics: the 3x3 depth intrinsics; width, height: the depth images' size, which every frame
    must have; depth_shift: raw units per metre (ScanNet: 1000). color_format: "jpeg", "png" or "raw";
    color_intrinsics, color_size (width, height: every frame's colour must have it) and
    depth_to_color (4x4) describe the colour camera; by default it is the depth camera."""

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
        color_format: str = "jpeg",
        color_intrinsics: np.ndarray | None = None,
        color_size: tuple[int, int] | None = None,
        depth_to_color: np.ndarray | None = None,
    ) -> None:
        if not (math.isfinite(depth_shift) and depth_shift > 0):
            raise ValueError(f"depth_shift must be a positive number of raw units per metre (got {depth_shift})")
        if color_format not in COLOR_FORMATS:
            raise ValueError(f"color_format must be one of {', '.join(COLOR_FORMATS)} (got {color_format!r})")
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.color_width, self.color_height = (int(side) for side in (color_size or (width, height)))
        self.depth_shift = float(depth_shift)
        self.color, self.color_format, self.jpeg_quality = bool(color), color_format, int(jpeg_quality)
        self.count = 0
        self._grey = b""  # the colour of a frame that has none
        if color:
            grey = np.full((self.color_height, self.color_width, 3), GREY, np.uint8)
            self._grey = encode_colour(grey, color_format, self.jpeg_quality)
        # ScanNet's extrinsics place each camera: depth_to_color = inv(extrinsic_color) @ extrinsic_depth.
        extrinsic_color = np.eye(4) if depth_to_color is None else np.linalg.inv(np.asarray(depth_to_color, np.float64))
        name = sensor_name.encode("utf-8")
        header = b"".join([
            struct.pack("<IQ", SENS_VERSION, len(name)), name,
            _matrix_bytes(_intrinsic_4x4(intrinsics if color_intrinsics is None else color_intrinsics)),
            _matrix_bytes(extrinsic_color),
            _matrix_bytes(_intrinsic_4x4(intrinsics)), _matrix_bytes(np.eye(4)),
            struct.pack("<iiIIIIf", COLOR_FORMATS[color_format] if color else COLOR_UNKNOWN, DEPTH_ZLIB_USHORT,
                        self.color_width, self.color_height, self.width, self.height, self.depth_shift),
        ])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "wb")
        self._file.write(header)
        self._count_offset = self._file.tell()
        self._file.write(struct.pack("<Q", 0))  # the frame count, written on close

    def write(self, frame: Frame) -> None:
        """Append one frame (its depth must be width x height; its colour, if any, color_size)."""
        assert self._file is not None, "the writer is closed"
        if (frame.width, frame.height) != (self.width, self.height):
            raise ValueError(f"{self.path}: frame {frame.index} is {frame.width}x{frame.height}, "
                             f"the file's depth is {self.width}x{self.height}")
        colour = self._colour_bytes(frame)
        raw = depth_to_raw(frame.depth, self.depth_shift)
        depth = zlib.compress(raw.astype("<u2").tobytes(order="C"))
        stamp = _microseconds(frame.timestamp)
        self._file.write(_matrix_bytes(frame.pose))
        self._file.write(struct.pack("<QQQQ", stamp, stamp, len(colour), len(depth)))
        self._file.write(colour)
        self._file.write(depth)
        self.count += 1

    def _colour_bytes(self, frame: Frame) -> bytes:
        if not self.color or frame.colour is None:
            return self._grey
        rgb = frame.colour.rgb
        if (rgb.shape[1], rgb.shape[0]) != (self.color_width, self.color_height):
            raise ValueError(f"{self.path}: frame {frame.index}'s colour is {rgb.shape[1]}x{rgb.shape[0]}, "
                             f"the file's colour is {self.color_width}x{self.color_height}")
        return encode_colour(rgb, self.color_format, self.jpeg_quality)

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


def _intrinsic_4x4(intrinsics: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = intrinsics
    return matrix


def _colour_camera_of(frame: Frame) -> dict[str, object]:
    """SensWriter's colour camera options from a frame's colour (none if the frame has no colour)."""
    if frame.colour is None:
        return {}
    rgb = frame.colour.rgb
    return {"color_intrinsics": frame.colour.intrinsics, "color_size": (rgb.shape[1], rgb.shape[0]),
            "depth_to_color": frame.colour.depth_to_colour}


def write_sens(path: Path | str, frames: Iterable[Frame], intrinsics: np.ndarray, **options: Any) -> int:
    """Write `frames` (all of one size) to a .sens file; returns how many. options: as SensWriter's;
    the colour camera, unless given, is the first frame's (frames read with colour keep it)."""
    writer: SensWriter | None = None
    try:
        for frame in frames:
            if writer is None:
                writer = SensWriter(path, intrinsics, frame.width, frame.height,
                                    **{**_colour_camera_of(frame), **options})
            writer.write(frame)
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise ValueError(f"{path}: no frames to write")
    return writer.count
