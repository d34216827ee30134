"""Does a Taichi kernel hold Python's GIL while it runs? A Python thread ticks every 1 ms while the
main thread runs one long CPU kernel; if the GIL were released, the thread would tick throughout.

    .venv/bin/python docs/demos/taichi_holds_the_gil.py

Taichi 1.7.4 on the 2-core VM (2026-12-17): "kernel 1306 ms; the thread ticked 1 times during it;
longest gap 1306 ms": the GIL is held for the whole kernel. That is why `scfusion profile` decodes
frames before its live runs (a playback thread decoding PNGs waits for every kernel of the front-end).
"""

import threading
import time

import taichi as ti

ti.init(arch=ti.cpu, cpu_max_num_threads=1, offline_cache=False, log_level=ti.WARN)
values = ti.field(ti.f32, shape=200_000)


@ti.kernel
def heavy():
    for i in values:
        total = 0.0
        for k in range(100):
            total += ti.sin(i * 0.001 + k)
        values[i] = total


heavy()  # compile first
ti.sync()
ticks: list[float] = []
stop = threading.Event()


def tick() -> None:
    while not stop.is_set():
        ticks.append(time.perf_counter())
        time.sleep(0.001)


thread = threading.Thread(target=tick)
thread.start()
time.sleep(0.05)
start = time.perf_counter()
heavy()
ti.sync()
end = time.perf_counter()
time.sleep(0.05)
stop.set()
thread.join()
during = sum(start < t < end for t in ticks)
gap = max(b - a for a, b in zip(ticks, ticks[1:]))
print(f"kernel {1000 * (end - start):.0f} ms; the thread ticked {during} times during it; longest gap {1000 * gap:.0f} ms")
