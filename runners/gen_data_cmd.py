"""`scfusion gen-data --rooms N --out DIR`: skip-frame training sub-maps from procedural rooms."""

from __future__ import annotations

import logging
import shlex
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import numpy as np
import typer

from runners.options import ConfigFile, ExecutorKind, RayAddress, SetOverrides
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.errors import UserError
from scfusion_ti.executors import make_executor
from scfusion_ti.labels import NAMES
from scfusion_ti.limits import check_trajectory_frames
from sim_sensor.families import FAMILY_NAMES

if TYPE_CHECKING:
    from scfusion_ti.datagen import DatasetSummary

log = logging.getLogger("scfusion")

# Seeds below this are the demo's (`sim:0`) and the scene benchmark's; training data stays above.
RESERVED_SEEDS = 1000
# The v2 family training never sees: small, low, cluttered rooms with bunk beds and stools
# (sim_sensor.families), the proportions least like the other families'.
DEFAULT_HELDOUT_FAMILY = "compact"
# More rooms than a generation could render in years; the seeds are listed up front.
MAX_ROOMS = 1_000_000


def gen_data(
    rooms: int = typer.Option(..., "--rooms", help="Number of procedural rooms (seeds FIRST .. FIRST + N - 1)."),
    out: Path = typer.Option(..., "--out", help="Folder for manifest.json, shard_NNNNN.npz and gen_stats.json."),
    workers: int = typer.Option(
        1, "--workers", help="Worker processes (one Taichi thread and one renderer each); with --executor ray and "
        "no --ray-address, the CPUs of the Ray instance started here."
    ),
    first_seed: int = typer.Option(
        RESERVED_SEEDS, "--first-seed",
        help=f"First room seed. The default {RESERVED_SEEDS} keeps seeds 0..{RESERVED_SEEDS - 1} (the sim:0 demo "
        "and the scene benchmark) out of training data.",
    ),
    every: int = typer.Option(200, "--every", help="Render and fuse one trajectory frame in K (skip-frame input)."),
    frames: Optional[int] = typer.Option(
        None, "--frames", help="Trajectory length in frames at 30 Hz (default: a full-length scan of the room)."
    ),
    submaps_per_room: int = typer.Option(12, "--submaps-per-room", help="At most this many sub-maps per room."),
    generator: str = typer.Option(
        "v2", "--generator", help="Room generator: v2 (five families of varied rooms) or v1 (the benchmark's rooms)."
    ),
    heldout_family: Optional[str] = typer.Option(
        None, "--heldout-family",
        help=f"v2 only: the family whose rooms go to a 'heldout' split that training never sees "
        f"(default: {DEFAULT_HELDOUT_FAMILY}; 'none' keeps every family in train/val/test).",
    ),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Share of rooms in the val split (by seed)."),
    test_fraction: float = typer.Option(0.1, "--test-fraction", help="Share of rooms in the test split (by seed)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace data already in --out."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar over rooms."),
    executor_kind: str = ExecutorKind,
    ray_address: Optional[str] = RayAddress,
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Render procedural rooms (one frame in --every of a full scan, Kinect noise), fuse them with
    the real front-end, and keep sub-maps (network input and voxelized ground truth on the same
    grid) with at most 95% empty voxels and at least 2 non-empty labels; train / val / test by
    room seed. Same seeds, same data, whatever --workers or --executor. An interrupted generation
    resumes: the same command again keeps the rooms it finished (the data folder's room_cache/).

    Example: scfusion gen-data --rooms 240 --out data/submaps_v1 --workers 2

    On a Ray cluster: scfusion gen-data --rooms 240 --out data/submaps_v1 --executor ray --ray-address HEAD:6379
    """
    _check_arguments(rooms, workers, first_seed, every, frames, submaps_per_room, val_fraction, test_fraction)
    heldout = _heldout_family(generator, heldout_family)
    executor = make_executor(executor_kind, workers, ray_address)
    config = resolve_config(config_file, overrides)
    _prepare(out, overwrite)
    from scfusion_ti.datagen import RoomSettings, generate_dataset  # Taichi and pyrender load only for this command

    command = _command_line(rooms, first_seed, every, frames, submaps_per_room, val_fraction, test_fraction,
                            config_file, overrides, generator, heldout)
    settings = RoomSettings(every=every, trajectory_frames=frames, submaps_per_room=submaps_per_room,
                            generator=generator)
    seeds = list(range(first_seed, first_seed + rooms))
    summary = generate_dataset(out, seeds, config, settings, workers, val_fraction, test_fraction, command,
                               progress=progress, heldout_family=heldout, executor=executor)
    _report(summary)


def _heldout_family(generator: str, heldout_family: Optional[str]) -> Optional[str]:
    """The held-out family to use: None for v1 rooms or 'none'; a UserError for an unknown name."""
    from sim_sensor.scene import GENERATORS  # trimesh and scipy load only here (no renderer)

    if generator not in GENERATORS:
        raise UserError(f"--generator: unknown '{generator}' (expected {', '.join(GENERATORS)})")
    if generator == "v1":
        if heldout_family not in (None, "none"):
            raise UserError("--heldout-family needs --generator v2 (v1 rooms have no families)")
        return None
    name = DEFAULT_HELDOUT_FAMILY if heldout_family is None else heldout_family
    if name == "none":
        return None
    if name not in FAMILY_NAMES:
        raise UserError(f"--heldout-family: unknown '{name}' (expected one of {', '.join(FAMILY_NAMES)} or none)")
    return name


def _check_arguments(rooms: int, workers: int, first_seed: int, every: int, frames: Optional[int],
                     submaps_per_room: int, val_fraction: float, test_fraction: float) -> None:
    for flag, value in (("--rooms", rooms), ("--workers", workers), ("--every", every),
                        ("--submaps-per-room", submaps_per_room)):
        if value < 1:
            raise UserError(f"{flag} must be at least 1 (got {value})")
    if rooms > MAX_ROOMS:
        raise UserError(f"--rooms must be at most {MAX_ROOMS:,} (got {rooms:,})")
    check_trajectory_frames(frames, "--frames")
    if first_seed < 0:
        raise UserError(f"--first-seed must be >= 0 (got {first_seed})")
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise UserError(
            "--val-fraction and --test-fraction must be in [0, 1) with a sum below 1 "
            f"(got {val_fraction}, {test_fraction})"
        )
    if first_seed < RESERVED_SEEDS:
        log.warning("seeds below %d are the demo's and the scene benchmark's; this data will hold some",
                    RESERVED_SEEDS)


def _prepare(out: Path, overwrite: bool) -> None:
    """Make --out ready: refuse finished data without --overwrite, keep an interrupted generation's rooms."""
    from scfusion_ti.datagen import existing_data, resumable_rooms  # Taichi and pyrender load only for this command

    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    existing = existing_data(out)
    resumable = resumable_rooms(out)
    if existing and not overwrite:
        if resumable is None:
            raise UserError(f"{out}: already holds data ({existing[0].name}); pass --overwrite to replace it")
        typer.echo(f"{out}: resuming an unfinished generation ({resumable} finished rooms kept)", err=True)
        return
    for path in existing:
        if path.is_dir():  # the room cache
            shutil.rmtree(path)
        else:
            path.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{out}: cannot create the folder ({error.strerror})") from None


def _command_line(rooms: int, first_seed: int, every: int, frames: Optional[int], submaps_per_room: int,
                  val_fraction: float, test_fraction: float, config_file: Optional[Path],
                  overrides: Optional[list[str]], generator: str, heldout_family: Optional[str]) -> str:
    """The command with every option that shapes the data spelled out, so that it reproduces the data
    even if defaults change. --out, --workers, --executor and --ray-address are left out: the
    manifest's hash is the data's identity, and neither where it was written nor what wrote it
    changes a byte."""
    words = ["scfusion", "gen-data", "--rooms", rooms, "--first-seed", first_seed,
             "--every", every, "--submaps-per-room", submaps_per_room, "--val-fraction", val_fraction,
             "--test-fraction", test_fraction, "--generator", generator]
    words += ["--heldout-family", heldout_family or "none"] if generator != "v1" else []
    words += ["--frames", frames] if frames is not None else []
    words += ["--config", config_file] if config_file is not None else []
    for assignment in overrides or []:
        words += ["--set", assignment]
    return shlex.join(str(word) for word in words)


def _report(summary: "DatasetSummary") -> None:
    seconds = summary.seconds_per_room
    typer.echo(f"wrote {summary.folder} in {summary.wall_seconds:.0f} s "
               f"(manifest sha256 {summary.manifest_sha256[:12]})")
    typer.echo(f"seconds per room (in one worker): mean {seconds.mean():.2f}, median {np.median(seconds):.2f}, "
               f"max {seconds.max():.2f}")
    for split, tally in summary.splits.items():
        unknown = f", {100 * tally.unknown_fraction:.1f}% of input voxels unknown" if tally.voxels else ""
        typer.echo(f"{split}: {len(tally.rooms)} rooms, {tally.submaps} sub-maps, {len(tally.shards)} shards{unknown}")
    train = summary.splits["train"].class_counts
    if train.sum():
        shares = ", ".join(f"{name} {100 * count / train.sum():.2f}%" for name, count in zip(NAMES, train))
        typer.echo(f"train voxels by class: {shares}")
    if summary.failed_rooms:
        typer.echo(f"skipped {len(summary.failed_rooms)} rooms: {sorted(summary.failed_rooms)}", err=True)


def register(app: typer.Typer) -> None:
    app.command("gen-data")(gen_data)
