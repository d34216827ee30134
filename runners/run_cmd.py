"""`scfusion run SOURCE`: reconstruct a recorded sequence or a simulated room into a run folder."""

from __future__ import annotations

import signal
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer
from rich.console import Console

from runners.options import (
    BackendFlags,
    CameraSpeed,
    CheckpointOption,
    ConfigFile,
    Covering,
    CRFSwitch,
    Fusion,
    ReaderFlags,
    ScanPath,
    SetOverrides,
    SimSensor,
    parse_camera_speed,
    parse_scan_path,
    parse_sim_sensor,
    with_reader_options,
)
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.run.folder import RunFolderLock, discard_failed_run, prepare_run_folder
from scfusion_ti.run.resume import ResumePoint, check_resume_target, read_resume_point
from scfusion_ti.run.input_warnings import collect_input_warnings
from scfusion_ti.run.report import completion_line, frames_line, mode_text, rate_text, runtime_table, stop_text
from scfusion_ti.run.signals import RunStopped, StopSignals, process_signals, stop_exit_code
from scfusion_ti.sensor.odometry import OdometryReader, odometry_stage
from scfusion_ti.sensor.registry import open_source
from scfusion_ti.text import printable
from sim_sensor.source import SIM_DEFAULT_FRAMES, sim_seed

# Taichi loads only when a run starts: the CLI imports every command at start-up.
if TYPE_CHECKING:
    from scfusion_ti.run.session import RunResult


class Arch(str, Enum):
    cpu = "cpu"
    cuda = "cuda"


class Viewer(str, Enum):
    rerun = "rerun"


class Colour(str, Enum):
    class_ = "class"
    rgb = "rgb"


INTERRUPTED_EXIT = 130  # the shell's status for Ctrl-C; the outputs are complete all the same
# SIGTERM gives 143 and SIGHUP 129 (128 + the signal's number), outputs complete too.
# A run that went to its end but failed (no frame integrated, or semantic completion failed: every
# sub-map, or the worker's processes): its outputs are written, one line on stderr says why.
# (A user's mistake found before any work is exit 2: runners/cli.py.)
RUN_FAILED_EXIT = 1


def _flag_overrides(backend: BackendFlags, arch: Optional[Arch], threads: Optional[int],
                    colour: Optional[Colour] = None) -> list[str]:
    """The --set assignments of this command's own flags (applied after --config and --set)."""
    more = backend.overrides()
    if colour is not None:
        more.append(f"output.colour={colour.value}")
    if arch is not None:
        more.append(f"pipeline.arch={arch.value}")
    if threads is not None:
        more.append(f"pipeline.taichi_threads={threads}")
    return more


def parse_sim_frames(text: Optional[str], source: str) -> Optional[int]:
    """--sim-frames: a sim: recording's trajectory length (None: a full scan of the room)."""
    if text is None:
        return SIM_DEFAULT_FRAMES
    if sim_seed(source) is None:
        raise UserError("--sim-frames applies to sim:SEED sources only")
    if text == "full":
        return None
    if not text.isdigit() or int(text) < 1:
        raise UserError(f"--sim-frames: expected a number of frames or 'full' (got '{text}')")
    return int(text)


SimFrames = typer.Option(
    None, "--sim-frames", help=f"sim:SEED only: trajectory length in frames at 30 Hz (default {SIM_DEFAULT_FRAMES}), "
    "or 'full' for a whole scan of the room; rendered once into the cache."
)
NoCompletion = typer.Option(False, "--no-completion", help="Mapping only: no semantic completion.")
SyncCompletion = typer.Option(
    False, "--sync-completion", help="Complete every due sub-map before the next frame: deterministic, "
    "not real time (tests and benchmark tables)."
)
FusionOption = typer.Option(None, "--fusion", help="Sub-map fusion: gated (the paper's rules, default) or naive.")
CoveringOption = typer.Option(
    None, "--covering", help="Sub-map covering: frustum (default), grid, or lattice (a global grid whose boxes "
    "overlap by submap.lattice_overlap voxels)."
)


