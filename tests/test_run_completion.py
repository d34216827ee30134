"""`scfusion run` with semantic completion (the default) and `scfusion profile`, end to end on the
tiny analytic-room export (160x120, 10 frames) with the shipped weights: the run folder's files,
every stage timed, the back-end flags, and Ctrl-C while the worker runs.

Every run is a fresh process, as users run it (and so this module adds no map to the test process);
Ctrl-C is a real SIGINT in the middle of a 5 Hz playback."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from runners import run_cmd
from scfusion_ti.completion.predictor import SHIPPED_CHECKPOINT
from test_run_command import (
    FRAMES,
    REPO_ROOT,
    RUN_FILES,
    check_timings_schema,
    scfusion_process,
    write_room_sequence,
)

pytestmark = pytest.mark.slow  # every case here is a long end-to-end run (make test-fast skips them)

BACKEND_STAGES = ("submap_extraction", "completion", "submap_fusion", "crf")


@pytest.fixture(scope="module")
def room_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_room_sequence(tmp_path_factory.mktemp("room") / "scan")


def test_a_completed_run_writes_every_output_and_times_every_stage(room_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = scfusion_process("run", str(room_sequence), "--sync-completion", "--crf", "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "Semantic scene completion" in done.stdout and "sub-maps completed" in done.stdout
    assert "views.png" in done.stdout and "latency.png" in done.stdout
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    completed = timings["completion"]["submaps"]
    assert completed >= 1 and timings["completion"]["worker_errors"] == 0
    assert timings["frames"] == {
        "received": FRAMES, "integrated": FRAMES, "empty": 0, "dropped": 0, "rejected": 0, "skipped": 0,
        "upstream_dropped": 0,
    }
    for stage in BACKEND_STAGES:
        assert timings["stages"][stage]["count"] == completed and timings["stages"][stage]["mean_ms"] > 0
    with np.load(out / "map.npz") as arrays:
        assert ((arrays["state"] == 2) & ~arrays["observed"]).any() and arrays["label"].any()
        assert (arrays["completion_stamp"] >= 0).any()
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["pipeline"]["completion"] is True and config["pipeline"]["sync_completion"] is True
    summary = (out / "summary.md").read_text()
    assert "synchronous completion" in summary and "sub-maps completed" in summary
    assert "| CRF regularization |" in summary


def test_back_end_flags_reach_the_run(room_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = scfusion_process("run", str(room_sequence), "--sync-completion", "--no-crf", "--fusion", "naive",
                            "--covering", "grid", "--checkpoint", str(SHIPPED_CHECKPOINT), "--frames", "3",
                            "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    timings = json.loads((out / "timings.json").read_text())
    assert timings["completion"]["submaps"] >= 1
    assert timings["stages"]["crf"] == {"mean_ms": 0.0, "std_ms": 0.0, "p95_ms": 0.0, "count": 0}
    config = yaml.safe_load((out / "config.yaml").read_text())
    chosen = (config["crf"]["enabled"], config["fusion"]["mode"], config["submap"]["covering"])
    assert chosen == (False, "naive", "grid")
    assert config["network"]["checkpoint"] == str(SHIPPED_CHECKPOINT.resolve())
    with np.load(out / "map.npz") as arrays:
        assert arrays["naive_label"].any() and not arrays["label"].any()


def run_until_frames_then_ctrl_c(args: list[str], frames_before: int,
                                 sent: int = signal.SIGINT) -> subprocess.CompletedProcess:
    """`scfusion run ARGS` in a fresh process, sent `sent` (default SIGINT, what Ctrl-C sends) once
    its progress bar shows `frames_before` frames integrated."""
    process = subprocess.Popen([sys.executable, "-m", "runners.cli", "run", *args], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               env={**os.environ, "COLUMNS": "200"})
    progress = bytearray()
    reached = threading.Event()

    def watch() -> None:
        while chunk := process.stderr.read1(4096):
            progress.extend(chunk)
            counts = [int(n) for n in re.findall(rb"mapping:.*?(\d+)/\d+", bytes(progress))]
            if counts and max(counts) >= frames_before:
                reached.set()

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        assert reached.wait(240), progress.decode(errors="replace")[-2000:]
        process.send_signal(sent)
        stdout, _ = process.communicate(timeout=240)
    finally:
        process.kill()
    watcher.join(10)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout.decode(), progress.decode())


def test_ctrl_c_with_completion_on_still_writes_complete_outputs(room_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    # 5 Hz playback: two seconds of frames, time enough to interrupt in the middle.
    done = run_until_frames_then_ctrl_c([str(room_sequence), "--rate", "5", "--out", str(out)], frames_before=3)
    assert done.returncode == run_cmd.INTERRUPTED_EXIT, done.stderr[-2000:]
    assert "interrupted" in done.stdout
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    assert 3 <= timings["frames"]["integrated"] < FRAMES and timings["completion"]["worker_errors"] == 0
    assert "interrupted" in (out / "summary.md").read_text()


@pytest.mark.parametrize("sent", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_stop_the_run_cleanly_with_complete_outputs(
    room_sequence: Path, tmp_path: Path, sent: signal.Signals
) -> None:
    out = tmp_path / "run"
    done = run_until_frames_then_ctrl_c([str(room_sequence), "--no-completion", "--rate", "5", "--out", str(out)],
                                        frames_before=3, sent=sent)
    assert done.returncode == 128 + sent, done.stderr[-2000:]  # 143, 129: as the shell reports the signal
    assert f"interrupted ({sent.name})" in done.stdout
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)  # the frame counts add up after the stop too
    assert 3 <= timings["frames"]["integrated"] < FRAMES
    marker = json.loads((out / "run.json").read_text())
    assert (marker["status"], marker["stopped_by"], marker["frames"]) == ("interrupted", sent.name, timings["frames"])
    assert f"interrupted** ({sent.name})" in (out / "summary.md").read_text()


def test_profile_reports_each_setting(room_sequence: Path) -> None:
    done = scfusion_process("profile", str(room_sequence), "--frames", "6", "--voxel", "0.05", "--voxel", "0.08")
    assert done.returncode == 0, done.stderr
    for setting in ("320x240", "640x480"):
        assert done.stdout.count(setting) >= 1, done.stdout
    assert done.stdout.count("0.05") >= 2 and done.stdout.count("0.08") >= 2
    assert "holds" in done.stdout.lower() and "decoded before the runs" in done.stdout


@pytest.mark.slow
def test_profile_finds_the_highest_rate_per_swept_setting_with_its_runs_table_and_plot(
    room_sequence: Path, tmp_path: Path
) -> None:
    # One search (a sweep of one value) serves both the max-rate report and the sweep's outputs: each
    # search is a dozen live runs in a fresh process, the slowest kind of test here.
    out, plot = tmp_path / "sweep.json", tmp_path / "sweep.png"
    done = scfusion_process("profile", str(room_sequence), "--find-max-rate", "--frames", "6", "--size", "160x120",
                            "--sweep", "speed=2", "--range-repeats", "2", "--json", str(out), "--plot", str(plot))
    assert done.returncode == 0, done.stderr
    assert "front-end (no frame dropped, p95 within the frame budget)" in done.stdout
    assert "Highest sustained rate per setting" in done.stdout
    (entry,) = json.loads(out.read_text())
    assert (entry["axis"], entry["value"], entry["width"], entry["height"]) == ("speed", "2", 160, 120)
    runs = {run["rate_hz"]: run for run in entry["runs"]}
    held = entry["front_end_max_hz"]
    if held is not None:  # the rate it reports held in its own run; the failing one above did not
        assert runs[held]["holds_rate"]
    if entry["front_end_failed_hz"] is not None:
        assert not runs[entry["front_end_failed_hz"]]["holds_rate"]
    # The range: repeated runs near the answer; the rate to plan with held in every repeat, and no
    # rate above the range's top held in any run.
    plan, (low, high) = entry["front_end_plan_hz"], entry["front_end_range_hz"]
    trials = {rate: (held, count) for rate, held, count in entry["front_end_range_trials"]}
    if plan is not None:
        assert plan == low <= high and trials[plan] == (2, 2)
        assert all(held == 0 for rate, (held, _) in trials.items() if rate > high)
    assert "plan with" in done.stdout or "no rate near the answer" in done.stdout or "no rate held" in done.stdout
    assert entry["steal_percent"] is None or 0 <= entry["steal_percent"] <= 100
    for run in runs.values():  # each run names its heaviest stage, as the load list's first
        assert run["limited_by"] == run["stage_loads"][0]["stage"]
        assert {load["stage"] for load in run["stage_loads"]} == {"front-end", "input queue", "completion", "reader"}
    assert plot.stat().st_size > 1000
