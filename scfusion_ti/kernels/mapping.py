"""Mapping kernels (DESIGN.md section 4): one launch per depth frame (`integrate_depth`: block
allocation along pixel rays, then the projective log-odds update of the blocks touched). Block-wise
copies between the map and numpy, listing and clearing its blocks: kernels/blocks.py.

Every kernel takes the map (`m`, an `OccupancyMap`) as a template argument and uses its fields:
``blocks`` (the pointer SNode over voxel blocks), the per-voxel fields, ``touched_stamp`` (dense over
blocks: the stamp of the last frame that touched each block), ``touched_list`` (compact list of the
blocks touched this frame, xyz and a "fresh" flag) and ``counters``. The voxel update also takes
the sensor model (`s`, whose ``sensor`` is a `SensorConstants`) as a template argument. Numbers that
shape the code are read at compile time: block size and grid from ``m``, the sensor model from ``s``.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from scfusion_ti.config import SensorModelConfig

# Slots of m.counters.
VALID_PIXELS = 0
TOUCHED_BLOCKS = 1
NEW_BLOCKS = 2
OUT_OF_EXTENT = 3
LISTED_BLOCKS = 4
SURFACE_BLOCKS = 5  # the first this many of the touched list are the surface band's blocks
NUM_COUNTERS = 8

NEVER_COMPLETED = -1
_INV_LN2 = 1.4426950408889634
_FAR = 1e30
_SHORTCUT_MARGIN = 1e-4  # relative; far above float32 rounding (6e-8)


@dataclass(frozen=True)
class SensorConstants:
    """The B-spline sensor model in the units the kernels use (metres, integer weights)."""

    mu: float
    sigma_min: float
    sigma_max: float
    p_min: float
    p_max: float
    log_odds_min: float
    log_odds_max: float
    weight_increment: int
    weight_max: int
    free_log_odds: float  # the change at p = p_min, the clamped free-space case
    z_sigma_max: float  # camera depth from which mu sqrt(z) reaches sigma_max
    free_without_sigma: float  # d - z beyond this: more than 3 sigma in front of the surface for any sigma
    hidden_without_sigma: float  # z - d beyond this: more than 6 sigma behind the surface for any sigma

    @classmethod
    def from_settings(cls, model: SensorModelConfig, voxel: float) -> "SensorConstants":
        """The constants of a sensor model on a map of `voxel`-metre voxels (whole-number weights:
        checked by SensorModelConfig)."""
        return cls(
            mu=model.mu,
            sigma_min=model.sigma_min_voxels * voxel,
            sigma_max=model.sigma_max_voxels * voxel,
            p_min=model.p_min,
            p_max=model.p_max,
            log_odds_min=model.log_odds_min,
            log_odds_max=model.log_odds_max,
            weight_increment=int(model.weight_increment),
            weight_max=int(model.weight_max),
            free_log_odds=math.log2(model.p_min / (1.0 - model.p_min)),
            z_sigma_max=(model.sigma_max_voxels * voxel / model.mu) ** 2,
            free_without_sigma=3.0 * model.sigma_max_voxels * voxel * (1.0 + _SHORTCUT_MARGIN),
            hidden_without_sigma=6.0 * model.sigma_max_voxels * voxel * (1.0 + _SHORTCUT_MARGIN),
        )


# --- the sensor model ---------------------------------------------------------------------------


@ti.func
def quadratic_bspline(t: ti.f32) -> ti.f32:
    """B(t) of DESIGN.md section 4: 0 below -3, 1 above 3."""
    b = 1.0
    if t < -3.0:
        b = 0.0
    elif t <= -1.0:
        b = (3.0 + t) ** 3 / 48.0
    elif t <= 1.0:
        b = 0.5 + t * (9.0 - t * t) / 24.0
    elif t <= 3.0:
        b = 1.0 - (3.0 - t) ** 3 / 48.0
    return b


@ti.func
def occupancy_evidence(s: ti.template(), measured: ti.f32, z: ti.f32) -> ti.f32:
    """H = B(x) - B(x - 3) / 2 with x = (z - d) / sigma; exactly 0.5 (no evidence) at the surface and
    from 6 sigma behind it."""
    sigma = s.sensor.sigma_max
    if z < s.sensor.z_sigma_max:  # beyond it mu sqrt(z) exceeds the upper clamp: no sqrt needed
        sigma = ti.math.clamp(s.sensor.mu * ti.sqrt(z), s.sensor.sigma_min, s.sensor.sigma_max)
    x = (z - measured) / sigma
    evidence = 0.0  # B(x) = B(x - 3) = 0 more than 3 sigma in front: the common free-space case
    if x >= -3.0:
        evidence = quadratic_bspline(x) - 0.5 * quadratic_bspline(x - 3.0)
    return evidence


@ti.func
def fuse_depth_observation(m: ti.template(), s: ti.template(), g: ti.math.ivec3, measured: ti.f32, z: ti.f32):
    # Two common cases need neither the sqrt nor the division of occupancy_evidence, whatever sigma
    # is at z: more than 3 sigma_max in front of the surface is free space (evidence 0), more than
    # 6 sigma_max behind it is no evidence (0.5). The margins in SensorConstants keep float rounding
    # of x = (z - d) / sigma from ever reaching -3 or 6 where a shortcut is taken.
    ahead = measured - z
    if ahead > s.sensor.free_without_sigma:
        apply_log_odds_change(m, s, g, s.sensor.free_log_odds)
    elif -ahead <= s.sensor.hidden_without_sigma:
        evidence = occupancy_evidence(s, measured, z)
        if evidence != 0.5:
            change = s.sensor.free_log_odds
            if evidence > s.sensor.p_min:
                p = ti.min(evidence, s.sensor.p_max)
                change = ti.log(p / (1.0 - p)) * _INV_LN2
            apply_log_odds_change(m, s, g, change)


@ti.func
def apply_log_odds_change(m: ti.template(), s: ti.template(), g: ti.math.ivec3, change: ti.f32):
    updated = m.log_odds[g] + change
    m.log_odds[g] = ti.math.clamp(updated, s.sensor.log_odds_min, s.sensor.log_odds_max)
    weight = ti.min(ti.cast(m.depth_weight[g], ti.i32) + s.sensor.weight_increment, s.sensor.weight_max)
    m.depth_weight[g] = ti.cast(weight, ti.u8)


# --- block bookkeeping ---------------------------------------------------------------------------


@ti.func
def clamp_block(m: ti.template(), b: ti.math.ivec3) -> ti.math.ivec3:
    return ti.math.clamp(b, 0, ti.Vector([m.grid_blocks[0], m.grid_blocks[1], m.grid_blocks[2]]) - 1)


@ti.func
def activate_block(m: ti.template(), b: ti.math.ivec3):
    # int() on each index: Taichi 1.7 warns about any vector index here, even an i32 one.
    ti.activate(m.blocks, [int(b[0]), int(b[1]), int(b[2])])


@ti.func
def initialise_block(m: ti.template(), b: ti.math.ivec3):
    """Values of a freshly activated block that are not zero (the allocator hands out zeroed memory)."""
    base = b * m.block_size
    for i, j, k in ti.ndrange(m.block_size, m.block_size, m.block_size):
        m.completion_stamp[base + ti.Vector([i, j, k])] = NEVER_COMPLETED


@ti.func
def ensure_block_active(m: ti.template(), b: ti.math.ivec3) -> ti.i32:
    """Activate block b if needed, with its initial values; 1 if it was new. For kernels of other
    stages that write into unallocated space: call it once per block (not per voxel), before writing."""
    fresh = 0
    if not ti.is_active(m.blocks, b):
        activate_block(m, b)
        initialise_block(m, b)
        fresh = 1
    return fresh


@ti.func
def touch_block(m: ti.template(), b: ti.math.ivec3, stamp: ti.i32):
    """Append b to this frame's touched list once, activating it if new. The plain read first keeps
    the atomic off the hot path: neighbouring rays mostly revisit the same blocks."""
    if m.touched_stamp[b] != stamp:
        previous = ti.atomic_max(m.touched_stamp[b], stamp)
        if previous != stamp:
            slot = ti.atomic_add(m.counters[TOUCHED_BLOCKS], 1)
            fresh = 0
            if not ti.is_active(m.blocks, b):
                activate_block(m, b)
                fresh = 1
                ti.atomic_add(m.counters[NEW_BLOCKS], 1)
            m.touched_list[slot] = ti.Vector([b[0], b[1], b[2], fresh])


@ti.func
def clip_to_grid(m: ti.template(), start: ti.math.vec3, end: ti.math.vec3) -> ti.math.vec2:
    """The parameter range [t0, t1] of start + t (end - start), t in [0, 1], inside the block grid."""
    t0 = 0.0
    t1 = 1.0
    delta = end - start
    for a in ti.static(range(3)):
        size = ti.cast(m.grid_blocks[a], ti.f32)
        if delta[a] == 0.0:
            if start[a] < 0.0 or start[a] >= size:
                t1 = -1.0
        else:
            ta = (0.0 - start[a]) / delta[a]
            tb = (size - start[a]) / delta[a]
            t0 = ti.max(t0, ti.min(ta, tb))
            t1 = ti.min(t1, ti.max(ta, tb))
    return ti.Vector([t0, t1])


@ti.func
def traverse_blocks(m: ti.template(), start: ti.math.vec3, end: ti.math.vec3, stamp: ti.i32):
    """Touch every block the segment passes (Amanatides-Woo on the block grid; both ends inside it)."""
    delta = end - start
    cell = clamp_block(m, ti.cast(ti.floor(start), ti.i32))
    last = clamp_block(m, ti.cast(ti.floor(end), ti.i32))
    step = ti.Vector([0, 0, 0])
    t_next = ti.Vector([_FAR, _FAR, _FAR])
    t_delta = ti.Vector([_FAR, _FAR, _FAR])
    for a in ti.static(range(3)):
        if delta[a] > 0.0:
            step[a] = 1
            t_delta[a] = 1.0 / delta[a]
            t_next[a] = (cell[a] + 1.0 - start[a]) / delta[a]
        elif delta[a] < 0.0:
            step[a] = -1
            t_delta[a] = -1.0 / delta[a]
            t_next[a] = (cell[a] - start[a]) / delta[a]
    # A 6-connected walk from the first to the last cell visits exactly this many cells.
    count = ti.abs(last - cell).sum() + 1
    for _ in range(count):
        touch_block(m, cell, stamp)
        if t_next[0] <= t_next[1] and t_next[0] <= t_next[2]:
            cell[0] += step[0]
            t_next[0] += t_delta[0]
        elif t_next[1] <= t_next[2]:
            cell[1] += step[1]
            t_next[1] += t_delta[1]
        else:
            cell[2] += step[2]
            t_next[2] += t_delta[2]
        cell = clamp_block(m, cell)


# --- the per-frame kernel ----------------------------------------------------------------------

# Slots of the per-frame parameter array (`frame_parameters`): one small f32 array argument instead
# of matrix and vector arguments, whose conversion costs more per launch than the kernel's set-up
# (a mat3 argument took about 0.35 ms per launch on the 2-core VM).
PIXEL_TO_GRID = 0  # 9 values, row-major: (u, v, 1) -> block-grid offset of the ray's point at camera depth 1
CAMERA_IN_GRID = 9  # 3 values: the camera centre in block-grid units
VOXEL_TO_PIXEL = 12  # 9 values, row-major: voxel centre grid index (g + 0.5) -> (u z, v z, z)
VOXEL_TO_PIXEL_OFFSET = 21  # 3 values
Z_START = 24  # rays allocate blocks from this camera depth
MU = 25  # the truncation band
NUM_FRAME_PARAMETERS = 26


def frame_parameters(
    pixel_to_grid: np.ndarray, camera_in_grid: np.ndarray, voxel_to_pixel: np.ndarray, voxel_to_pixel_offset: np.ndarray,
    z_start: float, mu: float,
) -> np.ndarray:
    """The f32 parameter array of `integrate_depth` (slots above)."""
    values = np.empty(NUM_FRAME_PARAMETERS, np.float32)
    values[PIXEL_TO_GRID : PIXEL_TO_GRID + 9] = np.asarray(pixel_to_grid, np.float64).reshape(9)
    values[CAMERA_IN_GRID : CAMERA_IN_GRID + 3] = camera_in_grid
    values[VOXEL_TO_PIXEL : VOXEL_TO_PIXEL + 9] = np.asarray(voxel_to_pixel, np.float64).reshape(9)
    values[VOXEL_TO_PIXEL_OFFSET : VOXEL_TO_PIXEL_OFFSET + 3] = voxel_to_pixel_offset
    values[Z_START], values[MU] = z_start, mu
    return values


@ti.func
def read_mat3(values: ti.template(), first: ti.template()) -> ti.math.mat3:
    return ti.Matrix([[values[first + 3 * row + col] for col in ti.static(range(3))] for row in ti.static(range(3))])


@ti.func
def read_vec3(values: ti.template(), first: ti.template()) -> ti.math.vec3:
    return ti.Vector([values[first + a] for a in ti.static(range(3))])


@ti.func
def touch_short_segment(
    m: ti.template(), start: ti.math.vec3, end: ti.math.vec3, first: ti.math.ivec3, last: ti.math.ivec3,
    crossings: ti.i32, stamp: ti.i32,
):
    """Touch the blocks of a segment (inside the grid) that crosses at most one face per axis, in
    the order traverse_blocks would: by the ray parameter of each crossing, computed as it computes
    it, ties to the lower axis."""
    delta = end - start
    t_cross = ti.Vector([_FAR, _FAR, _FAR])
    for a in ti.static(range(3)):
        if last[a] != first[a]:
            t_cross[a] = (ti.cast(ti.max(first[a], last[a]), ti.f32) - start[a]) / delta[a]
    cell = first
    touch_block(m, cell, stamp)
    for _ in range(crossings):
        if t_cross[0] <= t_cross[1] and t_cross[0] <= t_cross[2]:
            cell[0] = last[0]
            t_cross[0] = _FAR
        elif t_cross[1] <= t_cross[2]:
            cell[1] = last[1]
            t_cross[1] = _FAR
        else:
            cell[2] = last[2]
            t_cross[2] = _FAR
        touch_block(m, cell, stamp)


@ti.func
def touch_blocks_along_ray(
    m: ti.template(), direction: ti.math.vec3, camera_in_grid: ti.math.vec3, z0: ti.f32, z1: ti.f32, stamp: ti.i32
):
    """Touch the blocks of the ray's part between camera depths z0 and z1, clipped to the grid."""
    start = camera_in_grid + z0 * direction
    end = camera_in_grid + z1 * direction
    if inside_grid(m, start) and inside_grid(m, end):
        first = ti.cast(ti.floor(start), ti.i32)
        last = ti.cast(ti.floor(end), ti.i32)
        change = ti.abs(last - first)
        # A surface-band segment (0.3 m against 0.4 m blocks) crosses at most one face per axis: 1 to
        # 3 faces in all (2 or 3 for about 60 % of the rays on sim:0), walked without the general DDA.
        if change.max() <= 1:
            touch_short_segment(m, start, end, first, last, change.sum(), stamp)
        else:
            traverse_blocks(m, start, end, stamp)
    else:
        span = clip_to_grid(m, start, end)
        m.counters[OUT_OF_EXTENT] = 1
        if span[0] < span[1]:
            delta = end - start
            traverse_blocks(m, start + span[0] * delta, start + span[1] * delta, stamp)


