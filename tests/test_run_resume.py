"""`scfusion run SOURCE --resume RUN_DIR --out NEW` (issue 16, item 7): a run continued from a saved
run's map state and last frame ends with the map an uninterrupted run makes, bit for bit, with
completion off and with synchronous completion; what cannot be resumed is a one-line error.

On the analytic room export (test_run_command, 160x120, 10 frames), in-process. The synchronous
case injects a deterministic fake network whose labels depend on the box it is given, and reads
the room with no floor given, so the back-end's floor estimate is resumed too."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners import run_cmd
from runners.cli import app
from scfusion_ti.config import load_config
from scfusion_ti.errors import UserError
from scfusion_ti.run.folder import RunFolderLock, prepare_run_folder
from scfusion_ti.run.resume import read_resume_point
from scfusion_ti.run.session import RunSession
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.scannet import ScanNetReader
from test_run_command import FRAMES, check_timings_schema, write_room_sequence
from test_run_pipeline import INTERRUPT_AFTER, InterruptingReader

STOP_AFTER = INTERRUPT_AFTER  # frames in the first part (InterruptingReader stops after as many)


@pytest.fixture(scope="module")
def room_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_room_sequence(tmp_path_factory.mktemp("room") / "scan")


def cli(*args: str) -> object:
    return CliRunner().invoke(app, ["run", *args, "--no-progress"])


def assert_same_maps(expected: Path, got: Path) -> None:
    for name in ("map_state.npz", "map.npz"):
        with np.load(expected / name) as want, np.load(got / name) as have:
            assert sorted(want.files) == sorted(have.files), name
            for key in want.files:
                np.testing.assert_array_equal(have[key], want[key], err_msg=f"{name}: {key}")


@pytest.mark.slow
def test_a_mapping_only_run_resumed_after_frames_equals_the_uninterrupted_run(
    taichi_cpu, room_sequence: Path, tmp_path: Path
) -> None:
    source = str(room_sequence)
    assert cli(source, "--no-completion", "--out", str(tmp_path / "whole")).exit_code == 0
    assert cli(source, "--no-completion", "--frames", str(STOP_AFTER), "--out", str(tmp_path / "part")).exit_code == 0
    done = cli(source, "--resume", str(tmp_path / "part"), "--out", str(tmp_path / "rest"))
    assert done.exit_code == 0, done.output

    assert_same_maps(tmp_path / "whole", tmp_path / "rest")
    timings = json.loads((tmp_path / "rest" / "timings.json").read_text())
    check_timings_schema(timings)
    assert timings["frames"]["integrated"] == FRAMES - STOP_AFTER  # only the frames after the resume point
    marker = json.loads((tmp_path / "rest" / "run.json").read_text())
    assert marker["resumed_from"]["last_frame"] == STOP_AFTER - 1 and marker["resume"]["last_frame"] == FRAMES - 1
    assert "resumed from" in (tmp_path / "rest" / "summary.md").read_text()
    # the resumed run's config is the saved one: completion stays off without the flag
    assert "mapping only" in done.output


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_same_map(
    taichi_cpu, room_sequence: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    source = str(room_sequence)
    assert cli(source, "--no-completion", "--out", str(tmp_path / "whole")).exit_code == 0
    with monkeypatch.context() as patched:
        patched.setattr(run_cmd, "open_source", lambda src, options, **_: InterruptingReader(Path(src), options))
        stopped = cli(source, "--no-completion", "--out", str(tmp_path / "stopped"))
    assert stopped.exit_code == run_cmd.INTERRUPTED_EXIT, stopped.output
    assert json.loads((tmp_path / "stopped" / "run.json").read_text())["status"] == "interrupted"
    done = cli(source, "--resume", str(tmp_path / "stopped"), "--out", str(tmp_path / "rest"))
    assert done.exit_code == 0, done.output
    assert_same_maps(tmp_path / "whole", tmp_path / "rest")


@dataclass
class Prediction:
    labels: np.ndarray
    confidence: np.ndarray


class BoxDependentCompleter:
    """Labels every unknown voxel with a class and a confidence that depend on how much of the box
    is occupied: a resumed run that extracted different boxes, or at other times, gets other labels."""

    def complete(self, submap: np.ndarray) -> Prediction:
        occupied = int(np.count_nonzero(submap[0] > 0.5))
        label = np.uint8(1 + occupied % 11)
        labels = np.where(submap[1] == 1.0, label, 0).astype(np.uint8)
        return Prediction(labels, np.full(labels.shape, 0.5 + (occupied % 7) / 20, np.float32))


class NoFloorReader(ScanNetReader):
    """The room without the format's floor height: the back-end estimates it from the map."""

    floor_at_world_zero = False


