"""`scfusion speed frontend SOURCE`: our input processing + mapping per frame against Open3D's
VoxelBlockGrid TSDF integration (taking turns in runs of 10 frames) and OctoMap's OcTree (on every k-th of the
same frames, after them; the benchmark itself: scfusion_ti/bench/frontend.py). Taichi's thread count is fixed per process, so `--threads 1` is a
separate invocation; `scfusion speed frontend-suite` runs one such process per scan kind and thread
count (scfusion_ti/bench/frontend_suite.py) and prints one table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from runners.options import (
    CameraSpeed,
    ConfigFile,
    Every,
    ScanPath,
    SetOverrides,
    UpAxis,
    parse_camera_speed,
    parse_scan_path,
)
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
    TARGET_OCTOMAP_SPEEDUP,
    TARGET_RATIO,
    FrontendResult,
    compare,
    cycled,
    default_octomap_every,
    import_systems,
    median,
    p95,
    preload_frames,
    result_document,
)
from scfusion_ti.bench.frontend_alone import DEFAULT_PASSES, AloneResult, open3d_problem, time_alone
from scfusion_ti.bench.frontend_suite import (
    SUITE_FRAMES,
    SUITE_THREADS,
    NotRun,
    RunRow,
    ScanKind,
    SuiteOptions,
    SuiteRow,
    default_redwood,
    octomap_met,
    ratio_met,
    row_from_document,
    run_arguments,
    scan_kinds,
    unavailable,
    verdicts,
)
from scfusion_ti.bench.octomap_reference import (
    DISCRETISED,
    OCTOMAP_HINT,
    OCTOMAP_MODES,
    OCTOMAP_RESOLUTION,
    OctoMapIntegrator,
    check_mode,
    import_octomap,
)
from scfusion_ti.bench.steal import cpu_times, steal_percent
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.limits import check_threads
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.text import printable

NO_OCTOMAP, OCTOMAP_NOT_INSTALLED = "--no-octomap", "not installed"
PROTOCOLS = ("alone", "turns")


def _verdict(ok: Optional[bool]) -> str:
    if ok is None:
        return "[yellow]not measured[/yellow]"
    return "[green]met[/green]" if ok else "[red]missed[/red]"


def _one_in(every: int) -> str:
    return "every frame" if every == 1 else f"1 frame in {every}"


def _load_average() -> str:
    return ", ".join(f"{value:.2f}" for value in os.getloadavg())


def report(console: Console, result: FrontendResult) -> None:
    """The per-frame table, then the ratios, rate and memory against their targets."""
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
    _octomap_row(table, result)
    console.print(table)
    console.print("blocks/frame: blocks updated per frame (ours: the surface band and the free space the rays "
                  "cross; Open3D: the truncation band only); blocks: allocated at the end")
    ratio, bytes_per_voxel = result.ratio, result.bytes_per_voxel
    console.print(f"ratio ours / Open3D (medians): {ratio:.2f}  target <= {TARGET_RATIO:g} {_verdict(ratio <= TARGET_RATIO)}, "
                  f"aim <= {AIM_RATIO:g} {_verdict(ratio <= AIM_RATIO)}")
    _octomap_lines(console, result)
    console.print(f"ours at {result.ours_hz:.1f} Hz: target >= {TARGET_HZ:g} Hz {_verdict(result.ours_hz >= TARGET_HZ)}")
    console.print(f"map memory: {bytes_per_voxel:.2f} bytes per allocated voxel (measured, Taichi's pool included), "
                  f"{result.map_mib:.1f} MiB for {result.ours_blocks} blocks; target <= {TARGET_BYTES_PER_VOXEL:g} "
                  f"{_verdict(bytes_per_voxel <= TARGET_BYTES_PER_VOXEL)}")


def _octomap_row(table: Table, result: FrontendResult) -> None:
    samples = result.samples
    if result.octomap is None:
        table.add_row("OctoMap", result.octomap_missing or "", "", "", "", "", "")
        return
    octomap = median(samples.octomap)
    table.add_row("OctoMap", f"{octomap:.2f}", f"{np.mean(samples.octomap):.2f}",
                  f"{p95(samples.octomap):.2f}", f"{1000 / octomap:.1f}", "", f"{result.octomap.leaf_nodes} leaves")


def _octomap_lines(console: Console, result: FrontendResult) -> None:
    speedup = result.octomap_speedup
    if result.octomap is None or speedup is None:
        return
    samples, tree_mib = result.samples, result.octomap.memory_bytes / 2**20
    console.print(f"OctoMap / ours (medians on the {len(samples.octomap)} frames OctoMap integrated, "
                  f"{_one_in(result.octomap.every)}; ours there {median(samples.ours_on_octomap_frames):.2f} ms): "
                  f"{speedup:.1f}x  target >= {TARGET_OCTOMAP_SPEEDUP:g}x {_verdict(octomap_met(speedup))}; "
                  f"{median(samples.octomap_rays):.0f} rays per insert, tree {tree_mib:.1f} MiB")


def _octomap(enabled: bool, mode: str) -> tuple[Optional[OctoMapIntegrator], Optional[str]]:
    """The OctoMap integrator, or None and why (pyoctomap loads here, after Open3D: no OpenMP of its own)."""
    if not enabled:
        return None, NO_OCTOMAP
    try:
        return OctoMapIntegrator(import_octomap(), mode), None
    except UserError:  # the benchmark runs on without it; _describe_octomap prints the hint
        return None, OCTOMAP_NOT_INSTALLED


def frontend(
    source: str = typer.Argument("sim:0", help="A recorded folder or sim:SEED (640x480, at least 100 frames)."),
    frames: int = typer.Option(150, "--frames", min=2, help="Frames to preload and integrate."),
    every: int = Every,
    up: Optional[str] = UpAxis,
    camera_speed: Optional[float] = CameraSpeed,
    path: Optional[str] = ScanPath,
    cycle: bool = typer.Option(False, "--cycle", help="Feed a recording shorter than --frames cyclically, in "
                               "order, until --frames are integrated (e.g. a 5-frame sample)."),
    threads: int = typer.Option(0, "--threads", min=0, help="Taichi CPU threads (0: all cores)."),
    open3d_threads: Optional[int] = typer.Option(
        None, "--open3d-threads", min=0, help="Open3D's OpenMP threads (default: as --threads; 0: all cores)."
    ),
    trunc_voxels: float = typer.Option(
        OPEN3D_TRUNC_VOXELS, "--open3d-trunc-voxels", min=0.5, help="Open3D's truncation in voxels (its default 8)."
    ),
    no_octomap: bool = typer.Option(False, "--no-octomap", help="Leave OctoMap out (it is slow)."),
    octomap_every: Optional[int] = typer.Option(
        None, "--octomap-every", min=1, help="OctoMap integrates every K-th preloaded frame (default: about 30 "
        "frames; with --cycle, K coprime with the recording's length)."
    ),
    octomap_mode: str = typer.Option(
        DISCRETISED, "--octomap-mode", help="OctoMap's inserts: discretised (one ray per end-point voxel) or rays "
        "(one per pixel)."
    ),
    protocol: str = typer.Option(
        "alone", "--protocol", help="alone: each system in processes of its own, --passes times, medians with their "
        "spread; turns: both in this process, in turns of 10 frames (the older protocol)."
    ),
    passes: int = typer.Option(DEFAULT_PASSES, "--passes", min=1, help="--protocol alone: passes per system."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the results as JSON here."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Time our front-end against Open3D's TSDF integration, each alone, and OctoMap.

    Prints the medians, the ratios, frames per second, active blocks and our measured map memory.

    Examples:

      scfusion speed frontend sim:0 --frames 150

      scfusion speed frontend sim:0 --frames 150 --threads 1 --camera-speed 3

      scfusion speed frontend ../shared/data/redwood_livingroom_5frames --cycle --octomap-mode rays
    """
    check_mode(octomap_mode)
    _check_json_path(json_path)
    if protocol not in PROTOCOLS:
        raise UserError(f"--protocol: unknown protocol '{protocol}' (choose from {', '.join(PROTOCOLS)})")
    scheme_options = {**parse_camera_speed(camera_speed, source), **parse_scan_path(path, source)}
    config = resolve_config(config_file, overrides, "pipeline.completion=false", f"pipeline.taichi_threads={threads}")
    if open3d_threads is not None:
        check_threads(open3d_threads, "--open3d-threads", zero_means="all cores")
    if protocol == "alone":
        problem = open3d_problem()
        if problem is not None:
            raise UserError(problem)
        _frontend_alone(source, frames, every, up, scheme_options, cycle, threads, open3d_threads, trunc_voxels,
                        _octomap(not no_octomap, octomap_mode), octomap_every, passes, config, json_path)
        return
    o3d = import_systems(threads if open3d_threads is None else open3d_threads)
    octomap, octomap_missing = _octomap(not no_octomap, octomap_mode)
    console = Console(highlight=False, soft_wrap=True)
    loaded, reader, recorded, every_kth = _preloaded(source, frames, every, up, scheme_options, cycle, octomap_every)
    _describe(console, source, loaded, recorded, threads, open3d_threads, trunc_voxels, o3d.__version__)
    _describe_octomap(console, octomap, octomap_missing, every_kth, len(loaded))
    before = cpu_times()
    result = compare(config, loaded, reader, threads, o3d, trunc_voxels, octomap, every_kth, octomap_missing)
    stolen = steal_percent(before, cpu_times())
    report(console, result)
    console.print(_steal_line(stolen))
    if json_path is not None:
        facts = _run_facts(source, recorded, threads, open3d_threads, stolen)
        json_path.write_text(json.dumps({**facts, **result_document(result)}, indent=2) + "\n")


