"""`scfusion benchmark`: the paper's table 2 on held-out simulated rooms, resumable and parallel."""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import typer

from runners.options import SetOverrides, resolve_config
from scfusion_ti.errors import UserError

RESULTS_BEGIN = "<!-- benchmark:{protocol}:begin -->"
RESULTS_END = "<!-- benchmark:{protocol}:end -->"


def benchmark(
    out: Path = typer.Option(..., "--out", help="Folder for every run (resumable: finished runs are kept)."),
    rooms: Optional[int] = typer.Option(None, "--rooms", help="Rooms per protocol (default: 20 skip-frame, 5 stream)."),
    workers: int = typer.Option(2, "--workers", help="Runs in parallel (separate processes)."),
    protocol: str = typer.Option("both", "--protocol", help="skip, stream, live, or both (skip and stream)."),
    first_seed: int = typer.Option(0, "--first-seed", help="First held-out room seed (0..999; training uses >= 1000)."),
    methods: Optional[list[str]] = typer.Option(
        None, "--method", help="Only these methods (repeatable): mapping, naive, ours_no_crf, ours, ours_grid."
    ),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Network weights (default: shipped)."),
    results: Optional[Path] = typer.Option(
        None, "--results", help="Also write each table into this Markdown file (e.g. docs/RESULTS.md)."
    ),
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Run mapping only, naive fusion, ours without CRF, ours, and ours with grid covering on the same
    frames of held-out rooms (with --sync-completion; `--protocol live`: replayed at 30 Hz, asynchronous,
    one run at a time), score each room against its ground truth,
    and write the table in the layout of the paper's table 2 (summed confusions over the rooms).

    Examples:

      scfusion benchmark --out runs/benchmark --workers 2 --results docs/RESULTS.md

      scfusion benchmark --out /tmp/b --protocol skip --rooms 2 --method mapping --method ours

      scfusion benchmark --out runs/crf_w1 --protocol skip --method ours --set crf.weight=1

    Each --set reaches every run alike; give such a study its own --out (finished runs are kept).
    """
    from scfusion_ti.evaluation.benchmark import METHODS, METHODS_BY_KEY, PROTOCOLS, PROTOCOLS_BY_KEY, plan_jobs

    chosen_protocols = (tuple(p for p in PROTOCOLS if p.sync) if protocol == "both"
                        else (_lookup(PROTOCOLS_BY_KEY, protocol, "--protocol"),))
    chosen_methods = tuple(_lookup(METHODS_BY_KEY, key, "--method") for key in methods) if methods else METHODS
    if workers < 1:
        raise UserError(f"--workers must be at least 1 (got {workers})")
    if checkpoint is not None and not checkpoint.is_file():
        raise UserError(f"{checkpoint}: checkpoint not found")
    settings = tuple(overrides or ())
    resolve_config(None, list(settings))  # a bad --set fails here, not in every run
    command = shlex.join(["scfusion", *sys.argv[1:]])
    failed = []
    for chosen in chosen_protocols:
        count = rooms if rooms is not None else chosen.default_rooms
        if count < 1 or first_seed < 0 or first_seed + count > 1000:
            raise UserError("--rooms/--first-seed: held-out seeds are 0..999 and at least one room is needed")
        seeds = list(range(first_seed, first_seed + count))
        _render_recordings(chosen, seeds)
        jobs = plan_jobs(chosen, seeds, chosen_methods)
        if not chosen.sync and workers > 1:
            typer.echo("live protocol: one run at a time (parallel runs would take each other's CPU)", err=True)
        failed += _run_jobs(jobs, out, workers if chosen.sync else 1, checkpoint, settings)
        table = _write_tables(chosen, jobs, out, command)
        typer.echo(table)
        if results is not None:
            _update_results(results, chosen.key + "".join(f" {o}" for o in settings), table)
    if failed:
        raise UserError(f"{len(failed)} run(s) failed, see their run.log: " + ", ".join(map(str, failed[:5])))


def _lookup(table: dict, key: str, flag: str):
    if key not in table:
        raise UserError(f"{flag}: unknown '{key}' (expected one of {', '.join(table)})")
    return table[key]


def _render_recordings(protocol, seeds: list[int]) -> None:
    """Render each room's recording once, before the runs, so parallel runs never race on the cache."""
    from sim_sensor.cache import recording_for

    for seed in seeds:
        recording_for(seed, protocol.trajectory_frames, True, every=protocol.every)


def _run_jobs(jobs: list, out: Path, workers: int, checkpoint: Optional[Path], overrides: tuple[str, ...]) -> list[Path]:
    from tqdm import tqdm

    from scfusion_ti.evaluation.benchmark import CONFUSIONS_FILE

    pending = [job for job in jobs if not (job.folder(out) / CONFUSIONS_FILE).is_file()]
    failed: list[Path] = []
    with ThreadPoolExecutor(max_workers=workers) as pool, tqdm(
        total=len(jobs), initial=len(jobs) - len(pending), desc="benchmark runs", unit="run", file=sys.stderr
    ) as bar:
        for folder, ok in pool.map(lambda job: _run_one(job, out, checkpoint, overrides), pending):
            if not ok:
                failed.append(folder)
            bar.update()
    return failed


def _run_one(job, out: Path, checkpoint: Optional[Path], overrides: tuple[str, ...]) -> tuple[Path, bool]:
    """One `scfusion run` in its own process (Taichi and torch state never shared), then its scores."""
    from scfusion_ti.evaluation.benchmark import CONFUSIONS_FILE, save_confusions
    from scfusion_ti.evaluation.scene import load_ground_truth, load_map_prediction, scene_confusions

    folder = job.folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    arguments = [sys.executable, "-m", "runners.cli", *job.run_arguments(folder, checkpoint, overrides)]
    start = time.perf_counter()
    with open(folder / "run.log", "w") as log_file:
        log_file.write(shlex.join(arguments) + "\n")
        log_file.flush()
        status = subprocess.run(arguments, stdout=log_file, stderr=subprocess.STDOUT, env=_child_env()).returncode
    if status != 0:
        return folder, False
    mode = "naive" if job.method.key == "naive" else "gated"
    confusions = scene_confusions(load_ground_truth(folder / "gt_voxels.npz"), load_map_prediction(folder / "map.npz", mode))
    save_confusions(folder / CONFUSIONS_FILE, confusions)
    (folder / "benchmark_job.json").write_text(json.dumps({"seconds": time.perf_counter() - start}))
    return folder, True


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def _write_tables(protocol, jobs: list, out: Path, command: str) -> str:
    """The protocol's table over every finished room, written beside the runs; returns the Markdown."""
    from scfusion_ti.evaluation.benchmark import CONFUSIONS_FILE, load_confusions, total_confusions
    from scfusion_ti.evaluation.scene import scene_scores, table2_markdown

    scores, rooms = {}, {}
    for method in dict.fromkeys(job.method for job in jobs):
        parts = [load_confusions(job.folder(out) / CONFUSIONS_FILE) for job in jobs
                 if job.method == method and (job.folder(out) / CONFUSIONS_FILE).is_file()]
        if parts:
            scores[method.label] = scene_scores(total_confusions(parts))
            rooms[method.label] = len(parts)
    if not scores:
        raise UserError(f"{out}: no run of the {protocol.key} protocol finished")
    seeds = sorted({job.seed for job in jobs})
    header = (
        f"Protocol: {protocol.label}; rooms {seeds[0]}..{seeds[-1]} ({len(seeds)}; runs finished per method: "
        f"{', '.join(f'{k} {v}' for k, v in rooms.items())}); "
        f"{'all with --sync-completion' if protocol.sync else f'all live at {protocol.rate_hz:g} Hz, one at a time'}.\n"
        f"Command: `{command}`  \nMachine: {_machine()}; date: {time.strftime('%Y-%m-%d %H:%M %Z')}.\n"
    )
    table = header + "\n" + table2_markdown(scores) + "\n"
    (out / f"{protocol.key}_table.md").write_text(table)
    (out / f"{protocol.key}_scores.json").write_text(json.dumps({"rooms": rooms, "scores": scores}, indent=2))
    return table


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _update_results(path: Path, protocol_key: str, table: str) -> None:
    """Replace (or append) the protocol's marked section of a Markdown file."""
    begin, end = RESULTS_BEGIN.format(protocol=protocol_key), RESULTS_END.format(protocol=protocol_key)
    text = path.read_text() if path.is_file() else ""
    block = f"{begin}\n{table}{end}"
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + f"\n\n{block}\n"
    path.write_text(text)


def register(app: typer.Typer) -> None:
    app.command("benchmark")(benchmark)
