"""The CRF's view of a fused box and the write-back of its result (DESIGN.md section 5).

Order per box: extract, complete, fuse, then `read_crf_snapshot` (map owner) -> crf.regularize
(completion worker, numpy only) -> `write_back_crf` (map owner). The write-back has the semantics of
`scfusion_ti.crf.merge_write_back`: a node is written only where the map's label and weight still
equal the snapshot's exactly; nodes that fusion or mapping changed meanwhile are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.kernels import fusion as kernels
from scfusion_ti.kernels.submap import anchor_vector

if TYPE_CHECKING:
    from scfusion_ti.crf import CRFResult
    from scfusion_ti.mapping import OccupancyMap


@dataclass(frozen=True)
class CRFSnapshot:
    """A box's labels uint8, label weights float32 and node mask bool (occupied: w > 0 and L > 0,
    labelled or not), all (S, S, S) [x, y, z]; 0 / False where unallocated or outside the extent.
    Arguments for crf.regularize(labels, label_weight, node_mask, ...), which takes the labelled
    ones as nodes (and the unlabelled ones too with crf.unlabelled_nodes)."""

    anchor: np.ndarray
    labels: np.ndarray
    label_weight: np.ndarray
    node_mask: np.ndarray


@dataclass(frozen=True)
class WriteBackCounts:
    written: int
    skipped: int


def read_crf_snapshot(occupancy_map: OccupancyMap, anchor: np.ndarray, size: int) -> CRFSnapshot:
    """The box of size^3 voxels (submap.size) at `anchor` as the CRF reads it, after the box's fusion."""
    anchor = np.asarray(anchor, dtype=np.int32).reshape(-1)
    assert anchor.shape == (3,), "anchor must be int[3]"
    shape = (int(size),) * 3
    labels = np.empty(shape, np.uint8)
    label_weight = np.empty(shape, np.float32)
    nodes = np.empty(shape, np.uint8)
    kernels.read_label_snapshot(occupancy_map, anchor_vector(anchor), labels, label_weight, nodes)
    return CRFSnapshot(anchor.copy(), labels, label_weight, nodes.view(np.bool_))


def write_back_crf(occupancy_map: OccupancyMap, snapshot: CRFSnapshot, result: CRFResult) -> WriteBackCounts:
    """Write the CRF result (computed from `snapshot`) at its nodes where the map still holds the
    snapshot's label and weight; every other voxel keeps its current values."""
    shape = snapshot.labels.shape
    for name, array, dtype in (("labels", result.labels, np.uint8), ("weight", result.weight, np.float32),
                               ("nodes", result.nodes, np.bool_)):
        assert array.shape == shape and array.dtype == dtype, f"result.{name} must be {np.dtype(dtype)} {shape}"
    counts = np.zeros(kernels.NUM_COUNTS, np.int32)
    kernels.write_back_labels(
        occupancy_map, anchor_vector(snapshot.anchor), snapshot.labels, snapshot.label_weight,
        np.ascontiguousarray(result.labels), np.ascontiguousarray(result.weight),
        np.ascontiguousarray(result.nodes).view(np.uint8), counts,
    )
    return WriteBackCounts(written=int(counts[kernels.WRITTEN]), skipped=int(counts[kernels.SKIPPED]))
