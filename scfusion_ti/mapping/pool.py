"""Reusable Taichi storage for occupancy maps: SNode trees are kept for the process, never destroyed.

Why: Taichi 1.7.4 never gives a pointer SNode's memory back (taichi-dev/taichi#5777: destroying the
tree frees only its dense part), and a process that built about 14 trees with blocks in them
segfaults (in a kernel launch or FieldsBuilder.finalize; where exactly varies from run to run). So
a map takes its fields from a tree of its voxel layout that no live map holds, cleared to the exact
state of a new tree, and a new tree is built only when every tree of that layout is in use: a
process holds as many trees as it ever had maps of one layout alive at once, summed over layouts.
A released map's tree goes back at once; a map dropped without `release` gives its tree back when
Python collects it.

Trees are also shared across layouts: a tree's block grid is the map's rounded up to a multiple of
TREE_GRID_STEP blocks per axis (tree_layout), so maps whose extents differ a little (another
voxel size, another --set map.extent) take the same tree. Kernels read the grid from the map, never
from the tree, so a map uses only its own corner of a larger tree, and blocks outside it are never
activated. Why: the crash above comes sooner the more trees a process has built (14 at one layout
after another, seen in a test worker), and a process that makes maps of many layouts (a test
worker, a sweep over voxel sizes) would otherwise build one tree per layout.

Taichi compiles each kernel once per map object it is passed to (the template argument is keyed by
a weak reference to the object; the compiled code is never freed: about 4 MB and 2 s per new map).
So a released map object is kept too, parked on its tree, and the next map asked for with the same
class and layout is that very object, re-initialised: its kernels run again without compiling. Kernels may
bake in from a map only its layout (block size, grid); everything else they use from it must be a
kernel argument (the depth integrator's sensor constants come in their own template argument).
"""

from __future__ import annotations

import functools
import gc
import logging
import threading
import weakref
from dataclasses import dataclass, field
from typing import Any, TypeVar

import taichi as ti
from taichi.lang import impl
from taichi.lang.util import to_taichi_type

from scfusion_ti.kernels import blocks as block_kernels
from scfusion_ti.kernels import mapping
from scfusion_ti.mapping.block_data import FIELD_DTYPES

# The Taichi members a map takes from its storage (the kernels' `m.<name>`).
STORAGE_FIELDS: tuple[str, ...] = (
    *FIELD_DTYPES, "blocks", "touched_stamp", "touched_list", "counters", "colour_blocks", "colour", "colour_weight",
)

Map = TypeVar("Map")
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VoxelLayout:
    """What fixes a map's SNode tree: block size and block grid (the fields and their dtypes are the
    same for every map)."""

    block_size: int
    grid_blocks: tuple[int, int, int]

    @property
    def num_grid_blocks(self) -> int:
        gx, gy, gz = self.grid_blocks
        return gx * gy * gz


# Blocks per axis a tree's grid is a multiple of: 6.4 m at 0.05 m voxels and 8-voxel blocks. Small
# enough that the dense bookkeeping a larger tree carries (36 bytes per grid block) stays small.
TREE_GRID_STEP = 16
# Trees a process may build before it is warned (the crash above came at about 14).
TREES_WARNED_AT = 10