def _preloaded(source: str, frames: int, every: int, up: Optional[str], scheme_options: dict, cycle: bool,
               octomap_every: Optional[int]) -> tuple[list[Frame], SequenceReader, int, int]:
    """The frames in memory (fed cyclically with --cycle), their reader, how many were recorded, and
    OctoMap's one-in-k."""
    loaded, reader = preload_frames(source, frames, every, up, scheme_options)
    recorded = len(loaded)
    if cycle:
        loaded = cycled(loaded, frames)
    every_kth = octomap_every or default_octomap_every(len(loaded), recorded if recorded < len(loaded) else None)
    return loaded, reader, recorded, every_kth


def _run_facts(source: str, recorded: int, threads: int, open3d_threads: Optional[int],
               stolen: Optional[float]) -> dict:
    """What --json records of the run besides its results, under either protocol."""
    return {"source": printable(source), "frames_recorded": recorded, "threads": threads,
            "open3d_threads": threads if open3d_threads is None else open3d_threads,
            "cpus": os.cpu_count(), "load_average": list(os.getloadavg()), "steal_percent": stolen}


def _frontend_alone(source: str, frames: int, every: int, up: Optional[str], scheme_options: dict, cycle: bool,
                    threads: int, open3d_threads: Optional[int], trunc_voxels: float,
                    octomap_and_why: tuple[Optional[OctoMapIntegrator], Optional[str]], octomap_every: Optional[int],
                    passes: int, config, json_path: Optional[Path]) -> None:
    """--protocol alone: ours and Open3D each in processes of their own (bench/frontend_alone.py),
    then OctoMap in this process, which runs nothing else by then."""
    octomap, octomap_missing = octomap_and_why
    console = Console(highlight=False, soft_wrap=True)
    loaded, reader, recorded, every_kth = _preloaded(source, frames, every, up, scheme_options, cycle, octomap_every)
    _describe(console, source, loaded, recorded, threads, open3d_threads, trunc_voxels, "(its own processes)")
    console.print(f"protocol alone: each system in a fresh process per pass, {passes} passes, the order alternating; "
                  "the frames decoded once, ahead, for all")
    _describe_octomap(console, octomap, octomap_missing, every_kth, len(loaded))
    before = cpu_times()
    alone = time_alone(loaded, reader, config, threads, passes, trunc_voxels, open3d_threads)
    document = alone.document()
    document["octomap"], document["octomap_missing"] = _octomap_alone(octomap, loaded, every_kth, alone), octomap_missing
    stolen = steal_percent(before, cpu_times())
    _report_alone(console, alone, document)
    console.print(_steal_line(stolen))
    if json_path is not None:
        facts = _run_facts(source, recorded, threads, open3d_threads, stolen)
        json_path.write_text(json.dumps({**facts, **document}, indent=2) + "\n")


