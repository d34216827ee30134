"""Input processing: every depth value that is not a usable measurement becomes a hole (0).

Unusable: NaN, +-inf, non-positive, below ``input.depth_min`` or above ``input.depth_max``.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

# Exponent bits of an IEEE float32; all ones means inf or NaN. Tested on the bits, not with
# isnan/comparisons, because Taichi compiles with fast-math, under which NaN tests may be folded away.
_F32_EXPONENT_MASK = 0x7F800000


@ti.func
def is_finite_f32(value: ti.f32) -> bool:
    return (ti.bit_cast(value, ti.i32) & _F32_EXPONENT_MASK) != _F32_EXPONENT_MASK


@ti.kernel
def clean_depth(
    raw: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth_min: ti.f32,
    depth_max: ti.f32,
    counters: ti.template(),
    valid_slot: ti.template(),
):
    """depth = raw where usable, else 0; counters[valid_slot] = number of usable pixels."""
    counters[valid_slot] = 0
    # One row per task with a local count: a per-pixel atomic on one counter costs more than the test.
    for v in range(raw.shape[0]):
        row_valid = 0
        for u in range(raw.shape[1]):
            value = raw[v, u]
            cleaned = 0.0
            if is_finite_f32(value) and value >= depth_min and value <= depth_max and value > 0.0:
                cleaned = value
                row_valid += 1
            depth[v, u] = cleaned
        counters[valid_slot] += row_valid
