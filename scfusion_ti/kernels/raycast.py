"""Ray-cast render of the map (for pictures): per pixel, the camera depth and label of the first
occupied voxel (depth weight >= min_weight, at least 1, and log-odds > 0) below voxel layer
y_limit along its ray, the depth refined to the zero crossing of the interpolated log-odds.
min_weight 2 shows only what depth observed; y_limit below the ceiling opens a room to a view from
above.

Rays march in half-voxel steps through allocated blocks and jump over unallocated ones.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

NO_HIT_LABEL = -1
_FAR = 1e30


@ti.func
def _grid_range(m: ti.template(), origin: ti.math.vec3, direction: ti.math.vec3, near: ti.f32, far: ti.f32):
    """[z0, z1] within [near, far] where origin + z direction lies inside the voxel grid."""
    z0 = near
    z1 = far
    for a in ti.static(range(3)):
        size = ti.cast(m.shape[a], ti.f32)
        if direction[a] == 0.0:
            if origin[a] < 0.0 or origin[a] >= size:
                z1 = -1.0
        else:
            za = (0.0 - origin[a]) / direction[a]
            zb = (size - origin[a]) / direction[a]
            z0 = ti.max(z0, ti.min(za, zb))
            z1 = ti.min(z1, ti.max(za, zb))
    return z0, z1


@ti.func
def _block_exit(m: ti.template(), origin: ti.math.vec3, direction: ti.math.vec3, b: ti.math.ivec3) -> ti.f32:
    """The camera depth at which the ray leaves block b."""
    exit_z = _FAR
    for a in ti.static(range(3)):
        if direction[a] > 0.0:
            exit_z = ti.min(exit_z, ((b[a] + 1) * m.block_size - origin[a]) / direction[a])
        elif direction[a] < 0.0:
            exit_z = ti.min(exit_z, (b[a] * m.block_size - origin[a]) / direction[a])
    return exit_z


@ti.func
def _trilinear_log_odds(m: ti.template(), point: ti.math.vec3) -> ti.f32:
    """Log-odds interpolated between voxel centres (unallocated and unknown voxels count as 0)."""
    shifted = point - 0.5
    base = ti.cast(ti.floor(shifted), ti.i32)
    fraction = shifted - base
    top = ti.Vector([m.shape[0], m.shape[1], m.shape[2]]) - 1
    value = 0.0
    for dx, dy, dz in ti.static(ti.ndrange(2, 2, 2)):
        corner = ti.math.clamp(base + ti.Vector([dx, dy, dz]), 0, top)
        weight = (fraction[0] if dx else 1.0 - fraction[0]) * (fraction[1] if dy else 1.0 - fraction[1])
        weight *= fraction[2] if dz else 1.0 - fraction[2]
        value += weight * m.log_odds[corner]
    return value


@ti.func
def _zero_crossing(m: ti.template(), origin: ti.math.vec3, direction: ti.math.vec3, z: ti.f32, step: ti.f32) -> ti.f32:
    """Refine a hit at depth z (the first sample in an occupied voxel) to where the interpolated
    log-odds crosses 0, which the sensor model puts at the measured surface. Rays at grazing angles
    reach the occupied voxel's corner well before the surface; looking a few voxels on finds it."""
    surface = z
    before = z - step
    value_before = _trilinear_log_odds(m, origin + before * direction)
    here = z
    for _ in range(8):
        value_here = _trilinear_log_odds(m, origin + here * direction)
        if value_here > 0.0:
            surface = here
            if value_before < 0.0:
                surface = before + (here - before) * value_before / (value_before - value_here)
            break
        before = here
        value_before = value_here
        here += step
    return surface


@ti.kernel
def render_first_occupied(
    m: ti.template(),
    depth_out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    label_out: ti.types.ndarray(dtype=ti.i32, ndim=2),
    pixel_to_voxels: ti.math.mat3,
    camera_in_voxels: ti.math.vec3,
    near: ti.f32,
    far: ti.f32,
    naive: ti.i32,
    min_weight: ti.i32,
    y_limit: ti.i32,
):
    """pixel_to_voxels maps (u, v, 1) to the voxel-grid offset of the ray's point at camera depth 1;
    camera_in_voxels is the camera centre in voxel-grid units. No hit: depth 0, label -1."""
    for v, u in depth_out:
        direction = pixel_to_voxels @ ti.Vector([ti.cast(u, ti.f32), ti.cast(v, ti.f32), 1.0])
        step = 0.5 / direction.norm()
        hit_depth = 0.0
        hit_label = NO_HIT_LABEL
        z, z_end = _grid_range(m, camera_in_voxels, direction, near, far)
        while z <= z_end:
            point = camera_in_voxels + z * direction
            g = ti.math.clamp(ti.cast(ti.floor(point), ti.i32), 0, ti.Vector([m.shape[0], m.shape[1], m.shape[2]]) - 1)
            b = g // m.block_size
            if not ti.is_active(m.blocks, b):
                z = ti.max(z + step * 0.01, _block_exit(m, camera_in_voxels, direction, b) + step * 0.01)
            elif m.depth_weight[g] >= min_weight and m.log_odds[g] > 0.0 and g[1] < y_limit:
                hit_depth = _zero_crossing(m, camera_in_voxels, direction, z, step)
                hit_label = ti.cast(m.label[g], ti.i32)
                if naive != 0:
                    hit_label = ti.cast(m.naive_label[g], ti.i32)
                break
            else:
                z += step
        depth_out[v, u] = hit_depth
        label_out[v, u] = hit_label
