"""What a Taichi parallel loop's hand-off to the thread pool costs on this machine: an empty-ish kernel
of four top-level loops, launched 2,000 times, with its loops handed to the pool and with them run on
the calling thread (`ti.loop_config(serialize=True)`); then the same while another process spins on
sched_yield (a second vCPU kept awake), docs/RESULTS.md "A core lost to OpenBLAS".

    .venv/bin/python docs/demos/taichi_handoff.py [THREADS]

Run it with nothing else running: the point is what an idle second core costs.
"""

import statistics
import subprocess
import sys
import time

import taichi as ti

SPINNER = "import os\nwhile True:\n    os.sched_yield()\n"


@ti.kernel
def four_loops(values: ti.types.ndarray(dtype=ti.f32, ndim=1), serial: ti.template()):
    for offset in ti.static(range(4)):
        ti.loop_config(serialize=serial)
        for i in range(5000):
            values[i + 5000 * offset] += 1.0


def median_us(values: ti.Ndarray, serial: bool, launches: int = 2000) -> float:
    four_loops(values, serial)
    ti.sync()
    times = []
    for _ in range(launches):
        start = time.perf_counter()
        four_loops(values, serial)
        ti.sync()
        times.append((time.perf_counter() - start) * 1e6)
    return statistics.median(times)


def main(threads: int = 1) -> None:
    ti.init(arch=ti.cpu, cpu_max_num_threads=threads, log_level=ti.ERROR)
    values = ti.ndarray(ti.f32, 20000)
    print(f"four loops of 5,000 additions, {threads} Taichi thread(s); median of 2,000 launches, microseconds")
    for label, spin in (("other core idle", False), ("a process spinning beside it", True)):
        spinner = subprocess.Popen([sys.executable, "-c", SPINNER]) if spin else None
        try:
            time.sleep(0.3)
            pooled, serial = median_us(values, False), median_us(values, True)
        finally:
            if spinner is not None:
                spinner.kill()
                spinner.wait()
        print(f"{label:<30} handed to the pool {pooled:7.1f}   on the calling thread {serial:7.1f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
