"""`scfusion bench frontend SOURCE`: our input processing + mapping per frame against Open3D's
VoxelBlockGrid TSDF integration, on the same frames, in the same process, interleaved frame by
frame (frames preloaded, so reading files does not count). The ratio is what to compare across
machines and loads; the absolute rates are for this machine only.

Open3D is the optional `bench` extra; nothing else imports it. Taichi's thread count is fixed per
process, so `--threads 1` is a separate invocation.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from runners.options import ConfigFile, Every, SetOverrides, UpAxis, reader_options, resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame

# Taichi loads only when the benchmark runs: the CLI imports every command at start-up.
if TYPE_CHECKING:
    from scfusion_ti.pipeline import SCFusion

OPEN3D_HINT = (
    "open3d is not installed (the optional bench extra): "
    ".venv/bin/pip install -c constraints.txt -e '.[bench]' (its import needs Debian's libusb-1.0-0: "
    "apt-get install -y libusb-1.0-0)"
)
# Open3D's settings named by the front-end issue; the truncation is Open3D's default.
OPEN3D_VOXEL = 0.05
OPEN3D_BLOCK_RESOLUTION = 8
OPEN3D_DEPTH_MAX = 5.0
OPEN3D_TRUNC_VOXELS = 8.0
OPEN3D_INITIAL_BLOCKS = 40_000  # its hash map grows beyond this when needed
# Targets of the front-end issue.
TARGET_RATIO, AIM_RATIO, TARGET_HZ, TARGET_BYTES_PER_VOXEL = 1.5, 1.0, 30.0, 16.0
EXPECTED_SIZE, MIN_FRAMES = (640, 480), 100


def import_open3d(threads: int) -> ModuleType:
    """Open3D, its OpenMP pool limited to `threads` (0: all cores), or a UserError saying how to
    install it. The limit must be in the environment before Open3D's first import."""
    if threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import open3d
    except (ImportError, OSError) as error:
        raise UserError(f"{OPEN3D_HINT} ({type(error).__name__}: {error})") from None
    return open3d


class Open3DIntegrator:
    """A VoxelBlockGrid (tsdf and weight, float32) fed one frame at a time on the CPU."""

    def __init__(self, o3d: ModuleType, trunc_voxels: float) -> None:
        self.o3d = o3d
        self.core = o3d.core
        self.device = self.core.Device("CPU:0")
        self.trunc_voxels = trunc_voxels
        self.grid = self._new_grid()

    def _new_grid(self):
        f32 = self.core.float32
        return self.o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(f32, f32), attr_channels=((1), (1)),
            voxel_size=OPEN3D_VOXEL, block_resolution=OPEN3D_BLOCK_RESOLUTION,
            block_count=OPEN3D_INITIAL_BLOCKS, device=self.device,
        )

    def integrate(self, frame: Frame) -> int:
        """Returns the number of blocks it updated."""
        # Handing the numpy arrays over counts, as copying the depth in counts for ours.
        depth = self.o3d.t.geometry.Image(self.core.Tensor(frame.depth, device=self.device))
        intrinsic = self.core.Tensor(frame.intrinsics, self.core.float64)
        extrinsic = self.core.Tensor(np.linalg.inv(frame.pose), self.core.float64)  # world to camera
        blocks = self.grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, depth_scale=1.0, depth_max=OPEN3D_DEPTH_MAX,
            trunc_voxel_multiplier=self.trunc_voxels,
        )
        self.grid.integrate(
            blocks, depth, intrinsic, extrinsic, depth_scale=1.0, depth_max=OPEN3D_DEPTH_MAX,
            trunc_voxel_multiplier=self.trunc_voxels,
        )
        return int(blocks.shape[0])

    def active_blocks(self) -> int:
        return int(self.grid.hashmap().size())

    def warm_up(self, frame: Frame) -> None:
        """One integration into a scratch grid: thread pool start-up and first allocations."""
        scratch, self.grid = self.grid, self._new_grid()
        self.integrate(frame)
        self.grid = scratch


def preload_frames(source: str, frames: int, every: int, up: Optional[str]) -> tuple[list[Frame], SequenceReader]:
    from scfusion_ti.sensor.registry import open_source

    reader = open_source(source, reader_options(up, every, frames, None, None))
    loaded = list(reader)  # a UserError if none is usable
    return loaded, reader


def timed_ms(call: Callable[[], object], results: list) -> float:
    start = time.perf_counter()
    results.append(call())
    return (time.perf_counter() - start) * 1e3


@dataclass(frozen=True)
class Samples:
    ours: list[float]
    input_processing: list[float]
    mapping: list[float]
    open3d: list[float]
    ours_blocks_per_frame: list[int]  # blocks updated, free-space blocks included
    open3d_blocks_per_frame: list[int]


