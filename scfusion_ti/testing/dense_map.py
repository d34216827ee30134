"""Hand-built maps as dense numpy arrays over the whole extent, written into and read back from an
OccupancyMap block by block (through its write_blocks / read_blocks), and the slicing that places a
box in an extent. Importing this module imports Taichi (through the map)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from scfusion_ti.mapping import BlockData, OccupancyMap
from scfusion_ti.mapping.block_data import FIELD_DTYPES, UNALLOCATED_VALUES


def empty_fields(shape: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """Every field over the extent as a never-touched map holds it (completion_stamp -1)."""
    return {name: np.full(shape, UNALLOCATED_VALUES[name], dtype) for name, dtype in FIELD_DTYPES.items()}


def _by_block(array: np.ndarray, block_size: int) -> np.ndarray:
    """A view of a dense [x, y, z] array indexed [block x, block y, block z, x, y, z]."""
    gx, gy, gz = (n // block_size for n in array.shape)
    return array.reshape(gx, block_size, gy, block_size, gz, block_size).transpose(0, 2, 4, 1, 3, 5)


def write_dense(occupancy_map: OccupancyMap, fields: dict[str, np.ndarray], allocated: np.ndarray) -> None:
    """Replace the map by the given dense fields (missing ones as never touched) in the blocks where
    `allocated` (bool over the block grid) is set; the other blocks stay unallocated."""
    assert allocated.shape == occupancy_map.grid_blocks
    full = empty_fields(occupancy_map.shape)
    full.update(fields)
    blocks = np.argwhere(allocated).astype(np.int32)
    data = BlockData.empty(blocks, occupancy_map.block_size)
    for name, array in full.items():
        assert array.shape == occupancy_map.shape, name
        data.fields[name][:] = _by_block(array.astype(FIELD_DTYPES[name]), occupancy_map.block_size)[
            blocks[:, 0], blocks[:, 1], blocks[:, 2]
        ]
    occupancy_map.reset()
    occupancy_map.write_blocks(data)


def read_dense(occupancy_map: OccupancyMap) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(dense fields over the whole extent, unallocated voxels as UNALLOCATED_VALUES; bool block mask)."""
    data = occupancy_map.read_blocks()
    fields = empty_fields(occupancy_map.shape)
    for name, array in fields.items():
        _by_block(array, occupancy_map.block_size)[data.blocks[:, 0], data.blocks[:, 1], data.blocks[:, 2]] = (
            data.fields[name]
        )
    return fields, allocated_blocks(occupancy_map, data.blocks)


def allocated_blocks(occupancy_map: OccupancyMap, blocks: np.ndarray | None = None) -> np.ndarray:
    """bool over the block grid: the given block indices, by default the map's active blocks."""
    blocks = occupancy_map.active_blocks() if blocks is None else blocks
    allocated = np.zeros(occupancy_map.grid_blocks, bool)
    allocated[tuple(np.asarray(blocks, np.int64).reshape(-1, 3).T)] = True
    return allocated


def voxel_mask(allocated_blocks: np.ndarray, block_size: int) -> np.ndarray:
    """bool per voxel: in an allocated block."""
    return allocated_blocks.repeat(block_size, 0).repeat(block_size, 1).repeat(block_size, 2)


def box_slices(
    anchor: Sequence[int] | np.ndarray, size: int | Sequence[int], shape: Sequence[int]
) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """(slices into the extent, slices into the box) of the part of the box inside the extent; the box
    starts at `anchor` (extent voxels) and is `size` on every side, or (sx, sy, sz)."""
    sizes = np.broadcast_to(np.asarray(size, np.int64), (3,))
    in_map, in_box = [], []
    for a, s, n in zip(np.asarray(anchor, np.int64), sizes, shape):
        low, high = max(int(a), 0), min(int(a + s), int(n))
        high = max(high, low)
        in_map.append(slice(low, high))
        in_box.append(slice(int(low - a), int(high - a)))
    return tuple(in_map), tuple(in_box)
