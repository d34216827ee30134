"""What this machine's cores give a compute-bound Taichi kernel, as the reference for our
front-end's thread speed-up: `python -m scfusion_ti.bench.thread_reference THREADS` prints the
median milliseconds of a kernel of independent square-root chains (no memory traffic, no atomics,
enough iterations for every thread) on that many Taichi CPU threads. Taichi's thread count is fixed
per process, so the suite runs one process per count; on a VM whose vCPUs the host oversubscribes
this speed-up falls short of the thread count, and our front-end cannot do better than it.
"""

# No `from __future__ import annotations`: Taichi reads the kernel's annotations as types.

import statistics
import sys
import time

import taichi as ti

from scfusion_ti import runtime

CHAINS = 8192  # loop iterations: many chunks of Taichi's at least 512 for every thread
CHAIN_LENGTH = 2000
REPEATS = 9


def median_ms(threads: int) -> float:
    """The kernel's median wall time over REPEATS runs, in ms, on `threads` Taichi CPU threads."""
    runtime.init_taichi("cpu", threads)
    out = ti.field(ti.f32, shape=CHAINS)

    @ti.kernel
    def chains(length: ti.i32):
        for i in range(CHAINS):
            x = ti.cast(i, ti.f32) * 1e-4
            for _ in range(length):
                x = ti.sqrt(x * 0.999 + 0.001)
            out[i] = x

    chains(8)  # compiles
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        chains(CHAIN_LENGTH)
        ti.sync()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


if __name__ == "__main__":
    print(f"{median_ms(int(sys.argv[1])):.3f}")
