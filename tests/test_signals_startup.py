"""Stop signals honoured from the first instruction to the last (issue 32, item 3): Ctrl-C at any
moment of `scfusion run`'s start-up exits 130 with one line and no traceback, leaving no folder or
a complete one marked stopped (and resumable); a signal while the outputs are written lets the
writing finish, then the run is marked stopped and exits with the signal's status.

Before, a SIGINT 0.15-0.3 s into a run was a KeyboardInterrupt traceback, one at 0.4-0.5 s was
swallowed by Taichi's import (it imports torch under a bare `except:`), and one during the writing
was ignored: the run went on and exited 0, status complete.

Start-up cases are real processes of the `scfusion` console script on the tiny analytic room
(mapping only: Taichi still imports torch), signalled a given time after the command holds its
signals (seen in /proc: it catches SIGTERM from then on; before that moment only the interpreter's
own start-up runs, none of our code). The writing cases run in-process, the signal sent from the
writing itself."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.run import folder as run_folder
from scfusion_ti.run import session, signals
from scfusion_ti.run.resume import read_resume_point
from scfusion_ti.run.signals import RunStopped, is_scfusion_command
from test_run_command import FRAMES, REPO_ROOT, RUN_FILES, write_room_sequence

CONSOLE_SCRIPT = Path(sys.executable).with_name("scfusion")
SIGTERM_CAUGHT = 1 << (signal.SIGTERM - 1)  # the SigCgt bit that says the command holds its signals


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_room_sequence(tmp_path_factory.mktemp("room") / "scan")


def test_the_scfusion_command_is_told_from_other_processes() -> None:
    python = sys.executable
    assert is_scfusion_command(["/venv/bin/scfusion", "run"], [python, "/venv/bin/scfusion", "run"])
    assert is_scfusion_command(["-m"], [python, "-m", "runners.cli", "run"])
    assert is_scfusion_command(["-m"], [python, "-X", "importtime", "-u", "-mrunners.cli", "run"])
    assert not is_scfusion_command(["/venv/bin/pytest"], [python, "/venv/bin/pytest", "tests"])
    assert not is_scfusion_command(["-c"], [python, "-c", "from scfusion_ti.backend.worker_child import main"])
    assert not is_scfusion_command(["-m"], [python, "-m", "pytest", "runners.cli"])
    assert not is_scfusion_command(["script.py"], [python, "script.py", "-m", "runners.cli"])


def _caught_signals(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return int(line.split()[1], 16)
    return 0


def run_signalled(room: Path, out: Path, delay_s: float, sent: int = signal.SIGINT, module: bool = False,
                  more: tuple[str, ...] = ("--no-completion",)) -> subprocess.CompletedProcess:
    """`scfusion run ROOM --out OUT`, sent `sent` `delay_s` after it holds its signals."""
    command = [sys.executable, "-m", "runners.cli"] if module or not CONSOLE_SCRIPT.exists() else [str(CONSOLE_SCRIPT)]
    process = subprocess.Popen([*command, "run", str(room), "--out", str(out), "--no-progress", *more],
                               cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "COLUMNS": "200"})
    try:
        deadline = time.monotonic() + 60
        while not _caught_signals(process.pid) & SIGTERM_CAUGHT:
            assert process.poll() is None and time.monotonic() < deadline, "the command never held its signals"
            time.sleep(0.002)
        time.sleep(delay_s)
        process.send_signal(sent)
        stdout, stderr = process.communicate(timeout=240)
    finally:
        process.kill()
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def check_stopped_cleanly(done: subprocess.CompletedProcess, out: Path, sent: int) -> str:
    """Exit 128 + the signal, no traceback, and no folder or a complete one marked stopped; what became of it."""
    name = signal.Signals(sent).name
    assert done.returncode == 128 + sent, done.stderr[-3000:]
    assert "Traceback" not in done.stderr and "KeyboardInterrupt" not in done.stderr, done.stderr[-3000:]
    if not out.exists():
        assert "nothing written" in done.stderr, done.stderr[-3000:]
        return "absent"
    marker = json.loads((out / "run.json").read_text())  # a folder there is a whole run folder
    for file_name in RUN_FILES:
        assert (out / file_name).is_file(), file_name
    with np.load(out / "map_state.npz") as arrays:
        assert arrays.files
    point = read_resume_point(out)  # what --resume reads
    if marker["status"] == "complete":  # the signal came after run.json was written: the run is whole
        assert f"stopped ({name}) after the outputs were written" in done.stderr, done.stderr[-3000:]
        return "complete"
    assert (marker["status"], marker["stopped_by"], point.stopped) == ("interrupted", name, True)
    assert f"interrupted** ({name})" in (out / "summary.md").read_text() or "interrupted** (Ctrl-C)" in (
        out / "summary.md").read_text()
    return "stopped"


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.0, 0.1, 0.3, 0.6, 1.2, 2.5])
def test_ctrl_c_at_any_moment_of_the_start_up_exits_130_cleanly(room: Path, tmp_path: Path, delay_s: float) -> None:
    out = tmp_path / "run"
    check_stopped_cleanly(run_signalled(room, out, delay_s), out, signal.SIGINT)


@pytest.mark.slow
@pytest.mark.parametrize(("sent", "delay_s"), [(signal.SIGTERM, 0.2), (signal.SIGHUP, 0.8)], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_at_start_up_exit_with_their_status(room: Path, tmp_path: Path, sent: int,
                                                                delay_s: float) -> None:
    out = tmp_path / "run"
    check_stopped_cleanly(run_signalled(room, out, delay_s, sent), out, sent)


@pytest.mark.slow
def test_python_dash_m_holds_the_signals_as_the_console_script_does(room: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert check_stopped_cleanly(run_signalled(room, out, 0.2, module=True), out, signal.SIGINT) == "absent"


@pytest.mark.slow
def test_ctrl_c_while_the_network_and_its_worker_start(room: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    check_stopped_cleanly(run_signalled(room, out, 2.0, more=()), out, signal.SIGINT)


def test_other_commands_get_the_handlers_back_and_a_held_signal_exits_first(monkeypatch: pytest.MonkeyPatch) -> None:
    """`scfusion config dump` (any command but run): Python's own Ctrl-C again once it starts;
    a signal that came while the command started exits 130 before it does anything."""
    before = {signum: signal.getsignal(signum) for signum in signals.STOP_SIGNALS}
    try:
        held = signals.hold_process_signals()
        assert signal.getsignal(signal.SIGTERM) == held._handle
        done = CliRunner().invoke(app, ["config", "dump"])
        assert done.exit_code == 0 and signals.process_signals() is None
        assert {signum: signal.getsignal(signum) for signum in signals.STOP_SIGNALS} == before

        held = signals.hold_process_signals()
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # recorded only
        done = CliRunner().invoke(app, ["config", "dump"])
        assert done.exit_code == 130 and "stopped (SIGINT) while starting; nothing written" in done.output
        assert "pipeline:" not in done.output
    finally:
        try:
            signals.release_process_signals()
        except RunStopped:
            pass
        for signum, handler in before.items():
            signal.signal(signum, handler)


# --- a signal while the outputs are written: in-process, sent by the writing itself ----------------


def _signal_when_called(monkeypatch: pytest.MonkeyPatch, module: object, name: str, sent: int = signal.SIGINT) -> None:
    real = getattr(module, name)

    def signalling(*args, **kwargs):
        os.kill(os.getpid(), sent)
        time.sleep(0.05)  # the handler runs here: deferred, it only records
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, signalling)


def test_a_signal_while_writing_finishes_the_write_marks_the_run_stopped_and_resumes_to_complete(
    taichi_cpu, room: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, whole, rest = tmp_path / "stopped", tmp_path / "whole", tmp_path / "rest"
    assert CliRunner().invoke(app, ["run", str(room), "--no-completion", "--out", str(whole),
                                    "--no-progress"]).exit_code == 0
    with monkeypatch.context() as patched:
        _signal_when_called(patched, session, "write_views", signal.SIGTERM)
        done = CliRunner().invoke(app, ["run", str(room), "--no-completion", "--out", str(out), "--no-progress"])
    assert done.exit_code == 143, done.output
    for file_name in RUN_FILES:  # every output written whole
        assert (out / file_name).is_file(), file_name
    marker = json.loads((out / "run.json").read_text())
    assert (marker["status"], marker["stopped_by"]) == ("interrupted", "SIGTERM")
    assert marker["frames"]["integrated"] == FRAMES
    assert "interrupted** (SIGTERM)" in (out / "summary.md").read_text()
    for name in ("map.npz", "map_state.npz"):
        with np.load(out / name) as got, np.load(whole / name) as want:
            for key in want.files:
                np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}: {key}")

    # Resumed: no frame is left, so the resumed run writes the same map as a complete run.
    done = CliRunner().invoke(app, ["run", str(room), "--resume", str(out), "--out", str(rest), "--no-progress"])
    assert done.exit_code == 0, done.output
    marker = json.loads((rest / "run.json").read_text())
    assert marker["status"] == "complete" and marker["failure"] is None
    with np.load(rest / "map.npz") as got, np.load(whole / "map.npz") as want:
        for key in want.files:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    # A complete run at its end still has nothing to resume.
    again = CliRunner().invoke(app, ["run", str(room), "--resume", str(rest), "--out", str(tmp_path / "again")])
    assert again.exit_code == 1 and "nothing to resume" in str(again.exception)


def test_a_signal_after_run_json_is_written_keeps_the_run_complete_and_exits_with_its_status(
    taichi_cpu, room: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As in the `scfusion` command, whose handlers are held from its start."""
    out = tmp_path / "run"
    before = {signum: signal.getsignal(signum) for signum in signals.STOP_SIGNALS}
    real_commit = run_folder.StagedOutputs.commit

    def commit_then_signal(self, marker):
        real_commit(self, marker)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)

    monkeypatch.setattr(run_folder.StagedOutputs, "commit", commit_then_signal)
    try:
        signals.hold_process_signals()
        done = CliRunner().invoke(app, ["run", str(room), "--no-completion", "--out", str(out), "--no-progress"])
    finally:
        try:
            signals.release_process_signals()
        except RunStopped:
            pass
        for signum, handler in before.items():
            signal.signal(signum, handler)
    assert done.exit_code == 130, done.output
    assert "stopped (SIGINT) after the outputs were written; the run is complete" in done.output
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