def _octomap_alone(octomap: Optional[OctoMapIntegrator], loaded: list[Frame], every_kth: int,
                   alone: AloneResult) -> Optional[dict]:
    """OctoMap on every k-th frame, against ours on those frames (each frame's median over the passes)."""
    if octomap is None:
        return None
    octomap.warm_up(loaded[0])
    numbers = list(range(0, len(loaded), every_kth))
    times, rays = [], []
    for number in numbers:
        start = time.perf_counter()
        rays.append(octomap.integrate(loaded[number]))
        times.append((time.perf_counter() - start) * 1e3)
    ours = alone.per_frame_median("ours")
    ours_there = median([ours[number] for number in numbers])
    return {"mode": octomap.mode, "every": every_kth, "frames": len(numbers),
            "ms": {"median": median(times), "mean": float(np.mean(times)), "p95": p95(times)},
            "ours_ms_same_frames": ours_there, "speedup": median(times) / ours_there if ours_there > 0 else None,
            "rays_per_frame": median(rays), "leaf_nodes": octomap.leaf_nodes(), "memory_bytes": octomap.memory_bytes()}


def _report_alone(console: Console, alone: AloneResult, document: dict) -> None:
    table = Table(title=f"Per frame, ms, each alone: the median of {len(alone.passes)} pass medians [lowest, highest]",
                  title_justify="left")
    for name in ("", "median", "range over passes", "p95 (all frames)", "Hz (median)", "blocks/frame", "blocks"):
        table.add_column(name, justify="left" if not name else "right")
    for system, label in (("ours", "ours: input + mapping"), ("open3d", "Open3D TSDF")):
        times = document[f"{system}_ms"]
        table.add_row(label, f"{times['median']:.2f}", f"{times['min']:.2f}-{times['max']:.2f}", f"{times['p95']:.2f}",
                      f"{1000 / times['median']:.1f}", f"{document[f'{system}_blocks_per_frame']:.0f}",
                      str(document[f"{system}_blocks"]))
        if system == "ours":
            table.add_row("  input processing", f"{document['input_processing_ms']:.2f}", "", "", "", "", "")
            table.add_row("  mapping", f"{document['mapping_ms']:.2f}", "", "", "", "", "")
    octomap = document["octomap"]
    if octomap is not None:
        table.add_row("OctoMap (this process, after)", f"{octomap['ms']['median']:.2f}", "", f"{octomap['ms']['p95']:.2f}",
                      f"{1000 / octomap['ms']['median']:.1f}", "", f"{octomap['leaf_nodes']} leaves")
    console.print(table)
    ratio = document["ratio"]
    console.print(f"ratio ours / Open3D (medians over passes): {ratio:.2f}, pass by pass {document['ratio_min']:.2f}-"
                  f"{document['ratio_max']:.2f}; target <= {TARGET_RATIO:g} {_verdict(ratio <= TARGET_RATIO)}, "
                  f"aim <= {AIM_RATIO:g} {_verdict(ratio <= AIM_RATIO)}")
    if octomap is not None and octomap["speedup"] is not None:
        speedup = octomap["speedup"]
        console.print(f"OctoMap / ours (medians on the {octomap['frames']} frames OctoMap integrated, "
                      f"{_one_in(octomap['every'])}): {speedup:.1f}x  target >= {TARGET_OCTOMAP_SPEEDUP:g}x "
                      f"{_verdict(octomap_met(speedup))}")
    hz = 1000 / document["ours_ms"]["median"]
    console.print(f"ours at {hz:.1f} Hz: target >= {TARGET_HZ:g} Hz {_verdict(hz >= TARGET_HZ)}")
    bytes_per_voxel = document["bytes_per_voxel"]
    map_mib = bytes_per_voxel * document["ours_blocks"] * document["block_voxels"] / 2**20
    console.print(f"map memory: {bytes_per_voxel:.2f} bytes per allocated voxel (measured, Taichi's pool included), "
                  f"{map_mib:.1f} MiB for {document['ours_blocks']} blocks; target <= {TARGET_BYTES_PER_VOXEL:g} "
                  f"{_verdict(bytes_per_voxel <= TARGET_BYTES_PER_VOXEL)}")


