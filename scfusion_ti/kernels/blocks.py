"""Block-tree kernels shared by the map's tree and its colour layer's: list a `pointer` SNode's
allocated blocks, deactivate them all, and copy one field's voxels of given blocks to and from
numpy. The tree (``m.blocks`` or ``m.colour_blocks``, kernels/mapping.py and kernels/colour.py) and
the field come in as template arguments, so one kernel serves every tree and field; each is
compiled once per tree or field it is given, and trees are kept for the process (mapping/pool.py).
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

from scfusion_ti.kernels.mapping import LISTED_BLOCKS


@ti.kernel
def list_blocks(tree: ti.template(), counters: ti.template(), out: ti.types.ndarray(dtype=ti.i32, ndim=2)):
    """out[:counters[LISTED_BLOCKS]] = indices of the tree's allocated blocks (in no particular order)."""
    counters[LISTED_BLOCKS] = 0
    for i, j, k in tree:
        slot = ti.atomic_add(counters[LISTED_BLOCKS], 1)
        out[slot, 0] = i
        out[slot, 1] = j
        out[slot, 2] = k


@ti.kernel
def deactivate_blocks(tree: ti.template()):
    """Deactivate every allocated block of the tree (Taichi hands their memory out again zeroed)."""
    for i, j, k in tree:
        ti.deactivate(tree, [int(i), int(j), int(k)])


@ti.kernel
def gather_field(
    field: ti.template(), block_size: ti.template(), blocks: ti.types.ndarray(dtype=ti.i32, ndim=2),
    out: ti.types.ndarray(),
):
    """Copy the field's voxels of the given (allocated) blocks into (N, B, B, B) arrays, with a last
    axis of the vector's size for a vector field; `out` has the field's dtype."""
    for n, i, j, k in ti.ndrange(blocks.shape[0], block_size, block_size, block_size):
        g = ti.Vector([blocks[n, 0], blocks[n, 1], blocks[n, 2]]) * block_size + ti.Vector([i, j, k])
        if ti.static(isinstance(field, ti.MatrixField)):
            for channel in ti.static(range(field.n)):
                out[n, i, j, k, channel] = field[g][channel]
        else:
            out[n, i, j, k] = field[g]


@ti.kernel
def scatter_field(
    field: ti.template(), block_size: ti.template(), blocks: ti.types.ndarray(dtype=ti.i32, ndim=2),
    values: ti.types.ndarray(),
):
    """Overwrite the field's voxels of the given blocks (the inverse of gather_field); a block not
    allocated yet is allocated by the write."""
    for n, i, j, k in ti.ndrange(blocks.shape[0], block_size, block_size, block_size):
        g = ti.Vector([blocks[n, 0], blocks[n, 1], blocks[n, 2]]) * block_size + ti.Vector([i, j, k])
        if ti.static(isinstance(field, ti.MatrixField)):
            field[g] = ti.Vector([values[n, i, j, k, channel] for channel in ti.static(range(field.n))])
        else:
            field[g] = values[n, i, j, k]