@ti.func
def inside_grid(m: ti.template(), point: ti.math.vec3) -> bool:
    inside = True
    for a in ti.static(range(3)):
        if point[a] < 0.0 or point[a] >= m.grid_blocks[a]:
            inside = False
    return inside


@ti.func
def sampled_pixel(index: ti.i32, stride: ti.i32, size: ti.i32) -> ti.i32:
    """Every stride-th pixel, and the last one, so the image border is always sampled."""
    return ti.min(index * stride, size - 1)


@ti.func
def samples(size: ti.i32, stride: ti.i32) -> ti.i32:
    return (size - 1 + stride - 1) // stride + 1


@ti.func
def fuse_voxel_row(
    m: ti.template(), s: ti.template(), depth: ti.template(), height: ti.i32, width: ti.i32, row: ti.math.ivec3,
    fresh: bool, q0: ti.math.vec3, z_step: ti.math.vec3,
):
    """The projective update of the block_size voxels from `row` along z; q0 = (u z, v z, z) of the
    first voxel's centre, stepped incrementally (about 3x faster than projecting each voxel)."""
    q = q0
    for k in range(m.block_size):
        g = ti.Vector([row[0], row[1], row[2] + k])
        if fresh:
            m.completion_stamp[g] = NEVER_COMPLETED
        z = q[2]
        if z > 0.0:
            inverse_z = 1.0 / z
            u = ti.cast(ti.floor(q[0] * inverse_z + 0.5), ti.i32)
            v = ti.cast(ti.floor(q[1] * inverse_z + 0.5), ti.i32)
            if 0 <= u and u < width and 0 <= v and v < height:
                measured = depth[v * width + u]
                if measured > 0.0:
                    fuse_depth_observation(m, s, g, measured, z)
        q += z_step


