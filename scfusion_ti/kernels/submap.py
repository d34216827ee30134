"""Sub-map kernels (DESIGN.md section 5): per-box staleness counts, the per-layer histogram behind
the floor estimate, and the extraction of a box into the network's two input channels.

A box is `size`^3 voxels from its `anchor` (the min-corner voxel index, int[3]). Anchors need not
be block aligned and a box may reach beyond the map's extent: voxels outside the extent, like
voxels of unallocated blocks, count as not allocated and are never written. Every kernel takes
the map (`m`, an `OccupancyMap`) as a template argument; the box size comes from the arrays'
shapes or an argument, so one compiled kernel serves every box size.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

from scfusion_ti.kernels.mapping import NEVER_COMPLETED

_LN2 = 0.6931471805599453

# Columns of the staleness counts.
ALLOCATED = 0
STALE = 1


# --- voxels of a box -----------------------------------------------------------------------------


def anchor_vector(anchor) -> ti.Vector:
    """An int[3] anchor as the ivec3 kernel argument."""
    return ti.Vector([int(v) for v in anchor], dt=ti.i32)


@ti.func
def block_in_grid(m: ti.template(), b: ti.math.ivec3) -> bool:
    inside = True
    for a in ti.static(range(3)):
        if b[a] < 0 or b[a] >= m.grid_blocks[a]:
            inside = False
    return inside


@ti.func
def voxel_allocated(m: ti.template(), g: ti.math.ivec3) -> bool:
    """Inside the extent and in an active block (is_active alone would be asked out of bounds)."""
    allocated = False
    b = g // m.block_size  # floor division, also for the negative indices of a box past the extent
    if block_in_grid(m, b):
        allocated = ti.is_active(m.blocks, b)
    return allocated


@ti.func
def depth_observed(m: ti.template(), g: ti.math.ivec3, observed_weight: ti.f32) -> bool:
    return ti.cast(m.depth_weight[g], ti.f32) >= observed_weight


@ti.func
def occupied(m: ti.template(), g: ti.math.ivec3) -> bool:
    """The occupied state, w > 0 and L > 0: completion-only voxels (w = 1) included."""
    return m.depth_weight[g] > 0 and m.log_odds[g] > 0.0


@ti.func
def observed_empty(m: ti.template(), g: ti.math.ivec3) -> bool:
    return m.depth_weight[g] > 0 and m.log_odds[g] <= 0.0


@ti.func
def blocks_spanned(m: ti.template(), size: ti.i32) -> ti.i32:
    """Blocks a box of `size` voxels can overlap along one axis (one more when not block aligned)."""
    return size // m.block_size + 1


@ti.func
def overlap(m: ti.template(), anchor: ti.math.ivec3, size: ti.i32, b: ti.math.ivec3):
    """The voxel range [low, high) shared by the box and block b (empty if low >= high somewhere)."""
    low = ti.max(anchor, b * m.block_size)
    high = ti.min(anchor + size, (b + 1) * m.block_size)
    return low, high


@ti.func
def run_in_block(m: ti.template(), z: ti.i32, remaining: ti.i32) -> ti.i32:
    """How many voxels from map index z along z stay in z's block, at most `remaining`. Kernels walk
    a box's rows along z in such runs and ask whether the block is allocated once per run, not per
    voxel (about 1.5x faster)."""
    return ti.min(m.block_size - (z - (z // m.block_size) * m.block_size), remaining)


@ti.func
def box_run(m: ti.template(), anchor: ti.math.ivec3, i: ti.i32, j: ti.i32, k: ti.i32, size: ti.i32):
    """The run of row (i, j) of a box that starts at box index k: (its first voxel's map index,
    its length, whether its block is allocated). The walk every box kernel does per row:
    `k = 0; while k < size: start, run, allocated = box_run(...); ...; k += run`."""
    start = anchor + ti.Vector([i, j, k])
    return start, run_in_block(m, start[2], size - k), voxel_allocated(m, start)


# --- staleness -----------------------------------------------------------------------------------


@ti.kernel
def count_stale_voxels(
    m: ti.template(),
    anchors: ti.types.ndarray(dtype=ti.i32, ndim=2),
    size: ti.i32,
    frame_count: ti.i32,
    tau_t: ti.i32,
    counts: ti.types.ndarray(dtype=ti.i32, ndim=2),
):
    """counts[n] += (allocated voxels, stale voxels) of box n (counts zeroed by the caller). Stale:
    never completed, or completed more than tau_t frames before frame_count. One task per (box,
    block): unallocated blocks cost one lookup."""
    span = blocks_spanned(m, size)
    for n, bi, bj, bk in ti.ndrange(anchors.shape[0], span, span, span):
        anchor = ti.Vector([anchors[n, 0], anchors[n, 1], anchors[n, 2]])
        b = anchor // m.block_size + ti.Vector([bi, bj, bk])
        if block_in_grid(m, b):
            if ti.is_active(m.blocks, b):
                low, high = overlap(m, anchor, size, b)
                allocated = 0
                stale = 0
                # Nested ranges, not one ndrange: ndrange's flattened index costs a division per voxel.
                for i in range(low[0], high[0]):
                    for j in range(low[1], high[1]):
                        for k in range(low[2], high[2]):
                            stamp = m.completion_stamp[i, j, k]
                            allocated += 1
                            if stamp == NEVER_COMPLETED or frame_count - stamp > tau_t:
                                stale += 1
                if allocated > 0:
                    ti.atomic_add(counts[n, ALLOCATED], allocated)
                    ti.atomic_add(counts[n, STALE], stale)


# --- floor estimate ------------------------------------------------------------------------------


@ti.kernel
def count_upward_surfaces(
    m: ti.template(), observed_weight: ti.f32, counts: ti.types.ndarray(dtype=ti.i32, ndim=1)
):
    """counts[j] += number of voxels in layer j (map y) that are occupied and observed by depth with
    an observed-empty voxel right above: the tops of horizontal surfaces (counts zeroed by the
    caller). Runs over every allocated voxel."""
    top = m.grid_blocks[1] * m.block_size - 1
    for i, j, k in m.log_odds:
        g = ti.Vector([i, j, k])
        if j < top and depth_observed(m, g, observed_weight) and occupied(m, g):
            # An unallocated neighbour reads w = 0 (unknown), not empty.
            if observed_empty(m, g + ti.Vector([0, 1, 0])):
                ti.atomic_add(counts[j], 1)


# --- extraction ----------------------------------------------------------------------------------


@ti.func
def signed_occupancy(log_odds: ti.f32) -> ti.f32:
    """2p - 1 for p = 1 / (1 + 2^-L): (1 - 2^-|L|) / (1 + 2^-|L|) with L's sign, in [-1, 1] by
    construction (no overflow for any L). One exp instead of tanh, which is 1.5x slower here."""
    q = ti.exp(-ti.abs(log_odds) * _LN2)
    magnitude = (1.0 - q) / (1.0 + q)
    return magnitude if log_odds >= 0.0 else -magnitude



@ti.kernel
def extract_network_input(
    m: ti.template(),
    anchor: ti.math.ivec3,
    observed_weight: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=4),
):
    """out[0] = clamp(2p - 1, -1, 1) where depth observed the voxel (w >= observed_weight), else 0;
    out[1] = 0 where observed, else 1. out is (2, S, S, S), indexed [channel, x, y, z] from anchor."""
    size = out.shape[1]
    for i, j in ti.ndrange(size, size):
        k = 0
        while k < size:
            start, run, allocated = box_run(m, anchor, i, j, k, size)
            for r in range(run):
                occupancy = 0.0
                unknown = 1.0
                g = start + ti.Vector([0, 0, r])
                if allocated:  # nested, not `and`: Taichi evaluates both operands
                    if depth_observed(m, g, observed_weight):
                        occupancy = signed_occupancy(m.log_odds[g])
                        unknown = 0.0
                out[0, i, j, k + r] = occupancy
                out[1, i, j, k + r] = unknown
            k += run
