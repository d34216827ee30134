"""Our input processing + mapping per frame against Open3D's VoxelBlockGrid TSDF integration and
OctoMap's log-odds OcTree (scfusion_ti/bench/octomap_reference.py), on the same frames, in the same
process (frames preloaded, so reading files does not count), behind `scfusion speed frontend`: ours
and Open3D taking turns in runs of TURN_FRAMES frames, then OctoMap in a pass of its own. The ratios are what to
compare across machines and loads; the absolute rates are for this machine only. OctoMap is slow, so
it integrates only every k-th frame and its median is compared with ours on those same frames.

Open3D and pyoctomap are the optional `bench` extra; nothing else imports them. Taichi's thread count
is fixed per process, so one thread count per process (the suite, frontend_suite.py, runs several).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

from scfusion_ti.cli_support import reader_options
from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.registry import open_source

# Taichi loads only when the benchmark runs: the CLI imports this module at start-up.
if TYPE_CHECKING:
    from scfusion_ti.bench.octomap_reference import OctoMapIntegrator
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
TARGET_OCTOMAP_SPEEDUP = 20.0  # OctoMap's median over ours, on the frames both integrated
EXPECTED_SIZE, MIN_FRAMES = (640, 480), 100
OCTOMAP_TIMED_FRAMES = 30  # about this many OctoMap inserts by default (each takes 0.1 to 0.5 s)


def import_open3d(threads: int) -> ModuleType:
    """Open3D, its OpenMP pool limited to `threads` (0: all cores), or a UserError saying how to
    install it. The limit must be in the environment before Open3D's first import."""
    if threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import open3d  # optional: the bench extra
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


def preload_frames(source: str, frames: int, every: int, up: Optional[str],
                   scheme_options: Optional[dict[str, object]] = None) -> tuple[list[Frame], SequenceReader]:
    """Every usable frame of the source in memory (at most `frames`, every `every`-th), and its reader.
    scheme_options: open_source's, for sim: (speed, path)."""
    reader = open_source(source, reader_options(up, every, frames, None, None), **(scheme_options or {}))
    loaded = list(reader)  # a UserError if none is usable
    return loaded, reader


def cycled(loaded: list[Frame], frames: int) -> list[Frame]:
    """The frames repeated in order until there are `frames` (the same Frame objects: each map sees
    each recorded frame again, as a camera going round the same views); as many as given if more."""
    return [loaded[number % len(loaded)] for number in range(max(frames, len(loaded)))]


def default_octomap_every(frames: int, cycle_length: Optional[int] = None) -> int:
    """One frame in k for about OCTOMAP_TIMED_FRAMES OctoMap inserts. With frames fed cyclically, k
    is made coprime with the cycle's length so that OctoMap sees every recorded frame, not always
    the same one."""
    every = max(1, round(frames / OCTOMAP_TIMED_FRAMES))
    while cycle_length is not None and cycle_length > 1 and math.gcd(every, cycle_length) != 1:
        every += 1
    return every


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
    octomap: list[float] = field(default_factory=list)  # one per frame in octomap_frames
    octomap_frames: list[int] = field(default_factory=list)  # indices into the preloaded frames
    octomap_rays: list[int] = field(default_factory=list)  # rays cast per insert

    @property
    def ours_on_octomap_frames(self) -> list[float]:
        """Our per-frame times on the frames OctoMap integrated too."""
        return [self.ours[number] for number in self.octomap_frames]


# Ours and Open3D take turns in runs of this many consecutive frames. Frame by frame, Open3D's idle
# OpenMP threads (spinning after each parallel region, libgomp's default wait policy) held the cores
# while our 2 threads ran: ours took 20.6 ms per frame against 15.3 ms with OMP_WAIT_POLICY=PASSIVE
# (sim:0, 2 threads, 2-core VM). In runs, only the first frame of each of our runs can meet them.
TURN_FRAMES = 10


def interleaved(frames: list[Frame], system: SCFusion, open3d: Open3DIntegrator,
                octomap: Optional[OctoMapIntegrator] = None, octomap_every: int = 1) -> Samples:
    """Ours and Open3D take turns over the frames in runs of TURN_FRAMES (each system its own map,
    every frame in order), which goes first alternating so that neither always finds warm caches;
    then every `octomap_every`-th frame into OctoMap, in a pass of its own: interleaved, the frame
    after one of its 0.1-0.5 s inserts ran about 30 % slower for whichever system came next (caches
    and memory it had taken), which is OctoMap's cost, not the next system's."""
    ours, theirs, reports, open3d_blocks = [], [], [], []
    for turn, first in enumerate(range(0, len(frames), TURN_FRAMES)):
        run = frames[first : first + TURN_FRAMES]
        steps = [lambda: ours.extend(timed_ms(lambda: system.integrate(frame), reports) for frame in run),
                 lambda: theirs.extend(timed_ms(lambda: open3d.integrate(frame), open3d_blocks) for frame in run)]
        for step in steps if turn % 2 == 0 else steps[::-1]:
            step()
    octomap_ms, octomap_frames, octomap_rays = [], [], []
    if octomap is not None:
        for number in range(0, len(frames), octomap_every):
            octomap_ms.append(timed_ms(lambda: octomap.integrate(frames[number]), octomap_rays))
            octomap_frames.append(number)
    samples = system.timer.samples
    ours_blocks = [report.stats.touched_blocks for report in reports]
    return Samples(ours, list(samples["input_processing"]), list(samples["mapping"]), theirs, ours_blocks,
                   open3d_blocks, octomap_ms, octomap_frames, octomap_rays)


