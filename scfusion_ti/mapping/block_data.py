"""The map's voxels as numpy, block by block: the exact form used by save and load."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Per-voxel fields of the map, their dtypes, and the value of a voxel in an unallocated block.
FIELD_DTYPES: dict[str, type] = {
    "log_odds": np.float32,
    "depth_weight": np.uint8,
    "label": np.uint8,
    "label_weight": np.float32,
    "completion_stamp": np.int32,
    "naive_label": np.uint8,
}
UNALLOCATED_VALUES: dict[str, int] = {
    "log_odds": 0,
    "depth_weight": 0,
    "label": 0,
    "label_weight": 0,
    "completion_stamp": -1,
    "naive_label": 0,
}


@dataclass
class BlockData:
    """blocks: (N, 3) int32 block indices; fields: name -> (N, B, B, B) array of FIELD_DTYPES[name],
    indexed [block, x, y, z]."""

    blocks: np.ndarray
    fields: dict[str, np.ndarray]

    def __post_init__(self) -> None:
        blocks = self.blocks
        assert blocks.ndim == 2 and blocks.shape[1] == 3 and blocks.dtype == np.int32, "blocks: (N, 3) int32"
        assert set(self.fields) == set(FIELD_DTYPES), f"fields must be exactly {sorted(FIELD_DTYPES)}"
        for name, array in self.fields.items():
            assert array.dtype == FIELD_DTYPES[name], f"{name}: dtype {array.dtype}, expected {FIELD_DTYPES[name]}"
            assert array.ndim == 4 and array.shape[0] == len(self.blocks), f"{name}: shape {array.shape}"
            assert array.shape[1] == array.shape[2] == array.shape[3], f"{name}: blocks must be cubes"

    @classmethod
    def empty(cls, blocks: np.ndarray, block_size: int) -> "BlockData":
        """Arrays to be filled for the given blocks."""
        blocks = np.ascontiguousarray(blocks, dtype=np.int32).reshape(-1, 3)
        shape = (len(blocks), block_size, block_size, block_size)
        return cls(blocks, {name: np.zeros(shape, dtype) for name, dtype in FIELD_DTYPES.items()})

    @property
    def block_size(self) -> int:
        return int(self.fields["log_odds"].shape[1])

    def __len__(self) -> int:
        return int(len(self.blocks))

    def sorted(self) -> "BlockData":
        """The same blocks in lexicographic (x, y, z) order."""
        order = np.lexsort(self.blocks.T[::-1])
        return BlockData(self.blocks[order], {name: array[order] for name, array in self.fields.items()})

    def dense(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The bounding box of the blocks as dense [x, y, z] arrays, unallocated voxels filled with
        UNALLOCATED_VALUES; returns (the box's min block index, arrays)."""
        size = self.block_size
        if len(self) == 0:
            return np.zeros(3, np.int64), {n: np.zeros((0, 0, 0), d) for n, d in FIELD_DTYPES.items()}
        low = self.blocks.min(axis=0).astype(np.int64)
        counts = self.blocks.max(axis=0).astype(np.int64) - low + 1
        local = self.blocks - low
        dense = {}
        for name, dtype in FIELD_DTYPES.items():
            array: np.ndarray = np.full(tuple(counts * size), UNALLOCATED_VALUES[name], dtype=dtype)
            # A view indexed [block x, block y, block z, x, y, z] of the same memory.
            by_block = array.reshape(counts[0], size, counts[1], size, counts[2], size).transpose(0, 2, 4, 1, 3, 5)
            by_block[local[:, 0], local[:, 1], local[:, 2]] = self.fields[name]
            dense[name] = array
        return low, dense


@dataclass
class ColourBlocks:
    """The colour layer of some blocks: blocks (N, 3) int32; colour (N, B, B, B, 3) float32, the mean
    RGB in 0..255; weight (N, B, B, B) float32, the views averaged (0: no colour), indexed [block, x, y, z]."""

    blocks: np.ndarray
    colour: np.ndarray
    weight: np.ndarray

    def __post_init__(self) -> None:
        count = len(self.blocks)
        assert self.blocks.shape == (count, 3) and self.blocks.dtype == np.int32, "blocks: (N, 3) int32"
        assert self.colour.dtype == np.float32 and self.colour.ndim == 5 and self.colour.shape[0] == count, "colour: (N, B, B, B, 3) float32"
        assert self.colour.shape[4] == 3, "colour: three channels"
        assert self.weight.dtype == np.float32 and self.weight.shape == self.colour.shape[:4], "weight: (N, B, B, B) float32"

    @classmethod
    def empty(cls, blocks: np.ndarray, block_size: int) -> "ColourBlocks":
        blocks = np.ascontiguousarray(blocks, dtype=np.int32).reshape(-1, 3)
        shape = (len(blocks), block_size, block_size, block_size)
        return cls(blocks, np.zeros((*shape, 3), np.float32), np.zeros(shape, np.float32))

    def __len__(self) -> int:
        return int(len(self.blocks))

    def dense(self, low_block: np.ndarray, block_counts: np.ndarray, block_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(colour (X, Y, Z, 3) uint8 rounded, weight (X, Y, Z) float32) over the box of `block_counts`
        blocks from `low_block` (the map's dense crop); colour blocks outside it are left out."""
        counts = np.asarray(block_counts, np.int64)
        colour = np.zeros((*(counts * block_size), 3), np.uint8)
        weight = np.zeros(tuple(counts * block_size), np.float32)
        local = self.blocks.astype(np.int64) - np.asarray(low_block, np.int64)
        inside = np.all((local >= 0) & (local < counts), axis=1)
        if inside.any():
            # Views indexed [block x, block y, block z, x, y, z(, channel)] of the same memory.
            shape = (counts[0], block_size, counts[1], block_size, counts[2], block_size)
            colour_blocks = colour.reshape(*shape, 3).transpose(0, 2, 4, 1, 3, 5, 6)
            weight_blocks = weight.reshape(shape).transpose(0, 2, 4, 1, 3, 5)
            x, y, z = local[inside].T
            colour_blocks[x, y, z] = np.clip(np.rint(self.colour[inside]), 0, 255).astype(np.uint8)
            weight_blocks[x, y, z] = self.weight[inside]
        return colour, weight
