"""`scfusion sweep`: choose back-end settings (CRF, fusion) on validation rooms, every variant of a room
in one process (scfusion_ti/bench/sweep.py), resumable and parallel over rooms."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import typer
from tqdm import tqdm

from runners.options import SetOverrides
from scfusion_ti.bench.scene_plan import PROTOCOLS_BY_KEY, load_confusions, save_confusions, total_confusions
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.config import replace
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import scene_scores
from scfusion_ti.limits import check_workers
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import open_source
from sim_sensor.recording_spec import RecordingSpec

# Held-out rooms the reported tables use; a sweep never runs on them.
REPORTED_SEEDS = range(0, 20)


def sweep(
    variants_file: Path = typer.Option(..., "--variants", help="Variants, one per line: 'NAME: section.key=value ...'."),
    out: Path = typer.Option(..., "--out", help="Folder for the per-room scores (resumable)."),
    protocol: str = typer.Option("skip", "--protocol", help="skip or stream (as in scfusion accuracy)."),
    first_seed: int = typer.Option(900, "--first-seed", help="First validation room (never 0..19, never >= 1000)."),
    rooms: int = typer.Option(40, "--rooms", help="Validation rooms from --first-seed."),
    workers: int = typer.Option(2, "--workers", help="Rooms in parallel (separate processes)."),
    reference: Optional[str] = typer.Option(None, "--reference", help="Variant the others are compared with per room (default: the first)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Network weights (default: shipped)."),
    overrides: Optional[list[str]] = SetOverrides,
    only_room: Optional[int] = typer.Option(None, "--only-room", hidden=True),
) -> None:
    """Run every variant on every validation room (synchronous completion, the benchmark's protocols and
    scoring) and print a table: mean IoU -s / -f over the rooms' summed confusions, and in how many
    rooms each variant beats the reference.

    Example (the CRF selection of docs/RESULTS.md):

      scfusion sweep --variants docs/crf_variants.txt --out runs/crf_sweep --first-seed 900 --rooms 40
    """
    from scfusion_ti.bench.sweep import crf_options_left_off, parse_variants  # Taichi and torch: this command only

    if not variants_file.is_file():
        raise UserError(f"{variants_file}: variants file not found")
    variants = parse_variants(variants_file.read_text().splitlines())
    chosen = PROTOCOLS_BY_KEY.get(protocol)
    if chosen is None or not chosen.sync:
        raise UserError(f"--protocol: expected skip or stream (got '{protocol}')")
    seeds = list(range(first_seed, first_seed + max(1, min(rooms, 1000))))  # a room count beyond 1000 is refused
    if rooms < 1 or rooms > 1000 or first_seed < 0 or seeds[-1] >= 1000 or set(seeds) & set(REPORTED_SEEDS):
        raise UserError("--first-seed/--rooms: validation rooms must lie in 20..999 (0..19 are reported, "
                        ">= 1000 are training rooms)")
    check_workers(workers, "--workers")
    if checkpoint is not None and not checkpoint.is_file():
        raise UserError(f"{checkpoint}: checkpoint not found")
    settings = list(overrides or ())
    resolve_config(None, settings)
    left_off = crf_options_left_off(variants, settings)
    if left_off:
        raise UserError(f"{variants_file}: {', '.join(left_off)} set CRF options but leave the CRF off (crf.enabled is "
                        "false by default), so they would map as no CRF: add crf.enabled=true")
    if only_room is not None:
        _sweep_one_room(only_room, chosen, variants, out, checkpoint, settings, workers)
        return
    from sim_sensor.cache import recording_for  # pyrender loads only here

    for seed in seeds:  # rendered once, before the parallel rooms, so they never race on the cache
        recording_for(RecordingSpec(seed, chosen.trajectory_frames, True, every=chosen.every))
    failed = _run_rooms(seeds, variants, out / chosen.key, sys.argv[1:], workers)
    table = _table(seeds, variants, out / chosen.key, reference or variants[0].name)
    header = (f"Sweep: {chosen.label}; validation rooms {seeds[0]}..{seeds[-1]}; "
              f"command: `{shlex.join(['scfusion', *sys.argv[1:]])}`; {time.strftime('%Y-%m-%d %H:%M %Z')}\n\n")
    (out / chosen.key / "sweep_table.md").write_text(header + table)
    typer.echo(header + table)
    if failed:
        raise UserError(f"{len(failed)} room(s) failed, see their sweep.log: " + ", ".join(map(str, failed[:5])))


def _room_folder(out: Path, seed: int) -> Path:
    return out / f"room{seed:04d}"


def _run_rooms(seeds: list[int], variants: list, out: Path, argv: list[str], workers: int) -> list[Path]:
    def done(seed: int) -> bool:
        return all((_room_folder(out, seed) / f"{v.name}.npz").is_file() for v in variants)

    def run(seed: int) -> tuple[Path, bool]:
        folder = _room_folder(out, seed)
        folder.mkdir(parents=True, exist_ok=True)
        arguments = [sys.executable, "-m", "runners.cli", *argv, "--only-room", str(seed)]
        with open(folder / "sweep.log", "w") as log_file:
            status = subprocess.run(arguments, stdout=log_file, stderr=subprocess.STDOUT).returncode
        return folder, status == 0 and done(seed)

    pending = [seed for seed in seeds if not done(seed)]
    failed = []
    with ThreadPoolExecutor(max_workers=workers) as pool, tqdm(
        total=len(seeds), initial=len(seeds) - len(pending), desc="sweep rooms", unit="room", file=sys.stderr
    ) as bar:
        for folder, ok in pool.map(run, pending):
            if not ok:
                failed.append(folder)
            bar.update()
    return failed


def _sweep_one_room(seed: int, protocol, variants: list, out: Path, checkpoint: Optional[Path],
                    settings: list[str], workers: int) -> None:
    # Taichi and torch load only for this command
    from scfusion_ti.bench.sweep import sweep_room
    from scfusion_ti.completion.predictor import load_completer

    base = resolve_config(None, settings, "pipeline.sync_completion=true")
    if workers > 1 and base.pipeline.taichi_threads == 0:
        base = replace(base, pipeline={"taichi_threads": 1})  # rooms in parallel share the cores
    if checkpoint is not None:
        base = replace(base, network={"checkpoint": str(checkpoint)})
    folder = _room_folder(out / protocol.key, seed)
    todo = [v for v in variants if not (folder / f"{v.name}.npz").is_file()]
    if not todo:
        return
    reader = open_source(f"sim:{seed}", ReaderOptions(every=protocol.every), frames=protocol.trajectory_frames)
    start = time.perf_counter()
    scores = sweep_room(reader, base, todo, load_completer(base.network, device=base.pipeline.device), Path(reader.root) / "gt_voxels.npz")
    folder.mkdir(parents=True, exist_ok=True)
    for name, confusions in scores.items():
        save_confusions(folder / f"{name}.npz", confusions)
    (folder / "sweep_room.json").write_text(json.dumps({"seconds": time.perf_counter() - start,
                                                        "variants": [v.name for v in todo]}))


def _table(seeds: list[int], variants: list, out: Path, reference: str) -> str:
    names = [v.name for v in variants]
    if reference not in names:
        raise UserError(f"--reference: no variant named '{reference}'")
    per_room = {name: {} for name in names}
    for seed in seeds:
        for name in names:
            path = _room_folder(out, seed) / f"{name}.npz"
            if path.is_file():
                per_room[name][seed] = load_confusions(path)
    lines = ["| variant | settings | rooms | mean IoU -s | mean IoU -f | rooms better than " + reference + " (-s / -f) |",
             "|---|---|---|---|---|---|"]
    reference_scores = {seed: scene_scores(c)["mean_iou"] for seed, c in per_room[reference].items()}
    for variant in variants:
        rooms = per_room[variant.name]
        if not rooms:
            continue
        mean = scene_scores(total_confusions(list(rooms.values())))["mean_iou"]
        common = [seed for seed in rooms if seed in reference_scores]
        room_scores = {seed: scene_scores(rooms[seed])["mean_iou"] for seed in common}
        better = [sum(room_scores[s][key] > reference_scores[s][key] for s in common) for key in ("surface", "filled")]
        settings = " ".join(variant.overrides) or "(base)"
        lines.append(f"| {variant.name} | `{settings}` | {len(rooms)} | {mean['surface']:.3f} | {mean['filled']:.3f} | "
                     f"{better[0]} / {better[1]} of {len(common)} |")
    return "\n".join(lines) + "\n"


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep)
