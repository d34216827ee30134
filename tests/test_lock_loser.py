"""Issue 32, item 5: only the holder of a run folder's lock touches the folder; a run refused by the
lock never removes anything. Before, a loser that believed it had created `--out` (its existence
check ran before the winner's mkdir) removed the folder with the winner's `.staging-PID` in it, and
the winner's commit failed with FileNotFoundError.

Deterministic replays with two processes: the winner (a child process) takes the lock, stages a
file and waits; the loser (this process) is refused, is paused where its cleanup would start while
the winner commits (or before it, while the winner still holds the lock), then cleans up."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.run import folder as run_folder
from scfusion_ti.run.folder import (
    MARKER,
    STAGING_PREFIX,
    RunFolderLock,
    discard_failed_run,
    prepare_run_folder,
    require_complete_run,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
WINNER = """
import sys, time
from pathlib import Path
from scfusion_ti.run.folder import RunFolderLock, StagedOutputs, prepare_run_folder

out, ready, go = (Path(arg) for arg in sys.argv[1:4])
folder, created = prepare_run_folder(out, overwrite=False)
with RunFolderLock(folder):
    staged = StagedOutputs(folder)
    (staged.staging / "map.npz").write_text("the winner's map")
    ready.write_text("created" if created else "found")
    deadline = time.monotonic() + 120
    while not go.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    staged.commit({"status": "complete"})
print("committed")
"""


class Winner:
    """The run that holds the lock, in its own process, stopped between staging and commit."""

    def __init__(self, out: Path, tmp_path: Path) -> None:
        self.ready, self.go = tmp_path / "ready", tmp_path / "go"
        self.process = subprocess.Popen([sys.executable, "-c", WINNER, str(out), str(self.ready), str(self.go)],
                                        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not self.ready.exists():
            assert self.process.poll() is None, self.process.communicate()
            assert time.monotonic() < deadline, "the winner never took the lock"
            time.sleep(0.01)
        self.created = self.ready.read_text() == "created"

    def commit(self) -> None:
        """Let it commit; wait for it to end."""
        self.go.write_text("go")
        stdout, stderr = self.process.communicate(timeout=120)
        assert self.process.returncode == 0 and "committed" in stdout, stderr


@pytest.fixture
def start_winner(tmp_path: Path):
    """Start the winner; whatever the test's outcome, no winner outlives it."""
    started: list[Winner] = []

    def start(out: Path) -> Winner:
        started.append(Winner(out, tmp_path))
        return started[-1]

    yield start
    for winner in started:
        if winner.process.poll() is None:
            winner.process.kill()
            winner.process.communicate()


@pytest.fixture
def removals(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """Every rmtree the folder module does, recorded (and done)."""
    done: list[Path] = []
    real = run_folder.shutil.rmtree

    def recorded(path, *args, **kwargs):
        done.append(Path(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(run_folder.shutil, "rmtree", recorded)
    return done


def _refused(out: Path) -> None:
    with pytest.raises(UserError, match="another scfusion run .* is writing into this folder"):
        with RunFolderLock(out):
            pass


def _winner_committed(out: Path) -> None:
    assert (out / "map.npz").read_text() == "the winner's map"
    assert require_complete_run(out)["status"] == "complete"
    assert not any(path.name.startswith(STAGING_PREFIX) for path in out.iterdir())


def test_the_replay_of_issue_32_a_loser_that_believed_it_created_the_folder(tmp_path: Path, start_winner,
                                                                            removals: list[Path]) -> None:
    out = tmp_path / "run"
    winner = start_winner(out)
    assert winner.created
    _refused(out)
    # The loser's existence check ran before the winner's mkdir: it believes it created the folder.
    discard_failed_run(out, created=True)
    assert removals == [] and any(path.name.startswith(STAGING_PREFIX) for path in out.iterdir())
    winner.commit()
    _winner_committed(out)


def test_a_loser_paused_before_its_cleanup_while_the_winner_commits(tmp_path: Path, start_winner, removals: list[Path],
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    winner = start_winner(out)
    _refused(out)
    real = run_folder._lock_if_free

    def paused(folder: Path):  # the winner commits and ends while the loser is stopped here
        winner.commit()
        return real(folder)

    monkeypatch.setattr(run_folder, "_lock_if_free", paused)
    discard_failed_run(out, created=True)
    assert removals == []  # the lock was free by then, but the folder holds the winner's outputs
    _winner_committed(out)


def test_a_loser_paused_after_its_lock_check_removes_nothing(tmp_path: Path, start_winner, removals: list[Path],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    winner = start_winner(out)
    _refused(out)
    real = run_folder._lock_if_free
    answers = []

    def paused(folder: Path):  # refused while the winner holds the lock; the winner commits after
        answer = real(folder)
        answers.append(answer)
        winner.commit()
        return answer

    monkeypatch.setattr(run_folder, "_lock_if_free", paused)
    discard_failed_run(out, created=True)
    assert answers == [None] and removals == []
    _winner_committed(out)


def test_only_one_of_two_runs_creates_a_new_out(tmp_path: Path) -> None:
    out = tmp_path / "new" / "run"
    first, second = prepare_run_folder(out, overwrite=False), prepare_run_folder(out, overwrite=False)
    assert first == (out, True) and second == (out, False)


def test_the_run_that_really_created_the_folder_but_lost_the_lock_removes_nothing(tmp_path: Path, start_winner,
                                                                                  removals: list[Path]) -> None:
    out = tmp_path / "run"
    _, created = prepare_run_folder(out, overwrite=False)  # this run makes the folder ...
    assert created
    winner = start_winner(out)  # ... the other one finds it empty and takes the lock first
    assert not winner.created
    _refused(out)
    discard_failed_run(out, created=True)
    assert removals == [] and any(path.name.startswith(STAGING_PREFIX) for path in out.iterdir())
    winner.commit()
    _winner_committed(out)


def test_a_run_that_could_not_start_still_cleans_up_its_own_folder(tmp_path: Path, removals: list[Path]) -> None:
    out = tmp_path / "run"
    _, created = prepare_run_folder(out, overwrite=False)
    with RunFolderLock(out):
        pass  # it failed after taking the lock, and left it
    discard_failed_run(out, created)
    assert removals == [out] and not out.exists()


def test_a_lock_on_a_folder_removed_meanwhile_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A run that opened the lock file just before the folder's creator removed it must not write on.
    out = tmp_path / "run"
    out.mkdir()
    real = run_folder.fcntl.flock

    def removed_first(fd: int, operation: int) -> None:
        run_folder.shutil.rmtree(out)
        out.mkdir()  # and another run made it again: the lock file we hold is not the one there
        real(fd, operation)

    monkeypatch.setattr(run_folder.fcntl, "flock", removed_first)
    with pytest.raises(UserError, match="the run folder was removed while this run started"):
        RunFolderLock(out).__enter__()
    monkeypatch.undo()
    with RunFolderLock(out):
        assert (out / run_folder.LOCK_FILE).is_file() and not (out / MARKER).exists()