def _steal_line(stolen: Optional[float]) -> str:
    if stolen is None:
        return "CPU steal: not reported by this system"
    return (f"CPU steal during the run: {stolen:.1f} % of this machine's CPU time (taken by the hypervisor; the "
            "ratios compare systems on the same frames, absolute times and thread speed-ups suffer)")


def _check_json_path(json_path: Optional[Path]) -> None:
    if json_path is not None and not json_path.parent.is_dir():
        raise UserError(f"{json_path}: --json folder {json_path.parent} not found")


def _describe(console: Console, source: str, loaded: list[Frame], recorded: int, threads: int,
              open3d_threads: Optional[int], trunc_voxels: float, open3d_version: str) -> None:
    size = (loaded[0].width, loaded[0].height)
    fed = f"{len(loaded)} frames" if recorded == len(loaded) else \
        f"{recorded} frames fed cyclically to {len(loaded)}"
    console.print(f"speed frontend {printable(source)}: {fed} of {size[0]}x{size[1]} preloaded; "
                  f"{os.cpu_count()} CPUs, load average {_load_average()}")
    o3d_threads = threads if open3d_threads is None else open3d_threads
    console.print(f"ours: Taichi cpu, {threads or 'all'} threads, carving free space; Open3D {open3d_version} "
                  f"VoxelBlockGrid: {OPEN3D_VOXEL} m voxels, blocks of {OPEN3D_BLOCK_RESOLUTION}^3, depth max "
                  f"{OPEN3D_DEPTH_MAX:g} m, truncation {trunc_voxels:g} voxels, CPU, {o3d_threads or 'all'} threads")
    if size != EXPECTED_SIZE or recorded < MIN_FRAMES:
        console.print(f"[yellow]note: the targets are for at least {MIN_FRAMES} recorded frames of "
                      f"{EXPECTED_SIZE[0]}x{EXPECTED_SIZE[1]}[/yellow]")


