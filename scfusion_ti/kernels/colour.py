"""Colour kernels: the running mean of the RGB seen at each voxel near the measured surface.
Block-wise copies of the colour layer between the map and numpy, listing and clearing its blocks:
kernels/blocks.py, the same kernels as the map's.

The colour layer is its own `pointer` SNode over the same block grid (``m.colour_blocks``, with
``m.colour`` a vec3 f32 mean in 0..255 and ``m.colour_weight`` f32 per voxel), so a run without
colour allocates none of it; a colour block is allocated by the first write into it. Only the
surface band's blocks of this frame's touched list (kernels/mapping.py, counters[SURFACE_BLOCKS])
are updated, so colour blocks are always a subset of the map's allocated blocks.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

from scfusion_ti.kernels.mapping import SURFACE_BLOCKS


@ti.func
def nearest_pixel(q: ti.math.vec3, width: ti.i32, height: ti.i32) -> ti.math.ivec3:
    """(u, v, inside) of the pixel nearest the projection (u z, v z, z); inside 0 behind the camera
    or outside the image."""
    u, v, inside = -1, -1, 0
    if q[2] > 0.0:
        u = ti.cast(ti.floor(q[0] / q[2] + 0.5), ti.i32)
        v = ti.cast(ti.floor(q[1] / q[2] + 0.5), ti.i32)
        if 0 <= u and u < width and 0 <= v and v < height:
            inside = 1
    return ti.Vector([u, v, inside])


@ti.kernel
def integrate_colour(
    m: ti.template(),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    height: ti.i32,
    width: ti.i32,
    rgb: ti.types.ndarray(dtype=ti.u8, ndim=3),
    voxel_to_pixel: ti.math.mat3,
    voxel_to_pixel_offset: ti.math.vec3,
    voxel_to_colour: ti.math.mat3,
    voxel_to_colour_offset: ti.math.vec3,
    band: ti.f32,
    max_weight: ti.f32,
    serial: ti.template(),
):
    """For every voxel of this frame's surface-band blocks (the band is mu, wider than `band`)
    whose centre lies within `band` metres of the depth measured along its pixel (voxel_to_pixel maps
    a voxel centre's grid index g + 0.5 to (u z, v z, z) in the depth camera; voxel_to_colour
    likewise in the colour camera), fold the colour pixel it projects to into its running mean; the
    weight stops at max_weight, so later views keep a share of 1 / max_weight (changing light is
    followed). One task per row of voxels along z, both projections stepped incrementally."""
    colour_height, colour_width = rgb.shape[0], rgb.shape[1]
    size = m.block_size
    depth_step = ti.Vector([voxel_to_pixel[0, 2], voxel_to_pixel[1, 2], voxel_to_pixel[2, 2]])
    colour_step = ti.Vector([voxel_to_colour[0, 2], voxel_to_colour[1, 2], voxel_to_colour[2, 2]])
    ti.loop_config(serialize=serial)  # on the calling thread (runtime.serial_loops)
    for n, i, j in ti.ndrange(m.counters[SURFACE_BLOCKS], size, size):
        entry = m.touched_list[n]
        row = ti.Vector([entry[0] * size + i, entry[1] * size + j, entry[2] * size])
        centre = ti.cast(row, ti.f32) + 0.5
        q = voxel_to_pixel @ centre + voxel_to_pixel_offset
        qc = voxel_to_colour @ centre + voxel_to_colour_offset
        for k in range(size):
            pixel = nearest_pixel(q, width, height)
            if pixel[2] == 1:
                measured = depth[pixel[1] * width + pixel[0]]
                if measured > 0.0 and ti.abs(measured - q[2]) <= band:
                    c = nearest_pixel(qc, colour_width, colour_height)
                    if c[2] == 1:
                        g = ti.Vector([row[0], row[1], row[2] + k])
                        seen = ti.Vector([ti.cast(rgb[c[1], c[0], channel], ti.f32) for channel in ti.static(range(3))])
                        weight = ti.min(m.colour_weight[g] + 1.0, max_weight)
                        m.colour[g] += (seen - m.colour[g]) / weight
                        m.colour_weight[g] = weight
            q += depth_step
            qc += colour_step
