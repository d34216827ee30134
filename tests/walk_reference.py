"""A Taichi kernel for tests/test_mapping_units.py: the surface band's blocks found by the general
block walk alone. In a module of its own because Taichi reads a kernel's annotations as types, which
the test module's `from __future__ import annotations` would turn into strings."""

import taichi as ti

from scfusion_ti.kernels import mapping


@ti.kernel
def band_blocks_by_the_general_walk(
    m: ti.template(), depth: ti.types.ndarray(dtype=ti.f32, ndim=2), frame: ti.types.ndarray(dtype=ti.f32, ndim=1),
    stride: ti.i32, stamp: ti.i32,
):
    """The surface band's blocks of every stride-th pixel, each segment walked by traverse_blocks
    (the general Amanatides-Woo walk) only."""
    m.counters[mapping.TOUCHED_BLOCKS] = 0
    for r, c in ti.ndrange(mapping.samples(depth.shape[0], stride), mapping.samples(depth.shape[1], stride)):
        v = mapping.sampled_pixel(r, stride, depth.shape[0])
        u = mapping.sampled_pixel(c, stride, depth.shape[1])
        d = depth[v, u]
        z_start = frame[mapping.Z_START]
        mu = frame[mapping.MU]
        if d > 0.0 and d + mu > z_start:
            direction = mapping.read_mat3(frame, mapping.PIXEL_TO_GRID) @ ti.Vector([ti.cast(u, ti.f32), ti.cast(v, ti.f32), 1.0])
            camera = mapping.read_vec3(frame, mapping.CAMERA_IN_GRID)
            mapping.traverse_blocks(m, camera + ti.max(z_start, d - mu) * direction, camera + (d + mu) * direction, stamp)
