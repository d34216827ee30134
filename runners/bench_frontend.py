"""`scfusion bench frontend SOURCE`: our input processing + mapping per frame against Open3D's
VoxelBlockGrid TSDF integration, interleaved frame by frame (the benchmark itself:
scfusion_ti/bench/frontend.py). Taichi's thread count is fixed per process, so `--threads 1` is a
separate invocation.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from runners.options import ConfigFile, Every, SetOverrides, UpAxis
from scfusion_ti.bench.frontend import (
    AIM_RATIO,
    EXPECTED_SIZE,
    MIN_FRAMES,
    OPEN3D_BLOCK_RESOLUTION,
    OPEN3D_DEPTH_MAX,
    OPEN3D_TRUNC_VOXELS,
    OPEN3D_VOXEL,
    TARGET_BYTES_PER_VOXEL,
    TARGET_HZ,
    TARGET_RATIO,
    FrontendResult,
    compare,
    import_systems,
    median,
    p95,
    preload_frames,
)
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.sensor.frame import Frame


def _verdict(ok: bool) -> str:
    return "[green]met[/green]" if ok else "[red]missed[/red]"


def report(console: Console, result: FrontendResult) -> None:
    """The per-frame table, then the ratio, rate and memory against their targets."""
    samples = result.samples
    ours, theirs = median(samples.ours), median(samples.open3d)
    table = Table(title="Per frame, ms (ti.sync included)", title_justify="left")
    for name in ("", "median", "mean", "p95", "Hz (median)", "blocks/frame", "blocks"):
        table.add_column(name, justify="left" if not name else "right")
    table.add_row("ours: input + mapping", f"{ours:.2f}", f"{np.mean(samples.ours):.2f}",
                  f"{p95(samples.ours):.2f}", f"{1000 / ours:.1f}",
                  f"{median(samples.ours_blocks_per_frame):.0f}", str(result.ours_blocks))
    table.add_row("  input processing", f"{median(samples.input_processing):.2f}", "", "", "", "", "")
    table.add_row("  mapping", f"{median(samples.mapping):.2f}", "", "", "", "", "")
    table.add_row("Open3D TSDF", f"{theirs:.2f}", f"{np.mean(samples.open3d):.2f}",
                  f"{p95(samples.open3d):.2f}", f"{1000 / theirs:.1f}",
                  f"{median(samples.open3d_blocks_per_frame):.0f}", str(result.open3d_blocks))
    console.print(table)
    console.print("blocks/frame: blocks updated per frame (ours: the surface band and the free space the rays "
                  "cross; Open3D: the truncation band only); blocks: allocated at the end")
    ratio, bytes_per_voxel = result.ratio, result.bytes_per_voxel
    console.print(f"ratio ours / Open3D (medians): {ratio:.2f}  target <= {TARGET_RATIO:g} {_verdict(ratio <= TARGET_RATIO)}, "
                  f"aim <= {AIM_RATIO:g} {_verdict(ratio <= AIM_RATIO)}")
    console.print(f"ours at {result.ours_hz:.1f} Hz: target >= {TARGET_HZ:g} Hz {_verdict(result.ours_hz >= TARGET_HZ)}")
    console.print(f"map memory: {bytes_per_voxel:.2f} bytes per allocated voxel (measured, Taichi's pool included), "
                  f"{result.map_mib:.1f} MiB for {result.ours_blocks} blocks; target <= {TARGET_BYTES_PER_VOXEL:g} "
                  f"{_verdict(bytes_per_voxel <= TARGET_BYTES_PER_VOXEL)}")


def frontend(
    source: str = typer.Argument("sim:0", help="A recorded folder or sim:SEED (640x480, at least 100 frames)."),
    frames: int = typer.Option(150, "--frames", min=2, help="Frames to preload and integrate."),
    every: int = Every,
    up: Optional[str] = UpAxis,
    threads: int = typer.Option(0, "--threads", min=0, help="Taichi CPU threads (0: all cores)."),
    open3d_threads: Optional[int] = typer.Option(
        None, "--open3d-threads", min=0, help="Open3D's OpenMP threads (default: as --threads; 0: all cores)."
    ),
    trunc_voxels: float = typer.Option(
        OPEN3D_TRUNC_VOXELS, "--open3d-trunc-voxels", min=0.5, help="Open3D's truncation in voxels (its default 8)."
    ),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Time our front-end against Open3D's TSDF integration, interleaved per frame.

    Prints both medians, their ratio, frames per second, active blocks and our measured map memory.

    Examples:

      scfusion bench frontend sim:0 --frames 150

      scfusion bench frontend sim:0 --frames 150 --threads 1
    """
    config = resolve_config(config_file, overrides, "pipeline.completion=false", f"pipeline.taichi_threads={threads}")
    o3d = import_systems(threads if open3d_threads is None else open3d_threads)
    console = Console(highlight=False, soft_wrap=True)
    loaded, reader = preload_frames(source, frames, every, up)
    _describe(console, source, loaded, threads, open3d_threads, trunc_voxels, o3d.__version__)
    report(console, compare(config, loaded, reader, threads, o3d, trunc_voxels))


def _describe(console: Console, source: str, loaded: list[Frame], threads: int, open3d_threads: Optional[int],
              trunc_voxels: float, open3d_version: str) -> None:
    size = (loaded[0].width, loaded[0].height)
    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    console.print(f"bench frontend {source}: {len(loaded)} frames of {size[0]}x{size[1]} preloaded; "
                  f"{os.cpu_count()} CPUs, load average {load}")
    o3d_threads = threads if open3d_threads is None else open3d_threads
    console.print(f"ours: Taichi cpu, {threads or 'all'} threads, carving free space; Open3D {open3d_version} "
                  f"VoxelBlockGrid: {OPEN3D_VOXEL} m voxels, blocks of {OPEN3D_BLOCK_RESOLUTION}^3, depth max "
                  f"{OPEN3D_DEPTH_MAX:g} m, truncation {trunc_voxels:g} voxels, CPU, {o3d_threads or 'all'} threads")
    if size != EXPECTED_SIZE or len(loaded) < MIN_FRAMES:
        console.print(f"[yellow]note: the targets are for at least {MIN_FRAMES} frames of "
                      f"{EXPECTED_SIZE[0]}x{EXPECTED_SIZE[1]}[/yellow]")


def register(bench_app: typer.Typer) -> None:
    bench_app.command("frontend")(frontend)
