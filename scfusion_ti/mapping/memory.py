"""Measured memory per allocated voxel, Taichi's allocator included (not a sum of dtype sizes).

A scratch SNode tree of a map's fields (pool.VoxelStorage) allocates and writes many blocks; the
growth of the process's resident memory over the voxels allocated is the figure. It runs in a fresh
process: in one whose maps freed blocks, Taichi would hand back pages that are already resident and
the growth would read low. Host memory (Linux /proc/self/statm); the layout is the same on CUDA.
Imports no map code at module level; the map itself does not use it (bench and tests call it).
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

_PROBE_GRID = (16, 8, 16)  # 2047 blocks written: 1 M voxels, about 16 MB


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
    """Write every block of a scratch tree but one (which compiles the kernel) and divide the resident
    memory it added by the voxels written. Only meaningful in a process that has freed no map."""
    import taichi as ti

    from scfusion_ti.kernels import mapping
    from scfusion_ti.mapping.block_data import FIELD_DTYPES, BlockData
    from scfusion_ti.mapping.pool import VoxelLayout, VoxelStorage

    # A tree of its own, outside the pool: the probe is the only user of this process.
    scratch = VoxelStorage(VoxelLayout(block_size, _PROBE_GRID))
    every_block = np.stack(np.meshgrid(*[np.arange(n) for n in _PROBE_GRID], indexing="ij"), -1).reshape(-1, 3)
    data = BlockData.empty(every_block, block_size)
    for array in data.fields.values():
        array.fill(1)  # real content touches every page
    first, rest = _rows(data, slice(0, 1)), _rows(data, slice(1, None))
    mapping.scatter_blocks(scratch, first.blocks, *(first.fields[name] for name in FIELD_DTYPES))
    ti.sync()
    before = resident_bytes()
    mapping.scatter_blocks(scratch, rest.blocks, *(rest.fields[name] for name in FIELD_DTYPES))
    ti.sync()
    return (resident_bytes() - before) / (len(rest) * block_size**3)


def _rows(data, rows: slice):
    from scfusion_ti.mapping.block_data import BlockData

    return BlockData(
        np.ascontiguousarray(data.blocks[rows]), {n: np.ascontiguousarray(a[rows]) for n, a in data.fields.items()}
    )


if __name__ == "__main__":
    from scfusion_ti.runtime import init_taichi

    init_taichi("cpu", threads=1)
    print(probe_in_this_process(int(sys.argv[1])))
