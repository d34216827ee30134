"""Bounds on what a flag or a config value can ask of the machine (threads, processes, queued frames,
trajectory frames, sub-map voxels), so that an out-of-bound value is a one-line error before any work
instead of, say, 30,000 threads and a machine that cannot fork (issue 32).

- threads and worker processes: at most the machine's CPU count (`os.cpu_count()`); 2 is always
  accepted, so the defaults (2 runs in parallel, 2 torch threads) also start on a one-CPU machine.
  More threads than cores never runs faster; far more can exhaust the machine's process limit.
- frames a trajectory is planned and rendered for: at most `MAX_TRAJECTORY_FRAMES` (over 9 hours at
  30 Hz); reading "at most N frames" from a recording (`--frames` of run, inspect) needs no bound.
- rendered images: at most `MAX_IMAGE_SIDE` pixels wide or high.
- queues and sizes: the config's fields (scfusion_ti/config.py) carry the stated caps below.

The map's own voxel count is checked against the free memory where the map is made
(mapping/memory.py `map_size_problem`).
"""

from __future__ import annotations

import os

from scfusion_ti.errors import UserError

ALWAYS_ALLOWED_PARALLEL = 2
MAX_TRAJECTORY_FRAMES = 1_000_000  # 9.3 hours at 30 Hz; a pose costs 128 bytes, a rendered frame far more
MAX_INPUT_QUEUE_FRAMES = 256  # pipeline.input_queue_size: decoded frames held by playback (~2 MB each at 640x480)
MAX_DUE_QUEUE = 4096  # submap.queue_size: due sub-maps waiting for completion
MAX_SUBMAP_SIZE = 256  # submap.size: a (2, S, S, S) float32 network input is 134 MB at 256
MAX_BLOCK_SIZE = 32  # map.block_size: voxels per block side (32^3 voxels allocated at once)
MAX_IMAGE_SIDE = 8192  # a rendered depth image's width or height (the simulator's, profile's --size)


def cpu_count() -> int:
    """The machine's CPUs (what Taichi's and torch's "all cores" use)."""
    return os.cpu_count() or 1


def parallel_cap() -> int:
    """The most threads or worker processes one flag or config value may ask for."""
    return max(cpu_count(), ALWAYS_ALLOWED_PARALLEL)


def parallel_problem(value: int, *, zero_means: str | None = None) -> str | None:
    """Why `value` threads or processes cannot be asked for here, or None. zero_means: what 0
    stands for where 0 is allowed (e.g. "all cores"); None: at least 1."""
    low = 0 if zero_means is not None else 1
    cap = parallel_cap()
    if value < low:
        return f"must be at least {low} (got {value})"
    if value > cap:
        zero = f"; 0: {zero_means}" if zero_means is not None else ""
        return f"must be at most {cap}, the CPUs of this machine{zero} (got {value})"
    return None


def check_threads(value: int, flag: str, zero_means: str | None = "the library's default") -> int:
    """`value` threads for `flag`, or a one-line UserError naming the flag."""
    problem = parallel_problem(value, zero_means=zero_means)
    if problem:
        raise UserError(f"{flag} {problem}")
    return value


def check_workers(value: int, flag: str = "--workers") -> int:
    """`value` worker processes (or parallel runs) for `flag`, or a one-line UserError."""
    problem = parallel_problem(value)
    if problem:
        raise UserError(f"{flag} {problem}")
    return value


def check_image_size(width: int, height: int, flag: str = "--width and --height") -> tuple[int, int]:
    """A rendered image of width x height pixels, or a one-line UserError naming `flag`."""
    if max(width, height) > MAX_IMAGE_SIDE:
        raise UserError(f"{flag} must be at most {MAX_IMAGE_SIDE} pixels (got {width}x{height})")
    return width, height


def trajectory_frames_problem(frames: int | None) -> str | None:
    """Why a trajectory of `frames` frames is not planned, or None (None frames: the full scan)."""
    if frames is None:
        return None
    if frames < 1:
        return f"must be at least 1 (got {frames})"
    if frames > MAX_TRAJECTORY_FRAMES:
        return f"must be at most {MAX_TRAJECTORY_FRAMES:,} (got {frames:,})"
    return None


def check_trajectory_frames(frames: int | None, flag: str = "--frames") -> int | None:
    """`frames` of a planned trajectory, or a one-line UserError naming `flag`."""
    problem = trajectory_frames_problem(frames)
    if problem:
        raise UserError(f"{flag} {problem}")
    return frames
