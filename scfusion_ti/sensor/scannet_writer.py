"""Write frames as a ScanNet export (DESIGN.md section 7), the layout our simulator records."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scfusion_ti.sensor.frame import Frame

DEPTH_SCALE = 1000.0  # ScanNet depth PNGs hold millimetres


class ScanNetWriter:
    """`depth/<i>.png` uint16 mm (0 = hole), `pose/<i>.txt` camera-to-world,
    `intrinsic/intrinsic_depth.txt` 4x4; names are the frame indices, not zero-padded."""

    def __init__(self, out_dir: Path | str, intrinsics: np.ndarray) -> None:
        self.root = Path(out_dir)
        for folder in ("depth", "pose", "intrinsic"):
            (self.root / folder).mkdir(parents=True, exist_ok=True)
        intrinsic_4x4 = np.eye(4)
        intrinsic_4x4[:3, :3] = intrinsics
        np.savetxt(self.root / "intrinsic" / "intrinsic_depth.txt", intrinsic_4x4, fmt="%.6f")
        self.count = 0

    def write(self, frame: Frame, extra_images: dict[str, np.ndarray] | None = None) -> None:
        """Write one frame; `extra_images` maps a folder name to an image saved as `<folder>/<i>.png`."""
        millimetres = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0, neginf=0.0) * DEPTH_SCALE
        depth_png = np.clip(np.round(millimetres), 0, np.iinfo(np.uint16).max).astype(np.uint16)
        write_png(self.root / "depth" / f"{frame.index}.png", depth_png)
        np.savetxt(self.root / "pose" / f"{frame.index}.txt", frame.pose, fmt="%.9f")
        for folder, image in (extra_images or {}).items():
            (self.root / folder).mkdir(exist_ok=True)
            write_png(self.root / folder / f"{frame.index}.png", image)
        self.count += 1


def write_png(path: Path, image: np.ndarray) -> None:
    """Encode in memory, write with Python: cv2.imwrite crashes the process (SIGSEGV, OpenCV 4.x) on
    a path that is not UTF-8, and returns False instead of raising when it cannot write."""
    encoded, data = cv2.imencode(".png", image)
    if not encoded:
        raise ValueError(f"{path}: OpenCV could not encode a {image.dtype} image of shape {image.shape} as PNG")
    path.write_bytes(data.tobytes())
