"""A box of the map as the completion network's input (DESIGN.md section 5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.kernels import submap as kernels

if TYPE_CHECKING:
    from scfusion_ti.mapping import OccupancyMap


@dataclass(frozen=True)
class ExtractedSubmap:
    """What the completion worker gets. anchor: int32[3] min-corner voxel index; frame: the map's
    frame_count at extraction, the completion stamp its fusion will write; network_input: float32
    (2, S, S, S) indexed [channel, x, y, z] in the map frame (y up)."""

    anchor: np.ndarray
    frame: int
    network_input: np.ndarray


def extract_submap(occupancy_map: OccupancyMap, anchor: np.ndarray, size: int, observed_weight: float,
                   out: np.ndarray | None = None) -> ExtractedSubmap:
    """The box of size^3 voxels (submap.size) from `anchor` as the network's two channels:

    - [1], the unknown mask: 1 where the depth weight is below observed_weight
      (sensor_model.observed_weight, 2), i.e. depth never observed the voxel, else 0;
    - [0], occupancy: clamp(2p - 1, -1, 1) with p = 1 / (1 + 2^-L) where the mask is 0, and 0
      wherever the mask is 1. So voxels touched only by completion (w = 1, L > 0) are unknown in
      both channels: the network never sees its own earlier predictions as evidence.

    Voxels of unallocated blocks and voxels outside the extent read as unknown: (0, 1).
    out: an optional float32 (2, S, S, S) C-contiguous array to fill (and return) instead of a new
    one; it must not be refilled while the completion worker still reads it.
    """
    anchor = np.asarray(anchor, dtype=np.int32).reshape(-1)
    assert anchor.shape == (3,), "anchor must be int[3]"
    size = int(size)
    shape = (2, size, size, size)
    if out is None:
        out = np.empty(shape, np.float32)
    assert out.shape == shape and out.dtype == np.float32 and out.flags.c_contiguous, f"out must be C float32 {shape}"
    kernels.extract_network_input(occupancy_map, kernels.anchor_vector(anchor), float(observed_weight), out)
    return ExtractedSubmap(anchor.copy(), int(occupancy_map.frame_count), out)
