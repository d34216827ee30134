"""Skip-frame training data for the completion network (DESIGN.md section 6; `scfusion gen-data`).

Per room seed: the procedural room, a full-length scanning trajectory of which one frame in
`every` (200) is rendered with Kinect noise and fused through the real front-end
(`OccupancyMap.around_camera`, `DepthIntegrator.integrate`), so inputs are exactly what the network sees at run
time. Candidate boxes are the run-time covering of each fused view (`cover_frustum`) plus a few
random boxes inside the room's footprint, all with their bottom at the floor. A box's input is
`extract_submap(...).network_input`; its target is the simulator's voxelization on the box's own
grid, so input and target coincide voxel for voxel.

Filter (the paper keeps sub-maps with "at most 95% empty voxels and at least 2 labels"; we read the
"and" as both must hold): at most MAX_EMPTY_FRACTION of the target's voxels empty AND at least
MIN_NONEMPTY_LABELS distinct non-empty labels in it.

`room_submaps` is the core, one room in, numpy arrays out, no file I/O. `generate_dataset` runs
rooms in worker processes or Ray tasks (`scfusion_ti.executors`; Taichi with one thread and one
DepthCamera per worker, for all of its rooms), keeps each finished room in the data folder's room
cache (`room_cache.py`, so that an interrupted generation resumes) and then writes shards and the
manifest through `completion.shards`, in the order of the seeds whatever the worker count or
executor. Every random choice is drawn from the room's seed, so the same seeds give the same
sub-maps, byte for byte.
"""

from scfusion_ti.datagen.boxes import MAX_EMPTY_FRACTION, MIN_NONEMPTY_LABELS, candidate_anchors, passes_filters
from scfusion_ti.datagen.dataset import (
    DatasetSummary,
    existing_data,
    generate_dataset,
    resumable_rooms,
    room_split,
    split_of,
)
from scfusion_ti.datagen.room import RoomMaps, RoomSettings, RoomSubmaps, room_submaps

__all__ = [
    "MAX_EMPTY_FRACTION", "MIN_NONEMPTY_LABELS", "DatasetSummary", "RoomMaps", "RoomSettings", "RoomSubmaps",
    "candidate_anchors", "existing_data", "generate_dataset", "passes_filters", "resumable_rooms", "room_split",
    "room_submaps", "split_of",
]
