"""The front-end benchmark over several kinds of scans and thread counts (`scfusion speed
frontend-suite`): which scans, the `bench frontend` arguments of each run (each run is its own
process, as Taichi's thread count is fixed per process), the rows read back from each run's JSON, and
the issue's targets over them. Pure data: the command line runs the processes and prints the table.
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Union

from scfusion_ti.bench.frontend import AIM_RATIO, TARGET_OCTOMAP_SPEEDUP
from sim_sensor import source as sim_source

# Part 2 of the front-end issue: the aim of part 1 (ours no slower than Open3D) is the target on every
# scan kind, at 1 thread and at 2.
SUITE_TARGET_RATIO = AIM_RATIO
TARGET_THREAD_SPEEDUP = 1.5  # our 1-thread median over our 2-thread median, per scan kind
SUITE_THREADS = (1, 2)
SUITE_FRAMES = 150
SIM_SOURCE = "sim:0"
FAST_SPEED = 3.0
REDWOOD_NAME = "redwood_livingroom_5frames"


@dataclass(frozen=True)
class ScanKind:
    """One kind of scan: its source and the extra `bench frontend` arguments that make it."""

    name: str
    description: str
    source: str
    arguments: tuple[str, ...] = ()


def default_redwood() -> Path:
    """The shared Redwood sample: $SCFUSION_SHARED_DATA, else ../shared/data beside the repository
    (where the tests look too)."""
    shared = os.environ.get("SCFUSION_SHARED_DATA")
    root = Path(shared) if shared else Path(__file__).resolve().parents[2].parent / "shared" / "data"
    return root / REDWOOD_NAME


def scan_kinds(redwood: Path) -> dict[str, ScanKind]:
    """The suite's scan kinds by name, in the table's order."""
    kinds = (
        ScanKind("walk", f"{SIM_SOURCE}, the simulator's hand-held walk", SIM_SOURCE),
        ScanKind("spin", f"{SIM_SOURCE} scanned standing, turning on the spot", SIM_SOURCE, ("--path", "spin")),
        ScanKind("fast", f"{SIM_SOURCE}'s walk with the camera {FAST_SPEED:g}x faster", SIM_SOURCE,
                 ("--camera-speed", f"{FAST_SPEED:g}")),
        # Five frames only: fed cyclically, in order, to the same maps (bench frontend --cycle).
        ScanKind("redwood", "Redwood living room (Open3D's sample), its frames fed cyclically", str(redwood),
                 ("--cycle",)),
    )
    return {kind.name: kind for kind in kinds}


def sim_path_problem() -> Optional[str]:
    """Why `sim:` cannot take a scan path (open_sim's path=), or None when it can."""
    if "path" not in inspect.signature(sim_source.open_sim).parameters:
        return "the simulator has no scan paths yet (sim_sensor.source.open_sim takes no path=)"
    return None


def unavailable(kind: ScanKind) -> Optional[str]:
    """Why the scan kind cannot run here, or None."""
    if kind.name == "spin":
        return sim_path_problem()
    if kind.name == "redwood" and not (Path(kind.source) / "depth").is_dir():
        return f"{kind.source} not found (the shared sample data; set SCFUSION_SHARED_DATA or pass --redwood)"
    return None


@dataclass(frozen=True)
class SuiteOptions:
    """What every run of the suite shares."""

    frames: int = SUITE_FRAMES
    octomap: bool = True
    octomap_every: Optional[int] = None  # None: bench frontend's default (about 30 inserts)
    octomap_mode: str = "discretised"
    config_file: Optional[Path] = None
    overrides: tuple[str, ...] = ()
    passes: Optional[int] = None  # None: bench frontend's default


def run_arguments(kind: ScanKind, threads: int, options: SuiteOptions, json_path: Path) -> list[str]:
    """The `scfusion speed frontend` arguments of one run (Open3D on as many threads as ours)."""
    arguments = [kind.source, "--frames", str(options.frames), "--threads", str(threads), *kind.arguments,
                 "--json", str(json_path)]
    if options.passes is not None:
        arguments += ["--passes", str(options.passes)]
    if not options.octomap:
        arguments.append("--no-octomap")
    else:
        arguments += ["--octomap-mode", options.octomap_mode]
        if options.octomap_every is not None:
            arguments += ["--octomap-every", str(options.octomap_every)]
    if options.config_file is not None:
        arguments += ["--config", str(options.config_file)]
    for override in options.overrides:
        arguments += ["--set", override]
    return arguments


@dataclass(frozen=True)
class RunRow:
    """One measured run: medians per frame in ms, per-frame block counts as medians."""

    kind: str
    threads: int
    ours_ms: float
    open3d_ms: float
    ours_blocks_per_frame: float
    open3d_blocks_per_frame: float
    bytes_per_voxel: float
    octomap_ms: Optional[float] = None
    ours_ms_octomap_frames: Optional[float] = None  # ours, on the frames OctoMap integrated
    octomap_frames: int = 0
    octomap_every: int = 0
    octomap_mode: str = ""
    octomap_missing: Optional[str] = None  # why there is no OctoMap time
    frames: int = 0  # integrated
    frames_recorded: int = 0  # distinct: fewer than `frames` where a short recording was fed cyclically
    steal_percent: Optional[float] = None  # the CPU time the hypervisor took during the run (steal.py)
    ratio_range: Optional[tuple[float, float]] = None  # protocol alone: the lowest and highest pass's ratio

    @property
    def cyclic(self) -> bool:
        return 0 < self.frames_recorded < self.frames

    @property
    def ratio(self) -> float:
        """Ours over Open3D (medians)."""
        return self.ours_ms / self.open3d_ms if self.open3d_ms > 0 else float("inf")

    @property
    def octomap_speedup(self) -> Optional[float]:
        """OctoMap over ours on the same frames (medians); None without OctoMap."""
        if self.octomap_ms is None or self.ours_ms_octomap_frames is None:
            return None
        return self.octomap_ms / self.ours_ms_octomap_frames if self.ours_ms_octomap_frames > 0 else float("inf")


@dataclass(frozen=True)
class NotRun:
    """A scan kind that could not run here (threads None: at any thread count), or a run that failed."""

    kind: str
    threads: Optional[int]
    reason: str
    failed: bool = False  # the run itself failed (the suite's exit status says so), not unavailable here


SuiteRow = Union[RunRow, NotRun]


def row_from_document(kind: str, threads: int, document: dict) -> RunRow:
    """A run's row from the JSON `bench frontend --json` wrote (frontend.result_document)."""
    octomap = document.get("octomap")
    return RunRow(
        kind=kind, threads=threads, ours_ms=document["ours_ms"]["median"], open3d_ms=document["open3d_ms"]["median"],
        ours_blocks_per_frame=document["ours_blocks_per_frame"],
        open3d_blocks_per_frame=document["open3d_blocks_per_frame"], bytes_per_voxel=document["bytes_per_voxel"],
        octomap_ms=octomap["ms"]["median"] if octomap else None,
        ours_ms_octomap_frames=octomap["ours_ms_same_frames"] if octomap else None,
        octomap_frames=octomap["frames"] if octomap else 0, octomap_every=octomap["every"] if octomap else 0,
        octomap_mode=octomap["mode"] if octomap else "", octomap_missing=document.get("octomap_missing"),
        frames=document["frames"], frames_recorded=document.get("frames_recorded", document["frames"]),
        steal_percent=document.get("steal_percent"),
        ratio_range=(document["ratio_min"], document["ratio_max"]) if "ratio_min" in document else None,
    )


def ratio_met(ratio: float) -> bool:
    """Ours / Open3D against the suite's target (equal is met)."""
    return ratio <= SUITE_TARGET_RATIO


def octomap_met(speedup: float) -> bool:
    """OctoMap / ours against the 20x target (equal is met)."""
    return speedup >= TARGET_OCTOMAP_SPEEDUP


def threads_met(speedup: float) -> bool:
    """Our 1-thread / 2-thread median against the 1.5x target (equal is met)."""
    return speedup >= TARGET_THREAD_SPEEDUP


def thread_speedups(rows: list[SuiteRow]) -> dict[str, Optional[float]]:
    """Per scan kind with a measured run, our 1-thread median over our 2-thread median (None where
    either run is missing)."""
    ours = {(row.kind, row.threads): row.ours_ms for row in rows if isinstance(row, RunRow)}
    kinds = dict.fromkeys(kind for kind, _ in ours)
    return {kind: (ours[kind, 1] / ours[kind, 2] if (kind, 1) in ours and (kind, 2) in ours and ours[kind, 2] > 0
                   else None) for kind in kinds}


@dataclass(frozen=True)
class Verdict:
    """One target over the suite: met (None: nothing measured to judge) and what decided it."""

    target: str
    met: Optional[bool]
    detail: str


def _threads(count: int) -> str:
    return f"{count} thread{'s' if count != 1 else ''}"


def _judge(rows: list[RunRow], value: Callable[[RunRow], Optional[float]], met: Callable[[float], bool],
           higher_is_better: bool, unit: str = "") -> tuple[Optional[bool], str]:
    """Met on every row that has the value (None: no row has it), and the worst row."""
    judged = [(value(row), row) for row in rows if value(row) is not None]
    if not judged:
        return None, "nothing measured"
    passed = sum(met(number) for number, _ in judged)
    number, row = (min if higher_is_better else max)(judged, key=lambda pair: pair[0])
    worst = f"worst {row.kind} at {_threads(row.threads)}: {number:.2f}{unit}"
    return passed == len(judged), f"{passed} of {len(judged)} runs met; {worst}"


def verdicts(rows: list[SuiteRow]) -> list[Verdict]:
    """The issue's three targets over the measured rows; the thread speed-up one verdict per kind."""
    measured = [row for row in rows if isinstance(row, RunRow)]
    missing = sorted({row.kind for row in rows if isinstance(row, NotRun)})
    unmeasured = f"; not measured: {', '.join(missing)}" if missing else ""
    found = [
        Verdict(f"ours / Open3D <= {SUITE_TARGET_RATIO:g} on every scan kind, 1 and 2 threads",
                *_judge(measured, lambda row: row.ratio, ratio_met, higher_is_better=False)),
        Verdict(f"ours >= {TARGET_OCTOMAP_SPEEDUP:g}x faster than OctoMap on the same frames",
                *_judge(measured, lambda row: row.octomap_speedup, octomap_met, higher_is_better=True, unit="x")),
    ]
    found = [Verdict(verdict.target, verdict.met, verdict.detail + unmeasured) for verdict in found]
    for kind, speedup in thread_speedups(rows).items():
        found.append(Verdict(f"{kind}: our 2 threads >= {TARGET_THREAD_SPEEDUP:g}x faster than our 1 thread",
                             None if speedup is None else threads_met(speedup),
                             "needs both thread counts" if speedup is None else f"{speedup:.2f}x"))
    return found
