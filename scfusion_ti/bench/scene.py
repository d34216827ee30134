"""The paper's table 2 on held-out simulated rooms, behind `scfusion accuracy`: each job (a method
on a room, scfusion_ti.bench.scene_plan) runs as its own `scfusion run` process, resumably
(finished runs are kept) and in parallel, is scored against the room's ground truth, and the
protocol's table is written beside the runs and, if asked, into a Markdown file's marked section.
Jobs run in threads here or as Ray tasks (scfusion_ti.executors); a Ray task runs its job in a
temporary folder of its own worker and sends the run folder back, which this process writes.

The command that starts a run is the caller's `launcher` (the CLI, in a fresh interpreter): this
package sits below the command line and does not name it.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

from tqdm import tqdm

from scfusion_ti.bench.scene_plan import (
    CONFUSIONS_FILE,
    METHODS,
    METHODS_BY_KEY,
    PROTOCOLS,
    PROTOCOLS_BY_KEY,
    Job,
    Method,
    Protocol,
    load_confusions,
    save_confusions,
    total_confusions,
)
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import (
    load_ground_truth,
    load_map_prediction,
    scene_confusions,
    scene_scores,
    table2_markdown,
)
from scfusion_ti.executors import Executor, map_unordered
from sim_sensor.recording_spec import RecordingSpec

RESULTS_BEGIN = "<!-- benchmark:{protocol}:begin -->"
RESULTS_END = "<!-- benchmark:{protocol}:end -->"
JOB_FILE = "benchmark_job.json"


def choose(protocol: str, methods: Optional[list[str]]) -> tuple[tuple[Protocol, ...], tuple[Method, ...]]:
    """The protocols of a --protocol key ("both": the synchronous ones) and the methods of --method keys
    (none: all), or a UserError naming the keys there are."""
    chosen_protocols = (tuple(p for p in PROTOCOLS if p.sync) if protocol == "both"
                        else (_lookup(PROTOCOLS_BY_KEY, protocol, "--protocol"),))
    chosen_methods = tuple(_lookup(METHODS_BY_KEY, key, "--method") for key in methods) if methods else METHODS
    return chosen_protocols, chosen_methods


def _lookup(table: dict, key: str, flag: str):
    if key not in table:
        raise UserError(f"{flag}: unknown '{key}' (expected one of {', '.join(table)})")
    return table[key]


def held_out_seeds(protocol: Protocol, rooms: Optional[int], first_seed: int) -> list[int]:
    """`rooms` seeds from `first_seed` (default: the protocol's number of rooms), all held out."""
    count = rooms if rooms is not None else protocol.default_rooms
    if count < 1 or first_seed < 0 or first_seed + count > 1000:
        raise UserError("--rooms/--first-seed: held-out seeds are 0..999 and at least one room is needed")
    return list(range(first_seed, first_seed + count))


def render_recordings(protocol: Protocol, seeds: list[int]) -> None:
    """Render each room's recording once, before the runs, so parallel runs never race on the cache."""
    # Here, not at the top: the simulator (pyrender, OpenGL) loads only when recordings are rendered.
    from sim_sensor.cache import recording_for

    for seed in seeds:
        recording_for(RecordingSpec(seed, protocol.trajectory_frames, True, every=protocol.every))


@dataclass(frozen=True)
class RunOutcome:
    """How a job ended; files: its run folder (relative path to bytes) when it ran elsewhere and
    this process is to write it, None when it ran in its own folder."""

    ok: bool
    files: Optional[dict[str, bytes]] = None


def run_jobs(jobs: list[Job], out: Path, workers: int, checkpoint: Optional[Path], overrides: tuple[str, ...],
             launcher: Sequence[str], executor: Optional[Executor] = None) -> list[Path]:
    """Every job without scores yet, `workers` at a time in threads (or one Ray task each on a ray
    `executor`), with a progress bar on stderr; returns the folders of the runs that failed, in job
    order. Live jobs run one at a time on either executor: parallel runs would take each other's CPU."""
    pending = [job for job in jobs if not (job.folder(out) / CONFUSIONS_FILE).is_file()]
    one_at_a_time = 1 if any(not job.protocol.sync for job in pending) else None
    if executor is not None and executor.kind == "ray":
        task = partial(_run_shipped, checkpoint=_checkpoint_file(checkpoint), overrides=overrides,
                       launcher=tuple(launcher), driver_python=sys.executable)
        results = map_unordered(task, pending, executor, max_in_flight=one_at_a_time)
    else:
        task = partial(_run_here, out=out, checkpoint=checkpoint, overrides=overrides, launcher=tuple(launcher))
        results = map_unordered(task, pending, Executor("local", workers), threads=True, max_in_flight=one_at_a_time)
    failed: list[int] = []
    with closing(results), tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc="benchmark runs", unit="run",
                                file=sys.stderr) as bar:
        for index, outcome in results:
            if outcome.files is not None:
                write_run_folder(pending[index].folder(out), outcome.files)
            if not outcome.ok:
                failed.append(index)
            bar.update()
    return [pending[index].folder(out) for index in sorted(failed)]


