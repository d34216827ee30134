"""The one place that calls `ti.init`.

Taichi compiles each kernel once per process; the offline cache (on by default) keeps
compiled kernels on disk so later processes start quickly.
"""

from __future__ import annotations

import os
from pathlib import Path

import taichi as ti

from scfusion_ti.errors import UserError
from scfusion_ti.limits import parallel_problem

_ARCHES = {"cpu": ti.cpu, "cuda": ti.cuda}
_current: tuple[str, int, bool] | None = None


def default_cache_dir() -> Path:
    return Path(os.environ.get("TI_OFFLINE_CACHE_FILE_PATH", Path.home() / ".cache" / "scfusion_ti" / "taichi"))


def init_taichi(arch: str = "cpu", threads: int = 0, kernel_profiler: bool = False) -> None:
    """Initialise Taichi once per process; a second call with the same settings does nothing.

    threads: CPU threads for Taichi's parallel loops (0: all cores). kernel_profiler: Taichi times
    every kernel task (ti.profiler; docs/demos/frontend_kernel_profile.py), at some cost.
    """
    global _current
    if arch not in _ARCHES:
        raise UserError(f"pipeline.arch: unknown Taichi arch '{arch}' (expected cpu or cuda)")
    problem = parallel_problem(int(threads), zero_means="all cores")  # the config checks it too; code may not
    if problem:
        raise UserError(f"pipeline.taichi_threads {problem}")
    wanted = (arch, threads, kernel_profiler)
    if _current == wanted:
        return
    if _current is not None:
        ti.reset()
    options: dict = dict(
        arch=_ARCHES[arch],
        offline_cache=True,
        log_level=ti.WARN,
        default_fp=ti.f32,
        default_ip=ti.i32,
        kernel_profiler=kernel_profiler,
    )
    if "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:  # Taichi reads the variable itself, and warns
        options["offline_cache_file_path"] = str(default_cache_dir())  # when an argument overrides it
    if arch == "cpu" and threads > 0:
        options["cpu_max_num_threads"] = threads
    ti.init(**options)
    if arch == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise UserError("pipeline.arch: cuda was asked for but Taichi found no CUDA device")
    _current = wanted


def current_arch() -> str | None:
    return None if _current is None else _current[0]


def serial_loops() -> bool:
    """True where Taichi runs on one CPU thread: then the front-end's kernels run their loops on the
    calling thread (`ti.loop_config(serialize=True)`) instead of handing each to the pool's one thread
    and sleeping until it is done; on a VM, waking an idle vCPU for each hand-off cost more than the
    loop's work on small frames (docs/RESULTS.md, "A core lost to OpenBLAS")."""
    return _current is not None and _current[0] == "cpu" and _current[1] == 1
