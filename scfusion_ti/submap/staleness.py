"""Which boxes are due for completion, and the bounded queue they wait in (DESIGN.md section 5).

A voxel is stale if it was never completed (completion_stamp == -1) or last completed more than
tau_t frames ago (map.frame_count - stamp > tau_t). A box is due when it has allocated voxels (the
voxels of allocated blocks inside the extent) and at least tau_s of them are stale. Stamps are the
map's frame_count when the box was extracted (see `extraction.extract_submap`).

Completion is slower than the frame rate, so due boxes wait in a `DueQueue`, most stale first. The
queue holds descriptors, not voxels: the map owner extracts a box only when the completion worker
can take it (`pop_still_due` re-measures it first), so the network sees fresh data.

Per frame, on the map owner's thread: anchors = covering.cover_frustum(...);
queue_due_boxes(queue, measure_staleness(map, anchors, size, tau_t), config.submap, map.frame_count); when
the worker is free: box = pop_still_due(queue, map, config.submap), then
extraction.extract_submap(map, box.anchor, size).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from scfusion_ti.kernels import submap as kernels

if TYPE_CHECKING:
    from scfusion_ti.config import SubmapConfig
    from scfusion_ti.mapping import OccupancyMap

Anchor = tuple[int, int, int]


@dataclass(frozen=True)
class BoxStaleness:
    """Per box of a covering: anchors (N, 3) int32, allocated and stale voxel counts (N,) int64."""

    anchors: np.ndarray
    allocated: np.ndarray
    stale: np.ndarray

    @property
    def stale_fraction(self) -> np.ndarray:
        """float64 (N,) stale / allocated, 0 for a box without allocated voxels."""
        return np.divide(self.stale, self.allocated, out=np.zeros(len(self.allocated)), where=self.allocated > 0)

    def due(self, tau_s: float, min_allocated: float = 0.0, size: int = 1) -> np.ndarray:
        """bool (N,): allocated voxels (at least min_allocated of a size^3 box's), and a stale fraction
        of at least tau_s."""
        enough = self.allocated >= max(1.0, min_allocated * float(size) ** 3)
        return enough & (self.stale_fraction >= tau_s)

    def priority(self, rule: str, size: int) -> np.ndarray:
        """float64 (N,) of submap.priority: `fraction`, the stale fraction of the allocated voxels; or
        `volume`, the stale voxels as a fraction of a size^3 box (what a completion would fill)."""
        if rule == "volume":
            return self.stale / float(size) ** 3
        assert rule == "fraction", f"unknown priority rule {rule!r}"
        return self.stale_fraction


def measure_staleness(occupancy_map: OccupancyMap, anchors: np.ndarray, size: int, tau_t: int) -> BoxStaleness:
    """Allocated and stale voxel counts of every box of size^3 voxels (submap.size), in one kernel
    pass; a voxel is stale if never completed or completed more than tau_t (submap.tau_t) frames ago."""
    anchors = np.ascontiguousarray(anchors, dtype=np.int32).reshape(-1, 3)
    counts = np.zeros((len(anchors), 2), np.int32)
    if len(anchors):
        kernels.count_stale_voxels(occupancy_map, anchors, size, occupancy_map.frame_count, tau_t, counts)
    allocated, stale = (counts[:, column].astype(np.int64) for column in (kernels.ALLOCATED, kernels.STALE))
    return BoxStaleness(anchors, allocated, stale)


@dataclass(frozen=True)
class DueBox:
    """A box waiting for completion: its priority when last measured (`stale_fraction`: the stale
    fraction, or with submap.priority = volume the stale share of a whole box), the frame (map
    frame_count) when it entered the queue, and when it was last measured."""

    anchor: Anchor
    stale_fraction: float
    queued_frame: int
    measured_frame: int


class DueQueue:
    """Bounded priority queue of due boxes, most stale first; ties go to the box measured most
    recently (the camera is looking at it now), then to the latest arrival. Ties are the rule, not
    the exception: a box never completed is stale at 1.0. Offering a box that is already waiting
    updates it. When full, the least stale box (ties: measured longest ago, then the earliest
    arrival) is dropped, possibly the one offered, and counted in `dropped`."""

    def __init__(self, capacity: int) -> None:
        assert capacity >= 1, "capacity must be >= 1"
        self.capacity = int(capacity)
        self.dropped = 0
        self._waiting: dict[Anchor, DueBox] = {}
        self._arrival: dict[Anchor, int] = {}
        self._arrivals = 0

    def __len__(self) -> int:
        return len(self._waiting)

    def __contains__(self, anchor: object) -> bool:
        return _as_anchor(anchor) in self._waiting

    def offer(self, anchor: np.ndarray | Anchor, stale_fraction: float, frame: int) -> bool:
        """Queue or update a due box; False if it was dropped because the queue is full."""
        key = _as_anchor(anchor)
        waiting = self._waiting.get(key)
        if waiting is not None:
            self._waiting[key] = replace(waiting, stale_fraction=float(stale_fraction), measured_frame=int(frame))
            return True
        return self._arrive(DueBox(key, float(stale_fraction), int(frame), int(frame)))

    def put_back(self, box: DueBox) -> bool:
        """Queue a box as it was, its priority and frames kept (a resumed run's boxes: `waiting()`
        of the run it resumes, put back in reverse, arrive in an order that keeps `pop`'s); a box
        already waiting is left as it is. False if dropped because the queue is full."""
        key = _as_anchor(box.anchor)
        if key in self._waiting:
            return True
        return self._arrive(replace(box, anchor=key))

    def _arrive(self, box: DueBox) -> bool:
        key = box.anchor
        self._waiting[key] = box
        self._arrival[key] = self._arrivals
        self._arrivals += 1
        if len(self._waiting) > self.capacity:
            least = min(self._waiting, key=self._priority)
            self.remove(least)
            self.dropped += 1
            return least != key
        return True

    def pop(self, accept: Callable[[Anchor], bool] | None = None) -> DueBox | None:
        """The most stale waiting box (of those `accept` takes, if given), removed from the queue;
        None if there is none. Boxes not accepted stay where they are."""
        candidates = self._waiting if accept is None else [key for key in self._waiting if accept(key)]
        if not candidates:
            return None
        best = max(candidates, key=self._priority)
        box = self._waiting[best]
        self.remove(best)
        return box

    def remove(self, anchor: np.ndarray | Anchor) -> bool:
        """Take a box out without counting it as dropped (it is no longer due); False if not waiting."""
        key = _as_anchor(anchor)
        self._arrival.pop(key, None)
        return self._waiting.pop(key, None) is not None

    def waiting(self) -> list[DueBox]:
        """The waiting boxes in the order `pop` would return them."""
        order = sorted(self._waiting, key=self._priority, reverse=True)
        return [self._waiting[k] for k in order]

    def _priority(self, key: Anchor) -> tuple[float, int, int]:
        box = self._waiting[key]
        return (box.stale_fraction, box.measured_frame, self._arrival[key])


def queue_due_boxes(queue: DueQueue, staleness: BoxStaleness, settings: SubmapConfig, frame: int) -> int:
    """Offer every due box of a measurement (settings.tau_s, min_allocated) to the queue, ranked by
    settings.priority, and take out waiting boxes that the same measurement shows are no longer due;
    returns how many boxes were queued or updated."""
    due = _due(staleness, settings)
    offered = 0
    for anchor, rank, is_due in zip(staleness.anchors, staleness.priority(settings.priority, settings.size), due):
        if is_due:
            offered += int(queue.offer(anchor, float(rank), frame))
        else:
            queue.remove(anchor)
    return offered


def _due(staleness: BoxStaleness, settings: SubmapConfig) -> np.ndarray:
    return staleness.due(settings.tau_s, settings.min_allocated, settings.size)


def pop_still_due(queue: DueQueue, occupancy_map: OccupancyMap, settings: SubmapConfig,
                  accept: Callable[[Anchor], bool] | None = None) -> DueBox | None:
    """The most stale waiting box that a fresh measurement (`measure_staleness` with settings.size
    and settings.tau_t, the submap section) still finds due (settings.tau_s), with that measurement;
    boxes no longer due (an overlapping box's fusion stamped them meanwhile) are taken out on the
    way, uncounted. None when no waiting box is due. For the moment the completion worker can take
    a box: with the `frustum` rule, consecutive frames queue boxes shifted by a few voxels that are
    never measured again under the same anchor. `accept`: only boxes it takes (DueQueue.pop)."""
    while (box := queue.pop(accept)) is not None:
        fresh = measure_staleness(occupancy_map, np.array([box.anchor]), settings.size, settings.tau_t)
        if _due(fresh, settings)[0]:
            return replace(box, stale_fraction=float(fresh.priority(settings.priority, settings.size)[0]),
                           measured_frame=int(occupancy_map.frame_count))
    return None


def _as_anchor(anchor: object) -> Anchor:
    values = tuple(int(v) for v in np.asarray(anchor).reshape(-1))
    assert len(values) == 3, f"an anchor is three voxel indices (got {anchor!r})"
    return values  # type: ignore[return-value]