# Sampled pixels of one image row per loop iteration. Taichi's CPU backend hands out a range-for in
# chunks of at least 512 iterations, so a loop over the 240 sampled rows ran on one thread: a loop
# over runs of a row has enough iterations for every thread, and keeps neighbouring rays (which
# mostly touch the same blocks) together. Free-space rays are long, so one per iteration.
BAND_RAYS_PER_TASK = 8
FREE_RAYS_PER_TASK = 1


@ti.func
def ray_tasks(height: ti.i32, width: ti.i32, stride: ti.i32, rays_per_task: ti.template()) -> ti.i32:
    return samples(height, stride) * ((samples(width, stride) + rays_per_task - 1) // rays_per_task)


@ti.func
def touch_blocks_of_rays(
    m: ti.template(), depth: ti.template(), height: ti.i32, width: ti.i32, frame: ti.template(), task: ti.i32,
    stride: ti.i32, rays_per_task: ti.template(), surface_band: ti.template(), stamp: ti.i32,
):
    """Task `task` of ray_tasks: up to rays_per_task sampled pixels of one sampled row, each
    touching the blocks of its surface band [d - mu, d + mu] (surface_band) or of the free space
    from z_start to d - mu before it."""
    columns = samples(width, stride)
    tasks_per_row = (columns + rays_per_task - 1) // rays_per_task
    v = sampled_pixel(task // tasks_per_row, stride, height)
    first = (task % tasks_per_row) * rays_per_task
    pixel_to_grid = read_mat3(frame, PIXEL_TO_GRID)
    camera_in_grid = read_vec3(frame, CAMERA_IN_GRID)
    z_start = frame[Z_START]
    mu = frame[MU]
    for c in range(first, ti.min(first + rays_per_task, columns)):
        u = sampled_pixel(c, stride, width)
        measured = depth[v * width + u]
        if ti.static(surface_band):
            if measured > 0.0 and measured + mu > z_start:
                direction = pixel_to_grid @ ti.Vector([ti.cast(u, ti.f32), ti.cast(v, ti.f32), 1.0])
                touch_blocks_along_ray(m, direction, camera_in_grid, ti.max(z_start, measured - mu), measured + mu, stamp)
        else:
            if measured > 0.0 and measured - mu > z_start:
                direction = pixel_to_grid @ ti.Vector([ti.cast(u, ti.f32), ti.cast(v, ti.f32), 1.0])
                touch_blocks_along_ray(m, direction, camera_in_grid, z_start, measured - mu, stamp)


@ti.kernel
def integrate_depth(
    m: ti.template(),
    s: ti.template(),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    height: ti.i32,
    width: ti.i32,
    frame: ti.types.ndarray(dtype=ti.f32, ndim=1),
    band_stride: ti.i32,
    free_stride: ti.i32,
    stamp: ti.i32,
    counters_out: ti.types.ndarray(dtype=ti.i32, ndim=1),
    serial: ti.template(),
):
    """One depth frame into the map, in one launch (depth: the processed image, flat, height rows of
    width pixels; frame: the `frame_parameters` array):

    1. Touch the blocks along pixel rays from camera depth z_start to d + mu: the surface band
       [d - mu, d + mu] from every band_stride-th pixel (the first counters[SURFACE_BLOCKS] entries
       of the touched list), the free space before it from every free_stride-th pixel (neighbouring
       rays cross the same free blocks, so fewer rays suffice).
    2. The projective update of every voxel of the touched blocks: nearest pixel floor(u + 0.5).
    3. counters_out = the map's counters (one copy out instead of a field read per counter).

    Top-level loops run one after the other, so each step sees the previous one's blocks; `serial`
    runs them on the calling thread (runtime.serial_loops)."""
    m.counters[TOUCHED_BLOCKS] = 0
    m.counters[NEW_BLOCKS] = 0
    m.counters[OUT_OF_EXTENT] = 0
    ti.loop_config(serialize=serial)
    for task in range(ray_tasks(height, width, band_stride, BAND_RAYS_PER_TASK)):
        touch_blocks_of_rays(m, depth, height, width, frame, task, band_stride, BAND_RAYS_PER_TASK, True, stamp)
    m.counters[SURFACE_BLOCKS] = m.counters[TOUCHED_BLOCKS]
    ti.loop_config(serialize=serial)
    for task in range(ray_tasks(height, width, free_stride, FREE_RAYS_PER_TASK)):
        touch_blocks_of_rays(m, depth, height, width, frame, task, free_stride, FREE_RAYS_PER_TASK, False, stamp)
    size = m.block_size
    ti.loop_config(serialize=serial)
    for n, i, j in ti.ndrange(m.counters[TOUCHED_BLOCKS], size, size):
        voxel_to_pixel = read_mat3(frame, VOXEL_TO_PIXEL)
        offset = read_vec3(frame, VOXEL_TO_PIXEL_OFFSET)
        z_step = ti.Vector([voxel_to_pixel[0, 2], voxel_to_pixel[1, 2], voxel_to_pixel[2, 2]])
        entry = m.touched_list[n]
        row = ti.Vector([entry[0] * size + i, entry[1] * size + j, entry[2] * size])
        q0 = voxel_to_pixel @ (ti.cast(row, ti.f32) + 0.5) + offset
        fuse_voxel_row(m, s, depth, height, width, row, entry[3] == 1, q0, z_step)
    for slot in ti.static(range(NUM_COUNTERS)):
        counters_out[slot] = m.counters[slot]