@with_reader_options
def run(
    source: str = typer.Argument(..., help="A recorded sequence (ScanNet export or .sens, TUM, Redwood, 7-Scenes, Replica), or sim:SEED (a simulated room)."),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Write into exactly this folder (refused if not empty, unless --overwrite). "
        "Default: a new runs/<date>-<time> folder, linked as runs/latest."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the run outputs already in --out."),
    resume: Optional[Path] = typer.Option(
        None, "--resume", help="Continue the run in this folder (interrupted or not) from its saved map and its "
        "last frame, with its config.yaml (change values with --set); writes a new --out folder."
    ),
    no_completion: bool = NoCompletion,
    crf: Optional[bool] = CRFSwitch,
    sync_completion: bool = SyncCompletion,
    fusion: Optional[Fusion] = FusionOption,
    covering: Optional[Covering] = CoveringOption,
    checkpoint: Optional[Path] = CheckpointOption,
    rate: float = typer.Option(
        0.0, "--rate", min=0.0, help="Replay at this sensor rate in Hz, dropping frames when the front-end falls "
        "behind; 0: as fast as possible, nothing dropped."
    ),
    arch: Optional[Arch] = typer.Option(None, "--arch", help="Taichi backend (default: pipeline.arch, cpu)."),
    threads: Optional[int] = typer.Option(
        None, "--threads", min=0, help="Taichi CPU threads (default: pipeline.taichi_threads; 0: all cores)."
    ),
    sim_frames: Optional[str] = SimFrames,
    sensor: Optional[str] = SimSensor,
    camera_speed: Optional[float] = CameraSpeed,
    path: Optional[str] = ScanPath,
    reading: ReaderFlags = ReaderFlags(),  # --up ... --pose-topic (runners/options.py)
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    viewer: Optional[Viewer] = typer.Option(
        None, "--viewer", help="Watch the map grow live: rerun spawns the rerun viewer (the rerun extra)."
    ),
    rerun_save: Optional[Path] = typer.Option(
        None, "--rerun-save", help="Record what the viewer shows into this .rrd file (open it with `rerun FILE`)."
    ),
    colour: Optional[Colour] = typer.Option(
        None, "--colour", help="mesh.ply and points.ply colours: class (the class palette) or rgb (the recording's "
        "colour images fused into the map; class colours where no RGB was seen). Default: output.colour, class."
    ),
) -> None:
    """Reconstruct a depth sequence with semantic scene completion and write a run folder: map.npz,
    map_state.npz, mesh.ply, points.ply, config.yaml, timings.json, summary.md, views.png (the map
    before and after completion), latency.png (and gt_voxels.npz for simulated rooms). Ends with
    the runtime table. Ctrl-C stops early and still writes them.

    Examples:

      scfusion run sim:0 --out runs/room0 --rate 30

      scfusion run sim:3 --sync-completion --fusion naive --out runs/room3_naive

      scfusion run ../shared/data/redwood_livingroom_5frames --no-completion

      scfusion run scans/scene0000_00 --every 2 --frames 300 --rate 30 --checkpoint my.pt

      scfusion run sim:3 --sensor realsense_d435 --out runs/room3_d435

      scfusion run sim:3 --no-crf --covering grid --set submap.tau_t=60 --out /tmp/r --overwrite

      scfusion run scans/scene0000_00 --resume runs/stopped --out runs/continued

      scfusion run ../shared/data/redwood_livingroom_5frames --no-completion --colour rgb

      scfusion run depth_only_scan --odometry depth-icp

      scfusion run recording.bag --depth-topic /camera/depth/image_raw --pose-topic tf
    """
    # In the `scfusion` command stop signals are held from its start (scfusion_ti/run/signals.py):
    # recorded, and acted on here between the steps, never inside an import or a half-made folder.
    signals = process_signals() or StopSignals()
    try:
        with signals.deferred():
            from scfusion_ti.run.session import RunSession, ViewerSettings  # Taichi (and torch) load here
        signals.raise_if_stopped()
        backend = BackendFlags(no_completion, crf, sync_completion, fusion, covering, checkpoint)
        point = _resume_point(resume, config_file, out)
        config = resolve_config(point.config if point else config_file, overrides,
                                *_flag_overrides(backend, arch, threads, colour), *reading.odometry_overrides())
        if point is not None and config.odometry.method != "none":
            raise UserError("--resume cannot continue a run with odometry (the tracker's state is not saved): "
                            "run the recording again from its start")
        length = parse_sim_frames(sim_frames, source)
        seen_by = {**parse_sim_sensor(sensor, source), **parse_camera_speed(camera_speed, source),
                   **parse_scan_path(path, source)}
        options = reading.reader_options(start_after=point.last_frame if point else None,
                                         colour=config.output.colour == "rgb", poses=config.odometry.method == "none")
        with collect_input_warnings() as opening, signals.interruptible():
            # Rendering a sim: recording into its cache may take minutes: a signal stops it at once
            # (the cache renames a recording into place only when it is complete).
            reader = odometry_stage(open_source(source, options, frames=length, **seen_by), config.odometry)
        signals.raise_if_stopped()  # one that a library swallowed in there
        with signals.deferred():  # the folder and its lock: made whole, or not at all
            folder, created = prepare_run_folder(out, overwrite)
    except RunStopped as stop:  # nothing written yet
        typer.echo(f"stopped ({stop}) before the run started; nothing written", err=True)
        raise typer.Exit(stop_exit_code(stop.signum)) from None
    console = Console(stderr=False, highlight=False, soft_wrap=True)
    try:
        with RunFolderLock(folder):
            signals.raise_if_stopped()
            console.print(f"scfusion run {printable(source)}: {mode_text(config)}; {rate_text(rate)}; "
                          f"writing {printable(folder)}")
            if isinstance(reader, OdometryReader):
                console.print(reader.describe())
            view = ViewerSettings(spawn=viewer is Viewer.rerun, save=rerun_save)
            result = RunSession(reader, config, folder, source, rate, progress, resume=point, viewer=view,
                                 input_warnings=opening.messages).run()
    except KeyboardInterrupt as stop:  # a stop signal before the first frame: nothing was written
        discard_failed_run(folder, created)
        signum = getattr(stop, "signum", 2)
        typer.echo(f"stopped ({stop or 'SIGINT'}) before the first frame; nothing written", err=True)
        raise typer.Exit(stop_exit_code(signum)) from None
    except BaseException:
        discard_failed_run(folder, created)
        raise
    _print_result(console, result, signals)


