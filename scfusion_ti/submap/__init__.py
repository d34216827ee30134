"""Sub-maps (DESIGN.md section 5): the boxes covering a view, which of them are due for completion,
and a box extracted as the network's input. Called by the map owner only."""

from scfusion_ti.submap.covering import (
    cover_frustum,
    estimate_floor_height,
    floor_voxel_index,
    resolve_floor_height,
    submap_bottom_index,
)
from scfusion_ti.submap.extraction import ExtractedSubmap, extract_submap
from scfusion_ti.submap.staleness import (
    BoxStaleness,
    DueBox,
    DueQueue,
    measure_staleness,
    pop_still_due,
    queue_due_boxes,
)

__all__ = [
    "BoxStaleness",
    "DueBox",
    "DueQueue",
    "ExtractedSubmap",
    "cover_frustum",
    "estimate_floor_height",
    "extract_submap",
    "floor_voxel_index",
    "submap_bottom_index",
    "measure_staleness",
    "pop_still_due",
    "queue_due_boxes",
    "resolve_floor_height",
]