def median(values: list[float]) -> float:
    """The median, 0 for no values."""
    return statistics.median(values) if values else 0.0


def p95(values: list[float]) -> float:
    """The 95th percentile, 0 for no values."""
    return float(np.percentile(values, 95)) if values else 0.0


@dataclass(frozen=True)
class OctoMapRun:
    """How OctoMap was fed, and its tree at the end."""

    mode: str
    every: int
    leaf_nodes: int
    memory_bytes: int


@dataclass(frozen=True)
class FrontendResult:
    """Per-frame samples of all, blocks allocated at the end by ours and Open3D, our measured map
    memory, and OctoMap's run (None: not run; octomap_missing says why)."""

    samples: Samples
    ours_blocks: int
    open3d_blocks: int
    bytes_per_voxel: float
    block_voxels: int
    octomap: Optional[OctoMapRun] = None
    octomap_missing: Optional[str] = None

    @property
    def ratio(self) -> float:
        """Our median per frame over Open3D's."""
        theirs = median(self.samples.open3d)
        return median(self.samples.ours) / theirs if theirs > 0 else float("inf")

    @property
    def octomap_speedup(self) -> Optional[float]:
        """OctoMap's median per frame over ours on the same frames (None without OctoMap)."""
        if self.octomap is None or not self.samples.octomap:
            return None
        ours = median(self.samples.ours_on_octomap_frames)
        return median(self.samples.octomap) / ours if ours > 0 else float("inf")

    @property
    def ours_hz(self) -> float:
        return 1000 / median(self.samples.ours)

    @property
    def map_mib(self) -> float:
        return self.bytes_per_voxel * self.ours_blocks * self.block_voxels / 2**20


def compare(config: Config, loaded: list[Frame], reader: SequenceReader, threads: int, o3d: ModuleType,
            trunc_voxels: float, octomap: Optional[OctoMapIntegrator] = None, octomap_every: int = 1,
            octomap_missing: Optional[str] = None) -> FrontendResult:
    """All systems, warmed up on the first frame, fed the preloaded frames (ours and Open3D
    interleaved, then OctoMap, when given, every `octomap_every`-th; octomap_missing: why it is not,
    for the report)."""
    from scfusion_ti import runtime
    from scfusion_ti.mapping.memory import measured_bytes_per_voxel
    from scfusion_ti.pipeline import SCFusion

    runtime.init_taichi("cpu", threads)
    system = SCFusion.around_first_camera(config, reader.world_to_map, loaded[0].pose, reader.floor_height)
    system.warm_up(loaded[0].width, loaded[0].height, loaded[0].intrinsics, loaded[0].pose)
    theirs = Open3DIntegrator(o3d, trunc_voxels)
    theirs.warm_up(loaded[0])
    if octomap is not None:
        octomap.warm_up(loaded[0])
    samples = interleaved(loaded, system, theirs, octomap, octomap_every)
    octomap_run = None if octomap is None else OctoMapRun(octomap.mode, octomap_every, octomap.leaf_nodes(),
                                                          octomap.memory_bytes())
    result = FrontendResult(samples, system.map.num_active_blocks(), theirs.active_blocks(),
                            measured_bytes_per_voxel(config.map.block_size), config.map.block_size**3,
                            octomap_run, octomap_missing)
    system.close()
    return result


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": median(values), "mean": float(np.mean(values)) if values else 0.0, "p95": p95(values)}


def result_document(result: FrontendResult) -> dict[str, object]:
    """The result as plain JSON values (times in ms, per-frame counts as medians): what
    `bench frontend --json` writes and the suite reads back."""
    samples = result.samples
    octomap = None
    if result.octomap is not None:
        octomap = {
            "mode": result.octomap.mode, "every": result.octomap.every, "frames": len(samples.octomap),
            "ms": _summary(samples.octomap), "ours_ms_same_frames": median(samples.ours_on_octomap_frames),
            "speedup": result.octomap_speedup, "rays_per_frame": median(samples.octomap_rays),
            "leaf_nodes": result.octomap.leaf_nodes, "memory_bytes": result.octomap.memory_bytes,
        }
    return {
        "frames": len(samples.ours),
        "ours_ms": _summary(samples.ours),
        "input_processing_ms": median(samples.input_processing),
        "mapping_ms": median(samples.mapping),
        "open3d_ms": _summary(samples.open3d),
        "ratio": result.ratio,
        "ours_blocks_per_frame": median(samples.ours_blocks_per_frame),
        "open3d_blocks_per_frame": median(samples.open3d_blocks_per_frame),
        "ours_blocks": result.ours_blocks,
        "open3d_blocks": result.open3d_blocks,
        "bytes_per_voxel": result.bytes_per_voxel,
        "octomap": octomap,
        "octomap_missing": result.octomap_missing,
    }
