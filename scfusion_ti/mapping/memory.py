"""Measured memory per allocated voxel, Taichi's allocator included (not a sum of dtype sizes).

A scratch SNode tree of a map's fields (pool.VoxelStorage) allocates and writes many blocks; the
growth of the process's resident memory over the voxels allocated is the figure. It runs in a fresh
process: in one whose maps freed blocks, Taichi would hand back pages that are already resident and
the growth would read low. Host memory (Linux /proc/self/statm); the layout is the same on CUDA.
occupancy_map.py uses its size check (no Taichi runs for it); bench and tests the probe.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import taichi as ti

from scfusion_ti.kernels import blocks as block_kernels
from scfusion_ti.mapping.block_data import FIELD_DTYPES, BlockData
from scfusion_ti.mapping.pool import VoxelLayout, VoxelStorage
from scfusion_ti.runtime import init_taichi

_PROBE_GRID = (16, 8, 16)  # 2047 blocks written: 1 M voxels, about 16 MB


# Per block of the grid, allocated or not: the pointer SNodes' slots (8 bytes each: the map's and
# the colour layer's) and the mapping kernels' dense bookkeeping, touched_stamp (4) and touched_list (16).
GRID_BYTES_PER_BLOCK = 36
STORED_BYTES_PER_VOXEL = 15  # the six fields (block_data.FIELD_DTYPES); Taichi adds about 0-5 %
# The colour layer (output.colour = rgb) adds 16 bytes per voxel of the blocks near surfaces only;
# the estimate leaves it out (it refuses settings that cannot fit, it does not size a machine).
# What a room scan observes and so allocates (free space included): a 7 x 7 x 3 m room. The estimate
# is for refusing settings that cannot fit, not for sizing a machine.
TYPICAL_SCAN_M3 = 150.0
# The run folder's files per voxel of that scan (map.npz, map_state.npz, mesh, points, pictures):
# runs/demo (sim:0, 0.05 m) measured 8.3 MB for its 1.2 M, about 7 bytes; with a margin.
OUTPUT_BYTES_PER_SCANNED_VOXEL = 10
# Taichi indexes a field with 32-bit integers.
MAX_VOXELS_PER_AXIS = 2**31 - 1


def _scanned_voxels(voxel_size: float, block_size: int, grid_blocks: tuple[int, int, int]) -> float:
    """The voxels of TYPICAL_SCAN_M3, or of the whole extent if it is smaller."""
    extent_m3 = float(np.prod(np.array(grid_blocks, np.float64) * block_size * voxel_size))
    return min(extent_m3, TYPICAL_SCAN_M3) / voxel_size**3


def estimated_map_bytes(voxel_size: float, block_size: int, grid_blocks: tuple[int, int, int]) -> int:
    """Host memory a map of this layout is expected to take after a room scan: the grid's
    bookkeeping plus the voxels of TYPICAL_SCAN_M3 (or the whole extent, if smaller)."""
    blocks = int(np.prod(np.array(grid_blocks, dtype=np.float64)))
    return int(GRID_BYTES_PER_BLOCK * blocks + STORED_BYTES_PER_VOXEL * _scanned_voxels(voxel_size, block_size, grid_blocks))


def estimated_output_bytes(voxel_size: float, block_size: int, grid_blocks: tuple[int, int, int]) -> int:
    """Disk space the run folder's files are expected to take after a room scan of this layout."""
    return int(OUTPUT_BYTES_PER_SCANNED_VOXEL * _scanned_voxels(voxel_size, block_size, grid_blocks))


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (Linux), None elsewhere."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def map_size_problem(voxel_size: float, block_size: int, grid_blocks: tuple[int, int, int],
                     budget_bytes: int | None = None) -> str | None:
    """Why a map of this layout cannot be made here (too many voxels along an axis for Taichi's
    indices, or more memory expected than `budget_bytes`, default: 80 % of what is available),
    with the numbers and the setting to change; None if it fits."""
    if any(n * block_size > MAX_VOXELS_PER_AXIS for n in grid_blocks):
        return (f"a grid of {grid_blocks} blocks of {block_size} voxels exceeds Taichi's 2^31 voxels per axis; "
                "reduce map.extent or raise map.voxel_size")
    if budget_bytes is None:
        available = available_bytes()
        budget_bytes = None if available is None else int(0.8 * available)
    if budget_bytes is None:
        return None
    needed = estimated_map_bytes(voxel_size, block_size, grid_blocks)
    if needed <= budget_bytes:
        return None
    return (f"the map needs about {needed / 2**30:.1f} GiB (voxel {voxel_size:g} m, {int(np.prod(grid_blocks))} "
            f"blocks over the extent) but {budget_bytes / 2**30:.1f} GiB is free to use; raise "
            "map.voxel_size (--set map.voxel_size=0.05) or shrink map.extent")


def resident_bytes() -> int:
    """The process's resident memory now (Linux)."""
    statm = Path("/proc/self/statm")
    if not statm.is_file():
        raise RuntimeError("resident memory is only measured on Linux (/proc/self/statm)")
    return int(statm.read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@functools.lru_cache(maxsize=None)
def measured_bytes_per_voxel(block_size: int = 8) -> float:
    """Resident bytes per voxel of the map's blocks, measured in a fresh process (cached)."""
    command = [sys.executable, "-m", "scfusion_ti.mapping.memory", str(block_size)]
    done = subprocess.run(command, capture_output=True, text=True, check=False, timeout=300)
    if done.returncode != 0:
        raise RuntimeError(f"memory probe failed: {done.stderr.strip().splitlines()[-1:]}")
    return float(done.stdout.strip().splitlines()[-1])


def probe_in_this_process(block_size: int) -> float:
    """Write every block of a scratch tree but one (which compiles the kernels) and divide the resident
    memory it added by the voxels written. Only meaningful in a process that has freed no map."""
    # A tree of its own, outside the pool: the probe is the only user of this process.
    scratch = VoxelStorage(VoxelLayout(block_size, _PROBE_GRID))
    every_block = np.stack(np.meshgrid(*[np.arange(n) for n in _PROBE_GRID], indexing="ij"), -1).reshape(-1, 3)
    data = BlockData.empty(every_block, block_size)
    for array in data.fields.values():
        array.fill(1)  # real content touches every page
    first, rest = _rows(data, slice(0, 1)), _rows(data, slice(1, None))
    _write(scratch, first)
    ti.sync()
    before = resident_bytes()
    _write(scratch, rest)
    ti.sync()
    return (resident_bytes() - before) / (len(rest) * block_size**3)


def _write(storage: VoxelStorage, data: BlockData) -> None:
    for name in FIELD_DTYPES:
        block_kernels.scatter_field(getattr(storage, name), storage.block_size, data.blocks, data.fields[name])


def _rows(data: BlockData, rows: slice) -> BlockData:
    return BlockData(
        np.ascontiguousarray(data.blocks[rows]), {n: np.ascontiguousarray(a[rows]) for n, a in data.fields.items()}
    )


if __name__ == "__main__":
    init_taichi("cpu", threads=1)
    print(probe_in_this_process(int(sys.argv[1])))
