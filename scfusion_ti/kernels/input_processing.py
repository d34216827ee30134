"""Input processing: every depth value that is not a usable measurement becomes a hole (0).

Unusable: NaN, +-inf, non-positive, below ``input.depth_min`` or above ``input.depth_max``.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

# The smallest positive float32's bits (a denormal): the lower bound where depth_min is 0.
_SMALLEST_POSITIVE_BITS = 1
# The largest finite float32's bits: the upper bound where depth_max is larger, so inf stays a hole.
_LARGEST_FINITE_BITS = 0x7F7FFFFF
PIXELS_PER_TASK = 64


@ti.kernel
def clean_depth(
    raw: ti.types.ndarray(dtype=ti.f32, ndim=1),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    depth_min: ti.f32,
    depth_max: ti.f32,
    counters: ti.template(),
    valid_slot: ti.template(),
    serial: ti.template(),
):
    """depth = raw where usable, else 0; counters[valid_slot] = number of usable pixels. Both images
    are flat, row after row (H * W): a 2D index cost about 0.2 ms more per 640 x 480 frame.

    Tested on the bits, not with isnan and comparisons of floats: Taichi compiles with fast-math,
    under which NaN tests may be folded away. Positive finite float32 values order as their bit
    patterns read as int32, and every negative value, -0, NaN and inf falls outside the bits of
    [max(depth_min, smallest positive), min(depth_max, largest finite)]: one integer range test, no
    branch (about 30 % faster than the float tests on the 2-core VM)."""
    counters[valid_slot] = 0
    lowest = ti.max(ti.bit_cast(depth_min, ti.i32), _SMALLEST_POSITIVE_BITS)
    highest = ti.min(ti.bit_cast(depth_max, ti.i32), _LARGEST_FINITE_BITS)
    # Runs of PIXELS_PER_TASK pixels per loop iteration, each with a local count: a per-pixel
    # atomic on one counter costs more than the test, and Taichi's CPU backend hands out a range-for
    # in chunks of at least 512 iterations, so a loop over the 480 rows ran on one thread.
    size = raw.shape[0]
    ti.loop_config(serialize=serial)  # on the calling thread (runtime.serial_loops)
    for task in range((size + PIXELS_PER_TASK - 1) // PIXELS_PER_TASK):
        first = task * PIXELS_PER_TASK
        run_valid = 0
        for i in range(first, ti.min(first + PIXELS_PER_TASK, size)):
            bits = ti.bit_cast(raw[i], ti.i32)
            usable = (bits >= lowest) & (bits <= highest)
            depth[i] = ti.bit_cast(ti.select(usable, bits, 0), ti.f32)
            run_valid += ti.cast(usable, ti.i32)
        counters[valid_slot] += run_valid
