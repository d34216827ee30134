"""Decoding a frame's RGB image (JPEG or PNG bytes) without ever raising past the reader."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scfusion_ti.geometry import is_rigid
from scfusion_ti.sensor.depth_png import PNG_SIGNATURE, png_problem


class ColourProblem(Exception):
    """A frame's colour image cannot be used; the reader keeps the frame without colour and warns."""

    def __init__(self, path: Path | str, detail: str) -> None:
        super().__init__(f"{path}: {detail}")
        self.path = path
        self.detail = detail


def read_bytes(path: Path) -> bytes:
    """The file's bytes, or ColourProblem naming it. (Read by us, not by cv2.imread, which cannot
    open some non-UTF-8 paths and says nothing about why a file did not load.)"""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ColourProblem(path, "colour image not found") from None
    except OSError as error:
        raise ColourProblem(path, f"colour image cannot be read ({error.strerror or error})") from None


def decode_rgb(path: Path | str, data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG or PNG bytes (grey images become three equal channels; an
    alpha channel is dropped), or ColourProblem naming `path`."""
    if not data:
        raise ColourProblem(path, "empty colour image")
    if data.startswith(PNG_SIGNATURE):  # checked first: OpenCV prints its own line for a damaged PNG
        problem = png_problem(data)
        if problem is not None:
            raise ColourProblem(path, f"colour image: {problem}")
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as error:  # e.g. out of memory for a huge image
        raise ColourProblem(path, f"colour image does not decode ({str(error).strip()[:80]})") from None
    if image is None or image.size == 0:
        raise ColourProblem(path, "colour image does not decode (not a JPEG or PNG, or damaged)")
    if image.dtype == np.uint16:  # a 16-bit PNG: keep the high byte
        image = np.right_shift(image, 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ColourProblem(path, f"colour image of dtype {image.dtype}, expected 8 or 16 bits per channel")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    elif image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    else:
        raise ColourProblem(path, f"colour image with {image.shape[2]} channels")
    return np.ascontiguousarray(image)


def depth_to_colour_transform(
    extrinsic_colour: np.ndarray, extrinsic_depth: np.ndarray, path: Path | str
) -> np.ndarray:
    """inv(extrinsic_colour) @ extrinsic_depth, ScanNet's depth-to-colour transform (each extrinsic a
    camera's pose in a common frame), or ColourProblem naming `path` if either is not rigid: a wrong
    registration paints every surface with its neighbour's colour, which is worse than none."""
    for name, matrix in (("extrinsic_color", extrinsic_colour), ("extrinsic_depth", extrinsic_depth)):
        if not is_rigid(np.asarray(matrix, np.float64)):
            raise ColourProblem(path, f"{name} is not a rigid transform, so the colour camera's place is unknown")
    return np.linalg.inv(np.asarray(extrinsic_colour, np.float64)) @ np.asarray(extrinsic_depth, np.float64)
