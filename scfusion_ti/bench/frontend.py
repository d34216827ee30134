"""Our input processing + mapping per frame against Open3D's VoxelBlockGrid TSDF integration, on the
same frames, in the same process, interleaved frame by frame (frames preloaded, so reading files does
not count), behind `scfusion bench frontend`. The ratio is what to compare across machines and loads;
the absolute rates are for this machine only.

Open3D is the optional `bench` extra; nothing else imports it. Taichi's thread count is fixed per
process, so one thread count per process.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

from scfusion_ti.cli_support import reader_options
from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame

# Taichi loads only when the benchmark runs: the CLI imports this module at start-up.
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


def import_systems(open3d_threads: int) -> ModuleType:
    """Our pipeline (Taichi, torch), then Open3D as import_open3d(open3d_threads): in this order so
    that the OMP_NUM_THREADS set for Open3D limits its OpenMP pool and not torch's."""
    import scfusion_ti.pipeline  # noqa: F401

    return import_open3d(open3d_threads)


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
        """Blocks allocated in the grid."""
        return int(self.grid.hashmap().size())

    def warm_up(self, frame: Frame) -> None:
        """One integration into a scratch grid: thread pool start-up and first allocations."""
        scratch, self.grid = self.grid, self._new_grid()
        self.integrate(frame)
        self.grid = scratch


def preload_frames(source: str, frames: int, every: int, up: Optional[str]) -> tuple[list[Frame], SequenceReader]:
    """Every usable frame of the source in memory (at most `frames`, every `every`-th), and its reader."""
    from scfusion_ti.sensor.registry import open_source

    reader = open_source(source, reader_options(up, every, frames, None, None))
    loaded = list(reader)  # a UserError if none is usable
    return loaded, reader


def timed_ms(call: Callable[[], object], results: list) -> float:
    """The call's wall time in ms; what it returns is appended to `results`."""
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


def median(values: list[float]) -> float:
    """The median, 0 for no values."""
    return statistics.median(values) if values else 0.0


def p95(values: list[float]) -> float:
    """The 95th percentile, 0 for no values."""
    return float(np.percentile(values, 95)) if values else 0.0


@dataclass(frozen=True)
class FrontendResult:
    """Per-frame samples of both, blocks allocated at the end by each, and our measured map memory."""

    samples: Samples
    ours_blocks: int
    open3d_blocks: int
    bytes_per_voxel: float
    block_voxels: int

    @property
    def ratio(self) -> float:
        """Our median per frame over Open3D's."""
        theirs = median(self.samples.open3d)
        return median(self.samples.ours) / theirs if theirs > 0 else float("inf")

    @property
    def ours_hz(self) -> float:
        return 1000 / median(self.samples.ours)

    @property
    def map_mib(self) -> float:
        return self.bytes_per_voxel * self.ours_blocks * self.block_voxels / 2**20


def compare(config: Config, loaded: list[Frame], reader: SequenceReader, threads: int, o3d: ModuleType,
            trunc_voxels: float) -> FrontendResult:
    """Both systems, warmed up on the first frame, fed every preloaded frame interleaved."""
    from scfusion_ti import runtime
    from scfusion_ti.mapping.memory import measured_bytes_per_voxel
    from scfusion_ti.pipeline import SCFusion

    runtime.init_taichi("cpu", threads)
    system = SCFusion.around_first_camera(config, reader.world_to_map, loaded[0].pose, reader.floor_height)
    system.warm_up(loaded[0].width, loaded[0].height, loaded[0].intrinsics, loaded[0].pose)
    theirs = Open3DIntegrator(o3d, trunc_voxels)
    theirs.warm_up(loaded[0])
    samples = interleaved(loaded, system, theirs)
    result = FrontendResult(samples, system.map.num_active_blocks(), theirs.active_blocks(),
                            measured_bytes_per_voxel(config.map.block_size), config.map.block_size**3)
    system.close()
    return result