def _resume_point(resume: Optional[Path], config_file: Optional[Path], out: Optional[Path]) -> Optional[ResumePoint]:
    if resume is None:
        return None
    if config_file is not None:
        raise UserError("--resume runs with the resumed run's config.yaml; change values with --set, not --config")
    point = read_resume_point(resume)
    check_resume_target(point, out)
    return point


def _print_result(console: Console, result: RunResult, signals: StopSignals) -> None:
    console.print(runtime_table(result.timings, result.stages_off))
    console.print(f"frames: {frames_line(result.timings['frames'], result.facts.skip_reasons)}")
    if not result.facts.mapping_only:
        console.print(f"completion: {completion_line(result.timings['completion'])}")
    if result.facts.colour:
        console.print(f"colour: {result.facts.colour}")
    if result.facts.interrupted:
        console.print(f"interrupted ({stop_text(result.facts.stopped_by)}): the outputs hold the frames integrated "
                      "until then")
    pictures = [name for name in result.facts.outputs if name.endswith(".png")]
    console.print(f"wrote {printable(result.folder)} (summary.md, timings.json, map.npz, mesh.ply, points.ply)")
    if pictures:
        console.print("pictures: " + ", ".join(printable(result.folder / name) for name in pictures))
    if result.facts.interrupted:
        raise typer.Exit(stop_exit_code(signal.Signals[result.facts.stopped_by]))
    if signals.first is not None:  # after run.json was written: the run is complete, the status says the signal
        typer.echo(f"stopped ({signals.name}) after the outputs were written; the run is complete", err=True)
        raise typer.Exit(stop_exit_code(signals.first))
    if result.facts.failure:
        typer.echo(f"error: the run failed: {result.facts.failure} (outputs in {printable(result.folder)})", err=True)
        raise typer.Exit(RUN_FAILED_EXIT)


def register(app: typer.Typer) -> None:
    app.command("run")(run)
