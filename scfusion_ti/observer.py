"""What the core tells an onlooker (a live viewer, a recorder) as a run goes: each frame it
processed and each sub-map it fused. The core calls these on the map owner's thread, right after
the work, with numpy arrays only (never a Taichi object); an observer must return at once (copy
what it needs and hand it to a thread of its own), since its time counts in the frame's.
`run/viewer.py` is the rerun one."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class RunObserver(Protocol):
    def on_frame(self, index: int, pose: np.ndarray, depth: np.ndarray, front_end_ms: float, integrated: bool) -> None:
        """A frame processed: its sequence index, camera-to-world pose, depth in metres (the array
        the reader gave, not to be kept: copy what is needed) and the front-end milliseconds."""

    def on_submap(self, anchor: tuple[int, int, int], labels: np.ndarray) -> None:
        """A completed sub-map fused into the map: its min-corner voxel index and the network's
        labels (uint8, S x S x S, 0 empty) on the map's grid."""