def tree_layout(layout: VoxelLayout) -> VoxelLayout:
    """The layout of the tree a map of `layout` takes: its grid rounded up to TREE_GRID_STEP blocks."""
    rounded = tuple(-(-n // TREE_GRID_STEP) * TREE_GRID_STEP for n in layout.grid_blocks)
    return VoxelLayout(layout.block_size, rounded)  # type: ignore[arg-type]


@ti.data_oriented
class VoxelStorage:
    """One map's fields in an SNode tree of their own: the per-voxel fields under one `pointer` over
    the block grid (`dense` block_size^3 inside), and the dense bookkeeping fields of the mapping
    kernels, and the colour layer under a `pointer` of its own (kernels/colour.py), which a run
    without colour never allocates. ``block_size`` and ``grid_blocks`` are there for kernels given
    the storage itself."""

    def __init__(self, layout: VoxelLayout) -> None:
        self.layout = layout
        self.block_size = layout.block_size
        self.grid_blocks = layout.grid_blocks
        builder = ti.FieldsBuilder()
        self.blocks = builder.pointer(ti.ijk, layout.grid_blocks)
        for name, dtype in FIELD_DTYPES.items():
            setattr(self, name, ti.field(to_taichi_type(dtype)))
            self.blocks.dense(ti.ijk, layout.block_size).place(getattr(self, name))
        self.touched_stamp = ti.field(ti.i32)
        builder.dense(ti.ijk, layout.grid_blocks).place(self.touched_stamp)
        self.touched_list = ti.Vector.field(4, ti.i32)
        builder.dense(ti.i, layout.num_grid_blocks).place(self.touched_list)
        self.counters = ti.field(ti.i32)
        builder.dense(ti.i, mapping.NUM_COUNTERS).place(self.counters)
        self.colour_blocks = builder.pointer(ti.ijk, layout.grid_blocks)
        self.colour = ti.Vector.field(3, ti.f32)
        self.colour_weight = ti.field(ti.f32)
        self.colour_blocks.dense(ti.ijk, layout.block_size).place(self.colour, self.colour_weight)
        self._tree = builder.finalize()

    def clear(self) -> None:
        """Back to the state of a new tree: no block allocated, every dense field 0. Taichi hands a
        deactivated block's memory out again zeroed, as it does new memory."""
        block_kernels.deactivate_blocks(self.blocks)
        block_kernels.deactivate_blocks(self.colour_blocks)
        for dense in (self.touched_stamp, self.touched_list, self.counters):
            dense.fill(0)


@dataclass(eq=False)
class _Slot:
    """A tree, the map using it (a weak reference; None: free) and the released map objects bound to
    it, by class and map layout (their kernels were compiled for that layout)."""

    storage: VoxelStorage
    user: weakref.ref | None = None
    parked: dict[tuple[type, VoxelLayout], Any] = field(default_factory=dict)


class MapPool:
    """The trees of this process by tree layout, and which map holds each. Thread-safe; the lock is
    re-entrant because a map collected during a pool call gives its tree back from inside it."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._slots: dict[VoxelLayout, list[_Slot]] = {}
        self._runtime: weakref.ref | None = None

    def take(self, cls: type[Map], layout: VoxelLayout) -> Map:
        """A `cls` object holding a cleared tree of tree_layout(`layout`) (as ``_storage``): a parked
        one of this layout whose tree is free, else a new object (only ``__new__`` run) on a free
        tree, else on a new tree."""
        with self._lock:
            taken = self._take_free(cls, layout)
            if taken is not None:
                return taken
            busy = self.tree_count(layout) > 0
        if busy:
            gc.collect()  # maps dropped without `release`, but still in reference cycles, free their trees
        with self._lock:
            taken = self._take_free(cls, layout)
            return taken if taken is not None else self._take_new(cls, layout)

    def give_back(self, occupancy_map: Any) -> None:
        """Return the map's tree and park the map object; nothing if it does not hold a tree (already
        given back)."""
        with self._lock:
            slot = self._slot_of(occupancy_map)
            if slot is None or slot.user is None or slot.user() is not occupancy_map:
                return
            slot.user = None
            slot.parked[(type(occupancy_map), _map_layout(occupancy_map))] = occupancy_map

    def tree_count(self, layout: VoxelLayout | None = None) -> int:
        """How many trees this process built (those a map of `layout` would take, default: all), in use
        or free."""
        with self._lock:
            self._forget_after_taichi_reset()
            slots = self._slots.get(tree_layout(layout), []) if layout is not None else sum(self._slots.values(), [])
            return len(slots)

    def _take_free(self, cls: type[Map], layout: VoxelLayout) -> Map | None:
        self._forget_after_taichi_reset()
        free = [slot for slot in self._slots.get(tree_layout(layout), []) if slot.user is None]
        if not free:
            return None
        key = (cls, layout)
        slot = next((s for s in free if key in s.parked), free[0])
        occupancy_map = slot.parked.pop(key, None)
        if occupancy_map is None:
            occupancy_map = object.__new__(cls)
        slot.storage.clear()
        return self._lease(slot, occupancy_map)

    def _take_new(self, cls: type[Map], layout: VoxelLayout) -> Map:
        built = sum(len(slots) for slots in self._slots.values())
        if built + 1 == TREES_WARNED_AT:
            log.warning("this process now holds %d map trees (maps of %d layouts, or alive at once); Taichi 1.7.4 "
                        "has crashed in processes that built about 14: release maps you no longer use, or make "
                        "maps of many layouts in separate processes", built + 1, len(self._slots))
        slot = _Slot(VoxelStorage(tree_layout(layout)))
        self._slots.setdefault(slot.storage.layout, []).append(slot)
        return self._lease(slot, object.__new__(cls))

    def _lease(self, slot: _Slot, occupancy_map: Map) -> Map:
        slot.user = weakref.ref(occupancy_map, functools.partial(self._collected, slot))
        occupancy_map._storage = slot.storage  # type: ignore[attr-defined]  # Map: any map class; this sets it
        return occupancy_map

    def _collected(self, slot: _Slot, reference: weakref.ref) -> None:
        with self._lock:
            if slot.user is reference:
                slot.user = None

    def _slot_of(self, occupancy_map: Any) -> _Slot | None:
        storage = getattr(occupancy_map, "_storage", None)
        slots = self._slots.get(storage.layout, []) if storage is not None else []
        return next((slot for slot in slots if slot.storage is storage), None)

    def _forget_after_taichi_reset(self) -> None:
        # ti.reset (runtime.init_taichi with other settings) destroys every tree and compiled kernel.
        current = impl.get_runtime()
        if self._runtime is None or self._runtime() is not current:
            self._slots.clear()
            self._runtime = weakref.ref(current)


POOL = MapPool()


def _map_layout(occupancy_map: Any) -> VoxelLayout:
    """The layout a map's kernels were compiled for (its own grid, not its tree's)."""
    return VoxelLayout(int(occupancy_map.block_size), tuple(int(n) for n in occupancy_map.grid_blocks))  # type: ignore[arg-type]