def _run_here(job: Job, out: Path, checkpoint: Optional[Path], overrides: tuple[str, ...],
              launcher: Sequence[str]) -> RunOutcome:
    """A job in its own folder under `out`."""
    return RunOutcome(_run_in(job, job.folder(out), checkpoint, overrides, launcher))


def _run_shipped(job: Job, checkpoint: Optional[tuple[str, bytes]], overrides: tuple[str, ...],
                 launcher: Sequence[str], driver_python: str) -> RunOutcome:
    """A Ray worker's side of a job: run it in a temporary folder (the worker shares no filesystem
    with the driver: the checkpoint comes as bytes) and send every file of the run folder back."""
    with tempfile.TemporaryDirectory(prefix="scfusion-benchmark-") as scratch:
        weights = None
        if checkpoint is not None:
            weights = Path(scratch) / checkpoint[0]
            weights.write_bytes(checkpoint[1])
        # The driver's interpreter path means this machine's own (the same install, another path maybe).
        here = [sys.executable if word == driver_python else word for word in launcher]
        folder = Path(scratch) / "run"
        ok = _run_in(job, folder, weights, overrides, here)
        files = {path.relative_to(folder).as_posix(): path.read_bytes()
                 for path in sorted(folder.rglob("*")) if path.is_file()}
    return RunOutcome(ok, files)


def _checkpoint_file(checkpoint: Optional[Path]) -> Optional[tuple[str, bytes]]:
    return None if checkpoint is None else (checkpoint.name, checkpoint.read_bytes())


def write_run_folder(folder: Path, files: dict[str, bytes]) -> None:
    """Write a run folder sent back by a worker; the scores last, since they mark a finished run
    (an interrupted write is run again on resume)."""
    for name in sorted(files, key=lambda name: name == CONFUSIONS_FILE):
        path = folder / name
        assert not Path(name).is_absolute() and ".." not in Path(name).parts, f"unsafe name {name!r} from a worker"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files[name])


def _run_in(job: Job, folder: Path, checkpoint: Optional[Path], overrides: tuple[str, ...],
            launcher: Sequence[str]) -> bool:
    """One `scfusion run` in its own process (Taichi and torch state never shared) writing into
    `folder`, then its scores there; False when the run failed (its run.log says why)."""
    folder.mkdir(parents=True, exist_ok=True)
    arguments = [*launcher, *job.run_arguments(folder, checkpoint, overrides)]
    start = time.perf_counter()
    with open(folder / "run.log", "w") as log_file:
        log_file.write(shlex.join(arguments) + "\n")
        log_file.flush()
        status = subprocess.run(arguments, stdout=log_file, stderr=subprocess.STDOUT, env=_child_env()).returncode
    if status != 0:
        return False
    mode = "naive" if job.method.key == "naive" else "gated"
    confusions = scene_confusions(load_ground_truth(folder / "gt_voxels.npz"), load_map_prediction(folder / "map.npz", mode))
    save_confusions(folder / CONFUSIONS_FILE, confusions)
    (folder / JOB_FILE).write_text(json.dumps({"seconds": time.perf_counter() - start}))
    return True


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def write_tables(protocol: Protocol, jobs: list[Job], out: Path, command: str) -> str:
    """The protocol's table over every finished room, written beside the runs; returns the Markdown."""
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
        f"Command: `{command}`  \nMachine: {machine_description()}; date: {time.strftime('%Y-%m-%d %H:%M %Z')}.\n"
    )
    table = header + "\n" + table2_markdown(scores) + "\n"
    (out / f"{protocol.key}_table.md").write_text(table)
    (out / f"{protocol.key}_scores.json").write_text(json.dumps({"rooms": rooms, "scores": scores}, indent=2))
    return table


def machine_description() -> str:
    """CPU model, core count and Python version, for a table's header."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def update_results(path: Path, protocol_key: str, table: str) -> None:
    """Replace (or append) the protocol's marked section of a Markdown file."""
    begin, end = RESULTS_BEGIN.format(protocol=protocol_key), RESULTS_END.format(protocol=protocol_key)
    text = path.read_text() if path.is_file() else ""
    block = f"{begin}\n{table}{end}"
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + f"\n\n{block}\n"
    path.write_text(text)
