"""Failures are loud (issue 30 item 3): a run that integrates no frame (a wrong --depth-scale) or
whose semantic completion failed (every sub-map failed, or the worker's processes exited) exits
non-zero with one line saying why, and its summary.md and run.json say so too; the Python side
reads the same verdict from `SCFusion.completion_status` (backend/stats.py, CompletionStatus)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.backend.stats import CompletionStatus

pytestmark = pytest.mark.slow  # every case here is a long end-to-end run (make test-fast skips them)

RUN_FAILED_EXIT = 1  # runners/run_cmd.py


def _dies_at_start():  # a worker process that exits while building its completer
    os._exit(3)


def _cannot_load():  # a worker process whose network cannot load there
    raise RuntimeError("no weights here")


class RecipeOnly:
    """What load_network returns, reduced to what the owner uses: a recipe the worker processes
    rebuild the completer from (module level, so that they can import it)."""

    arch, variant, width, info, engine_name = "paper", "full", 1.0, None, "torch"

    def __init__(self, recipe) -> None:
        self.recipe = recipe

    def complete(self, submap: np.ndarray):
        raise AssertionError("the owner never runs a process worker's completer")


def test_the_status_by_hand() -> None:
    assert CompletionStatus().failure is None and CompletionStatus().ok  # mapping only
    working = CompletionStatus(enabled=True, submaps_completed=5, submaps_failed=2, last_error="ValueError: x")
    assert working.failure is None  # some failures among completed boxes: counted, not a failure
    every = CompletionStatus(enabled=True, submaps_failed=4, last_error="RuntimeError: boom")
    assert every.failure == "every sub-map sent to the completion worker failed (4): RuntimeError: boom"
    gone = CompletionStatus(enabled=True, submaps_completed=1, worker_problem="the completion worker process "
                            "exited (code -9)")
    assert gone.failure == "the completion worker process exited (code -9) (1 sub-maps completed, 0 failed)"
    assert not gone.ok


def test_a_system_whose_every_box_fails_says_so_in_its_completion_status(taichi_cpu) -> None:
    from scfusion_ti.config import load_config
    from scfusion_ti.geometry import world_to_map_for_up
    from scfusion_ti.mapping import OccupancyMap
    from scfusion_ti.pipeline import SCFusion
    from scfusion_ti.sensor.frame import Frame
    from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
    from test_pipeline_worker import FakeCompleter
    from test_run_command import HEIGHT, WIDTH, K

    room = box_room()
    frames = [Frame(i, i / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
              for i, pose in enumerate(orbit_trajectory(3))]
    config = load_config(overrides=["map.extent=[12.8, 6.4, 12.8]", "pipeline.sync_completion=true",
                                    "pipeline.worker=thread"])
    occupancy_map = OccupancyMap.around_camera(config.map, frames[0].pose, world_to_map_for_up("z"))
    with SCFusion(config, occupancy_map, floor_height=0.0, completer=FakeCompleter(fail_first=1000)) as system:
        for frame in frames:
            system.integrate(frame)
        system.finish()
        status = system.completion_status
    assert status.enabled and status.submaps_completed == 0 and status.submaps_failed >= 1
    assert status.failure.startswith("every sub-map sent to the completion worker failed (")
    assert "RuntimeError: fake network exploded" in status.failure
    assert system.completion_status == status  # still readable after the with block closed it


def _error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def test_a_run_that_integrates_no_frame_exits_non_zero_with_the_reason(tmp_path: Path) -> None:
    from test_run_command import scfusion_process, write_room_sequence

    sequence = write_room_sequence(tmp_path / "scan")  # millimetres, read as metres below: 1000x too far
    out = tmp_path / "run"
    done = scfusion_process("run", str(sequence), "--no-completion", "--depth-scale", "1", "--out", str(out),
                            "--no-progress")
    assert done.returncode == RUN_FAILED_EXIT, done.stderr[-3000:]
    [line] = _error_lines(done.stderr)
    assert line.startswith("error: the run failed: no frame was integrated (10 fused nothing: "), line
    assert "the depth is probably in other units; pass --depth-scale" in line  # the units check's advice
    assert done.stderr.rstrip().splitlines()[-1] == line  # the last word
    assert "**failed**: no frame was integrated" in (out / "summary.md").read_text()
    marker = json.loads((out / "run.json").read_text())
    assert marker["status"] == "complete" and marker["failure"].startswith("no frame was integrated")


def test_a_good_run_has_no_failure(tmp_path: Path) -> None:
    from test_run_command import scfusion_process, write_room_sequence

    sequence = write_room_sequence(tmp_path / "scan")
    out = tmp_path / "run"
    done = scfusion_process("run", str(sequence), "--no-completion", "--out", str(out), "--no-progress")
    assert done.returncode == 0 and not _error_lines(done.stderr), done.stderr[-3000:]
    assert json.loads((out / "run.json").read_text())["failure"] is None
    assert "**failed**" not in (out / "summary.md").read_text()


@pytest.mark.parametrize("recipe, expected", [
    (_dies_at_start, "semantic completion failed: all 2 completion worker processes exited: the completion "
                     "worker process exited (code 3) (0 sub-maps completed, "),
    (_cannot_load, "semantic completion failed: every sub-map sent to the completion worker failed ("),
], ids=["worker-dies", "network-cannot-load"])
def test_a_run_whose_completion_worker_fails_exits_non_zero_with_one_line(
    taichi_cpu, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, recipe, expected: str
) -> None:
    from typer.testing import CliRunner

    from runners.cli import app
    from test_run_command import write_room_sequence

    sequence = write_room_sequence(tmp_path / "scan")
    monkeypatch.setattr("scfusion_ti.run.session.load_network",
                        lambda config: (RecipeOnly(recipe), config, "a network that fails in its worker"))
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", str(sequence), "--sync-completion", "--out", str(out), "--no-progress"])
    assert result.exit_code == RUN_FAILED_EXIT, result.output[-3000:]
    [line] = _error_lines(result.output)
    assert line.startswith(f"error: the run failed: {expected}"), line
    if recipe is _cannot_load:
        assert "could not load its network: RuntimeError: no weights here" in line
    assert f"**failed**: {expected}" in (out / "summary.md").read_text()
    assert json.loads((out / "run.json").read_text())["failure"].startswith(expected)
