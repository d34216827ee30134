"""Where a front-end frame's time goes, kernel task by kernel task: our depth integrator alone on
preloaded frames of a source, with Taichi's kernel profiler on, on 1 or more CPU threads.

    .venv/bin/python docs/demos/frontend_kernel_profile.py [SOURCE] [THREADS] [FRAMES]
    .venv/bin/python docs/demos/frontend_kernel_profile.py sim:0 1 60

The profiler times each offloaded task of a kernel; `integrate_depth`'s top-level loops become
tasks 1 (surface-band allocation), 3 (free-space allocation) and 5 (the projective update), the
even ones its serial statements, and `clean_depth`'s task 1 the input processing. The profiler adds
its own overhead and serialises nothing, but read its thread scaling with care: its totals on 2
threads came out close to 1 thread's while `scfusion speed frontend` measured 1.4-1.6x.
"""

import sys

import numpy as np

from scfusion_ti import runtime
from scfusion_ti.cli_support import reader_options, resolve_config
from scfusion_ti.sensor.registry import open_source

PHASES = {
    ("clean_depth", 1): "input processing (clean_depth)",
    ("integrate_depth", 1): "surface-band allocation",
    ("integrate_depth", 3): "free-space allocation",
    ("integrate_depth", 5): "projective update",
}


def main(source: str = "sim:0", threads: int = 1, frames: int = 60) -> None:
    import sim_sensor.source

    sim_sensor.source.register()
    config = resolve_config(None, None, "pipeline.completion=false")
    reader = open_source(source, reader_options(None, 1, frames, None, None))
    loaded = list(reader)
    loaded = (loaded * (-(-frames // len(loaded))))[:frames]  # a short recording, cyclically
    import taichi as ti

    runtime.init_taichi("cpu", threads, kernel_profiler=True)
    from scfusion_ti.mapping import DepthIntegrator, OccupancyMap

    occupancy_map = OccupancyMap.around_camera(config.map, loaded[0].pose, reader.world_to_map)
    integrator = DepthIntegrator(config.input, config.sensor_model)
    for frame in loaded[:5]:  # compiles, and the first allocations
        integrator.integrate(occupancy_map, frame.depth, frame.intrinsics, frame.pose)
    ti.profiler.clear_kernel_profiler_info()
    for frame in loaded[5:]:
        integrator.integrate(occupancy_map, frame.depth, frame.intrinsics, frame.pose)
    profiler = ti.profiler.kernel_profiler.get_default_kernel_profiler()
    profiler._update_records()  # Taichi 1.7 keeps the per-launch records here
    records = [(record.name, record.kernel_time) for record in profiler._traced_records]
    print(f"{source}: {len(loaded) - 5} frames, Taichi cpu, {threads} thread(s); ms per frame")
    print(f"{'phase':<34}{'min':>8}{'median':>9}{'mean':>9}")
    medians = []
    for (kernel, task), name in PHASES.items():
        times = [ms for record, ms in records if record.startswith(f"{kernel}_c") and f"_kernel_{task}_" in record]
        if times:
            medians.append(float(np.median(times)))
            print(f"{name:<34}{min(times):8.2f}{np.median(times):9.2f}{np.mean(times):9.2f}")
    print(f"{'sum of the medians':<34}{'':>8}{sum(medians):9.2f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "sim:0", int(sys.argv[2]) if len(sys.argv) > 2 else 1,
         int(sys.argv[3]) if len(sys.argv) > 3 else 60)