def _describe_octomap(console: Console, octomap: Optional[OctoMapIntegrator], missing: Optional[str],
                      every_kth: int, frames: int) -> None:
    if octomap is None:
        if missing == OCTOMAP_NOT_INSTALLED:
            console.print(f"[yellow]OctoMap left out: {OCTOMAP_HINT}[/yellow]")
        return
    timed = len(range(0, frames, every_kth))
    console.print(f"OctoMap (pyoctomap {octomap.octomap.__version__}) OcTree: {OCTOMAP_RESOLUTION} m, "
                  f"inserts {octomap.mode} ({OCTOMAP_MODES[octomap.mode]}), free space along every ray, depth max "
                  f"{octomap.depth_max:g} m, 1 thread (its liboctomap has no OpenMP); {_one_in(every_kth)} "
                  f"({timed} of {frames}), compared with ours on those frames")


# --- the suite: one process per scan kind and thread count ---------------------------------------


def _run_once(kind: ScanKind, threads: int, options: SuiteOptions, folder: Path) -> SuiteRow:
    """One `speed frontend` process; its row from the JSON it wrote, or why it failed (its last line)."""
    json_path = folder / f"{kind.name}_{threads}.json"
    command = [sys.executable, "-m", "runners.cli", "speed", "frontend",
               *run_arguments(kind, threads, options, json_path)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0 or not json_path.is_file():
        lines = (done.stderr.strip() or done.stdout.strip() or f"exit status {done.returncode}").splitlines()
        return NotRun(kind.name, threads, f"failed: {lines[-1]}", failed=True)
    return row_from_document(kind.name, threads, json.loads(json_path.read_text()))


def _progress(console: Console, row: SuiteRow, seconds: float) -> None:
    if isinstance(row, NotRun):
        console.print(f"  [red]{row.reason}[/red] ({seconds:.0f} s)")
        return
    octomap = "" if row.octomap_ms is None else f", OctoMap {row.octomap_ms:.1f} ms"
    console.print(f"  ours {row.ours_ms:.2f} ms, Open3D {row.open3d_ms:.2f} ms{octomap} ({seconds:.0f} s)")


def run_suite(console: Console, kinds: list[ScanKind], threads: list[int], options: SuiteOptions) -> list[SuiteRow]:
    """Each available kind at each thread count, one process each, in order."""
    rows: list[SuiteRow] = []
    with tempfile.TemporaryDirectory(prefix="scfusion-frontend-suite-") as folder:
        for kind in kinds:
            problem = unavailable(kind)
            if problem is not None:
                console.print(f"{kind.name}: [yellow]unavailable: {problem}[/yellow]")
                rows.append(NotRun(kind.name, None, f"unavailable: {problem}"))
                continue
            for count in threads:
                console.print(f"{kind.name}, {count} thread{'s' if count != 1 else ''}: {kind.description}")
                start = time.perf_counter()
                rows.append(_run_once(kind, count, options, Path(folder)))
                _progress(console, rows[-1], time.perf_counter() - start)
    return rows


def thread_reference(threads: list[int]) -> Optional[float]:
    """The compute-bound reference kernel's speed-up from 1 to the most threads asked for (one
    process each), or None where the suite runs at one thread count only or a run failed."""
    if 1 not in threads or max(threads) == 1:
        return None
    times = {}
    for count in (1, max(threads)):
        done = subprocess.run([sys.executable, "-m", "scfusion_ti.bench.thread_reference", str(count)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            return None
        times[count] = float(done.stdout.split()[-1])
    return times[1] / times[max(threads)]


def _ratio_cell(value: Optional[float], met: bool, suffix: str = "") -> str:
    if value is None:
        return ""
    colour = "green" if met else "red"
    return f"[{colour}]{value:.2f}{suffix}[/{colour}]"


def suite_table(rows: list[SuiteRow]) -> Table:
    """Scan kind x threads x {ours, Open3D, OctoMap}, with the ratios, blocks per frame and memory."""
    table = Table(title="speed frontend-suite: per frame, medians (ti.sync included)", title_justify="left")
    for name in ("scan", "threads", "ours ms", "Open3D ms", "OctoMap ms", "ours/Open3D", "passes", "OctoMap/ours",
                 "blocks/frame ours", "blocks/frame Open3D", "bytes/voxel", "steal %", "note"):
        table.add_column(name, justify="left" if name in ("scan", "note") else "right")
    for row in rows:
        if isinstance(row, NotRun):
            threads = "" if row.threads is None else str(row.threads)
            table.add_row(row.kind, threads, "", "", "", "", "", "", "", "", "", "", row.reason)
            continue
        octomap = f"{row.octomap_ms:.1f}" if row.octomap_ms is not None else (row.octomap_missing or "")
        speedup = row.octomap_speedup
        table.add_row(
            row.kind, str(row.threads), f"{row.ours_ms:.2f}", f"{row.open3d_ms:.2f}", octomap,
            _ratio_cell(row.ratio, ratio_met(row.ratio)),
            "" if row.ratio_range is None else f"{row.ratio_range[0]:.2f}-{row.ratio_range[1]:.2f}",
            _ratio_cell(speedup, speedup is not None and octomap_met(speedup), "x"),
            f"{row.ours_blocks_per_frame:.0f}", f"{row.open3d_blocks_per_frame:.0f}", f"{row.bytes_per_voxel:.2f}",
            "" if row.steal_percent is None else f"{row.steal_percent:.1f}",
            f"{row.frames_recorded} recorded frames, cyclic" if row.cyclic else "",
        )
    return table


def _notes(rows: list[SuiteRow], options: SuiteOptions) -> list[str]:
    measured = [row for row in rows if isinstance(row, RunRow) and row.octomap_ms is not None]
    notes = [f"each run: `scfusion speed frontend` (protocol alone), {options.frames} frames decoded ahead; ours and "
             f"Open3D each in a fresh process per pass, {DEFAULT_PASSES} passes in alternating order, the median of the "
             "pass medians; OctoMap after them on some of the same frames; Open3D on as many threads as ours; steal %: "
             "the CPU time the hypervisor took during the run"]
    if measured:
        feeds: dict[tuple[int, int], list[str]] = {}
        for row in measured:
            feeds.setdefault((row.octomap_every, row.octomap_frames), []).append(row.kind)
        which = "; ".join(f"{_one_in(every)} ({count} of {options.frames}) for {', '.join(dict.fromkeys(kinds))}"
                          for (every, count), kinds in feeds.items())
        notes.append(f"OctoMap: inserts {measured[0].octomap_mode}, 1 thread, only some frames: {which}; "
                     "OctoMap/ours: the medians on those same frames")
    for kind in dict.fromkeys(row.kind for row in rows if isinstance(row, RunRow) and row.cyclic):
        recorded = next(row.frames_recorded for row in rows if isinstance(row, RunRow) and row.kind == kind)
        notes.append(f"{kind}: its {recorded} recorded frames fed cyclically, in order, to the same maps until "
                     f"{options.frames} were integrated")
    notes.append("blocks/frame: blocks updated per frame (ours: the surface band and the free space the rays "
                 "cross; Open3D: the truncation band only); bytes/voxel: ours, measured, Taichi's pool included")
    return notes


def print_suite(console: Console, rows: list[SuiteRow], options: SuiteOptions) -> None:
    """The table, its notes, then each target met or missed."""
    console.print(suite_table(rows))
    for note in _notes(rows, options):
        console.print(note)
    for verdict in verdicts(rows):
        console.print(f"{verdict.target}: {_verdict(verdict.met)} ({verdict.detail})")


def _parse_threads(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        counts = []
    if not counts or any(count < 1 for count in counts):
        raise UserError(f"--threads: expected comma-separated thread counts >= 1, e.g. 1,2 (got '{text}')")
    for count in counts:
        check_threads(count, "--threads", zero_means=None)
    return counts


def _parse_kinds(text: Optional[str], known: dict[str, ScanKind]) -> list[ScanKind]:
    if text is None:
        return list(known.values())
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [name for name in names if name not in known]
    if unknown or not names:
        raise UserError(f"--kinds: unknown scan kind '{', '.join(unknown) or text}' (choose from {', '.join(known)})")
    return [known[name] for name in names]


def frontend_suite(
    kinds_text: Optional[str] = typer.Option(
        None, "--kinds", help="Comma-separated scan kinds (default all): walk (sim:0), spin (sim:0 turning on the "
        "spot), fast (sim:0, camera 3x faster), redwood (the shared 5-frame sample, cyclically)."
    ),
    threads_text: str = typer.Option(",".join(map(str, SUITE_THREADS)), "--threads",
                                     help="Comma-separated thread counts (ours and Open3D)."),
    frames: int = typer.Option(SUITE_FRAMES, "--frames", min=2, help="Frames per run."),
    passes: Optional[int] = typer.Option(None, "--passes", min=1,
                                         help=f"Passes per system in each run (default {DEFAULT_PASSES})."),
    redwood: Optional[Path] = typer.Option(
        None, "--redwood", help="The Redwood sample folder (default: ../shared/data/redwood_livingroom_5frames)."
    ),
    no_octomap: bool = typer.Option(False, "--no-octomap", help="Leave OctoMap out (it is slow)."),
    octomap_every: Optional[int] = typer.Option(None, "--octomap-every", min=1,
                                                help="OctoMap integrates every K-th frame (default: about 30)."),
    octomap_mode: str = typer.Option(DISCRETISED, "--octomap-mode", help="discretised or rays (see speed frontend)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the rows and verdicts as JSON here."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Run speed frontend on each scan kind at each thread count (one process each) and print one table.

    Prints scan kind x threads x {ours, Open3D, OctoMap}, the ratios, blocks per frame and bytes per voxel.

    Then the targets: ours / Open3D <= 1 everywhere, ours >= 20x faster than OctoMap, 2 threads >= 1.5x 1.

    Examples:

      scfusion speed frontend-suite

      scfusion speed frontend-suite --kinds walk,redwood --frames 60 --no-octomap
    """
    check_mode(octomap_mode)
    _check_json_path(json_path)
    kinds = _parse_kinds(kinds_text, scan_kinds(redwood or default_redwood()))
    threads = _parse_threads(threads_text)
    options = SuiteOptions(frames, not no_octomap, octomap_every, octomap_mode, config_file, tuple(overrides or ()),
                           passes)
    console = Console(highlight=False, soft_wrap=True)
    console.print(f"speed frontend-suite: {len(kinds)} scan kinds x threads {', '.join(map(str, threads))}; "
                  f"{os.cpu_count()} CPUs, load average {_load_average()}")
    rows = run_suite(console, kinds, threads, options)
    print_suite(console, rows, options)
    reference = thread_reference(threads)
    if reference is not None:
        console.print(f"reference: a compute-bound Taichi kernel (square-root chains, thread_reference.py) runs "
                      f"{reference:.2f}x faster on {max(threads)} threads than on 1 on this machine, in this run")
    console.print(f"load average at the end: {_load_average()}")
    if json_path is not None:
        document = {"rows": [{"type": type(row).__name__, **row.__dict__} for row in rows],
                    "verdicts": [verdict.__dict__ for verdict in verdicts(rows)], "load_average": list(os.getloadavg())}
        json_path.write_text(json.dumps(document, indent=2) + "\n")
    if any(isinstance(row, NotRun) and row.failed for row in rows):
        raise typer.Exit(1)


def register(speed_app: typer.Typer) -> None:
    speed_app.command("frontend")(frontend)
    speed_app.command("frontend-suite")(frontend_suite)