def interleaved(frames: list[Frame], system: SCFusion, open3d: Open3DIntegrator) -> Samples:
    """Each frame into both, alternating which goes first so neither always finds warm caches."""
    ours, theirs, reports, open3d_blocks = [], [], [], []
    for number, frame in enumerate(frames):
        steps = [lambda: ours.append(timed_ms(lambda: system.integrate(frame), reports)),
                 lambda: theirs.append(timed_ms(lambda: open3d.integrate(frame), open3d_blocks))]
        for step in steps if number % 2 == 0 else steps[::-1]:
            step()
    samples = system.timer.samples
    ours_blocks = [report.stats.touched_blocks for report in reports]
    return Samples(ours, list(samples["input_processing"]), list(samples["mapping"]), theirs, ours_blocks, open3d_blocks)


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else 0.0


def _p95(values: list[float]) -> float:
    return float(np.percentile(values, 95)) if values else 0.0


def _verdict(ok: bool) -> str:
    return "[green]met[/green]" if ok else "[red]missed[/red]"


def report(console: Console, samples: Samples, ours_blocks: int, open3d_blocks: int, bytes_per_voxel: float,
           block_voxels: int) -> None:
    ours, theirs = _median(samples.ours), _median(samples.open3d)
    ratio = ours / theirs if theirs > 0 else float("inf")
    table = Table(title="Per frame, ms (ti.sync included)", title_justify="left")
    for name in ("", "median", "mean", "p95", "Hz (median)", "blocks/frame", "blocks"):
        table.add_column(name, justify="left" if not name else "right")
    table.add_row("ours: input + mapping", f"{ours:.2f}", f"{np.mean(samples.ours):.2f}",
                  f"{_p95(samples.ours):.2f}", f"{1000 / ours:.1f}",
                  f"{_median(samples.ours_blocks_per_frame):.0f}", str(ours_blocks))
    table.add_row("  input processing", f"{_median(samples.input_processing):.2f}", "", "", "", "", "")
    table.add_row("  mapping", f"{_median(samples.mapping):.2f}", "", "", "", "", "")
    table.add_row("Open3D TSDF", f"{theirs:.2f}", f"{np.mean(samples.open3d):.2f}",
                  f"{_p95(samples.open3d):.2f}", f"{1000 / theirs:.1f}",
                  f"{_median(samples.open3d_blocks_per_frame):.0f}", str(open3d_blocks))
    console.print(table)
    console.print("blocks/frame: blocks updated per frame (ours: the surface band and the free space the rays "
                  "cross; Open3D: the truncation band only); blocks: allocated at the end")
    total_mb = bytes_per_voxel * ours_blocks * block_voxels / 2**20
    console.print(f"ratio ours / Open3D (medians): {ratio:.2f}  target <= {TARGET_RATIO:g} {_verdict(ratio <= TARGET_RATIO)}, "
                  f"aim <= {AIM_RATIO:g} {_verdict(ratio <= AIM_RATIO)}")
    console.print(f"ours at {1000 / ours:.1f} Hz: target >= {TARGET_HZ:g} Hz {_verdict(1000 / ours >= TARGET_HZ)}")
    console.print(f"map memory: {bytes_per_voxel:.2f} bytes per allocated voxel (measured, Taichi's pool included), "
                  f"{total_mb:.1f} MiB for {ours_blocks} blocks; target <= {TARGET_BYTES_PER_VOXEL:g} "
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
    from scfusion_ti import runtime
    from scfusion_ti.mapping.memory import measured_bytes_per_voxel
    from scfusion_ti.pipeline import SCFusion

    config = resolve_config(config_file, overrides, "pipeline.completion=false", f"pipeline.taichi_threads={threads}")
    o3d = import_open3d(threads if open3d_threads is None else open3d_threads)
    console = Console(highlight=False, soft_wrap=True)
    loaded, reader = preload_frames(source, frames, every, up)
    _describe(console, source, loaded, threads, open3d_threads, trunc_voxels, o3d.__version__)

    runtime.init_taichi("cpu", threads)
    system = SCFusion.around_first_camera(config, reader.world_to_map, loaded[0].pose, reader.floor_height)
    system.warm_up(loaded[0].width, loaded[0].height, loaded[0].intrinsics, loaded[0].pose)
    theirs = Open3DIntegrator(o3d, trunc_voxels)
    theirs.warm_up(loaded[0])
    samples = interleaved(loaded, system, theirs)
    report(console, samples, system.map.num_active_blocks(), theirs.active_blocks(),
           measured_bytes_per_voxel(config.map.block_size), config.map.block_size**3)
    system.close()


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