SYNC = ["pipeline.sync_completion=true", "map.extent=[12.8, 6.4, 12.8]", "crf.enabled=true"]


def run_in_process(source: Path, out: Path, options: ReaderOptions, resume: Path | None = None) -> None:
    point = read_resume_point(resume) if resume is not None else None
    config = load_config(point.config if point else None, [] if point else SYNC)
    reader = NoFloorReader(source, options)
    folder, _ = prepare_run_folder(out, overwrite=False)
    with RunFolderLock(folder):
        RunSession(reader, config, folder, str(source), progress=False, completer=BoxDependentCompleter(),
                    resume=point).run()


@pytest.mark.slow
def test_a_run_with_synchronous_completion_resumed_equals_the_uninterrupted_run(
    taichi_cpu, room_sequence: Path, tmp_path: Path
) -> None:
    run_in_process(room_sequence, tmp_path / "whole", ReaderOptions())
    run_in_process(room_sequence, tmp_path / "part", ReaderOptions(frames=STOP_AFTER))
    part = read_resume_point(tmp_path / "part")
    assert part.state["floor"]["height"] is not None  # estimated, and carried over
    run_in_process(room_sequence, tmp_path / "rest", ReaderOptions(start_after=part.last_frame), tmp_path / "part")

    whole = json.loads((tmp_path / "whole" / "timings.json").read_text())
    rest = json.loads((tmp_path / "rest" / "timings.json").read_text())
    assert rest["completion"]["submaps"] > 0 and whole["completion"]["submaps"] > rest["completion"]["submaps"]
    with np.load(tmp_path / "whole" / "map.npz") as arrays:
        assert (arrays["label"] > 0).sum() > 1000  # the fake network's labels are in the map
    assert_same_maps(tmp_path / "whole", tmp_path / "rest")


def make_run(room_sequence: Path, out: Path, *more: str) -> Path:
    done = cli(str(room_sequence), "--no-completion", "--out", str(out), *more)
    assert done.exit_code == 0, done.output
    return out


@pytest.mark.parametrize(
    ("case", "says"),
    [
        ("missing", "--resume folder not found"),
        ("no marker", "incomplete run folder (no run.json"),
        ("same out", "--out must differ from the --resume folder"),
        ("with config", "change values with --set, not --config"),
        ("at the end", "nothing to resume"),
        ("other voxel size", "the config asks for 0.08"),
        ("no map state", "map_state.npz missing"),
    ],
)
def test_what_cannot_be_resumed_is_a_one_line_error(
    taichi_cpu, room_sequence: Path, tmp_path: Path, case: str, says: str
) -> None:
    saved = tmp_path / "saved"
    out = tmp_path / "new"
    args = [str(room_sequence), "--resume", str(saved), "--out", str(out)]
    if case != "missing":
        make_run(room_sequence, saved, *(() if case == "at the end" else ("--frames", "2")))
    if case == "no marker":
        (saved / "run.json").unlink()
    elif case == "same out":
        args[-1] = str(saved)
    elif case == "with config":
        args += ["--config", str(saved / "config.yaml")]
    elif case == "other voxel size":
        args += ["--set", "map.voxel_size=0.08"]
    elif case == "no map state":
        (saved / "map_state.npz").unlink()
    done = cli(*args)
    assert done.exit_code == 1 and isinstance(done.exception, UserError), done.output
    message = str(done.exception)
    assert says in message and "\n" not in message
    assert not (out / "map.npz").exists()
