"""The core SCFusion object (stages timed, rejected frames counted, warm-up changes nothing), the
frame loop's drop counting with a slow front-end, and Ctrl-C: a run interrupted after N frames
still writes complete outputs.

The maps are module-wide and reset between tests (cheaper than new ones; the pool in
scfusion_ti/mapping/pool.py makes new ones safe too).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from typer.testing import CliRunner

from runners import run_cmd
from runners.cli import app
from scfusion_ti.config import Config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.pipeline import INPUT_PROCESSING, MAPPING, SCFusion
from scfusion_ti.run.loop import run_frames
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.playback import SensorPlayback
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
from test_run_command import HEIGHT, RUN_FILES, WIDTH, K, check_timings_schema, write_room_sequence

MAPPING_ONLY = replace(Config(), pipeline={"completion": False})
INTERRUPT_AFTER = 4


@pytest.fixture(scope="module")
def room_frames() -> list[Frame]:
    room = box_room()
    return [
        Frame(i, i / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
        for i, pose in enumerate(orbit_trajectory(6))
    ]


def map_around(frames: list[Frame]) -> OccupancyMap:
    return OccupancyMap.around_camera(MAPPING_ONLY.map, frames[0].pose, world_to_map_for_up("z"))


@pytest.fixture(scope="module")
def maps(taichi_cpu, room_frames) -> tuple[OccupancyMap, OccupancyMap]:
    """The system's map and a reference map, both placed around the first camera."""
    return map_around(room_frames), map_around(room_frames)


@pytest.fixture
def system(maps) -> SCFusion:
    for occupancy_map in maps:
        occupancy_map.reset()
    return SCFusion(MAPPING_ONLY, maps[0], floor_height=0.0)


def test_integrate_times_both_stages_and_maps_like_the_map_alone_after_a_warm_up(system, maps, room_frames) -> None:
    reference = maps[1]
    integrator = DepthIntegrator(MAPPING_ONLY.input, MAPPING_ONLY.sensor_model)
    system.warm_up(WIDTH, HEIGHT, K, room_frames[0].pose)
    assert system.map.frame_count == 0 and system.map.num_active_blocks() == 0 and not system.timer.samples
    for frame in room_frames:
        report = system.integrate(frame)
        integrator.integrate(reference, frame.depth, frame.intrinsics, frame.pose)
        assert report.integrated and report.front_end_ms > 0 and report.frame_index == frame.index
    assert system.frames_integrated == len(room_frames) and system.frames_rejected == 0
    assert len(system.timer.samples[INPUT_PROCESSING]) == len(system.timer.samples[MAPPING]) == len(room_frames)
    assert len(system.front_end_ms) == len(room_frames)
    ours, theirs = system.export(), reference.export(MAPPING_ONLY.sensor_model.observed_weight)
    assert (ours["state"] == 2).sum() > 1000
    for key in ("log_odds", "depth_weight", "completion_stamp", "state", "origin"):
        np.testing.assert_array_equal(ours[key], theirs[key])


def test_frames_with_an_unusable_camera_are_rejected_and_change_nothing(system, room_frames) -> None:
    system.integrate(room_frames[0])
    before = system.export()
    frame = room_frames[1]
    bad_cameras = []
    for problem in ("nan_pose", "scaled_pose", "zero_focal"):
        pose, intrinsics = frame.pose.copy(), frame.intrinsics.copy()
        if problem == "nan_pose":
            pose[0, 3] = np.nan
        elif problem == "scaled_pose":
            pose[:3, :3] *= 2
        else:
            intrinsics[0, 0] = 0
        bad_cameras.append(Frame(frame.index, frame.timestamp, frame.depth, intrinsics, pose))
    for bad in bad_cameras:
        report = system.integrate(bad)
        assert not report.integrated and report.rejected and report.front_end_ms == 0
    assert (system.frames_integrated, system.frames_rejected) == (1, len(bad_cameras))
    assert len(system.timer.samples[MAPPING]) == 1  # rejected frames are not timed
    for key in ("log_odds", "depth_weight"):
        np.testing.assert_array_equal(system.export()[key], before[key])


def test_a_slow_front_end_at_a_fixed_rate_drops_and_counts_frames(
    system, room_frames, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = SCFusion.integrate

    def slow_integrate(self, frame):
        time.sleep(0.05)  # 20 Hz at best, against a 200 Hz sensor
        return original(self, frame)

    monkeypatch.setattr(SCFusion, "integrate", slow_integrate)
    frames = room_frames * 2
    loop = run_frames(system, SensorPlayback(frames, rate_hz=200.0, queue_size=1), len(frames), progress=False)
    assert loop.dropped > 0 and loop.delivered + loop.dropped == len(frames)
    assert system.frames_integrated == loop.delivered and not loop.interrupted


def test_rate_zero_drops_nothing_with_the_same_slow_front_end(system, room_frames, monkeypatch) -> None:
    original = SCFusion.integrate
    monkeypatch.setattr(SCFusion, "integrate", lambda self, frame: (time.sleep(0.01), original(self, frame))[1])
    loop = run_frames(system, SensorPlayback(room_frames, rate_hz=0.0, queue_size=1), len(room_frames), progress=False)
    assert (loop.delivered, loop.dropped) == (len(room_frames), 0)
    assert system.frames_integrated == len(room_frames)


class InterruptingReader(ScanNetReader):
    """Raises KeyboardInterrupt (as Ctrl-C would) after yielding INTERRUPT_AFTER frames."""

    def __iter__(self) -> Iterator[Frame]:
        for number, frame in enumerate(super().__iter__()):
            if number == INTERRUPT_AFTER:
                raise KeyboardInterrupt
            yield frame


@pytest.mark.slow
def test_ctrl_c_stops_the_run_exits_130_and_still_writes_complete_outputs(
    taichi_cpu, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sequence = write_room_sequence(tmp_path / "scan")
    monkeypatch.setattr(run_cmd, "open_source", lambda source, options, **_: InterruptingReader(Path(source), options))
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", str(sequence), "--no-completion", "--out", str(out), "--no-progress"])
    assert result.exit_code == run_cmd.INTERRUPTED_EXIT, result.output
    assert "interrupted" in result.stdout
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    assert timings["frames"]["integrated"] == timings["stages"]["mapping"]["count"] == INTERRUPT_AFTER
    with np.load(out / "map.npz") as arrays:
        assert (arrays["state"] == 2).sum() > 100
    assert "interrupted" in (out / "summary.md").read_text()
    marker = json.loads((out / "run.json").read_text())
    assert (marker["status"], marker["stopped_by"]) == ("interrupted", "SIGINT")
    assert marker["frames"] == timings["frames"]


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}


@pytest.mark.slow
def test_a_write_failure_leaves_the_previous_run_whole_and_is_one_line(
    taichi_cpu, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sequence = write_room_sequence(tmp_path / "scan")
    out = tmp_path / "run"
    first = CliRunner().invoke(app, ["run", str(sequence), "--no-completion", "--out", str(out), "--no-progress"])
    assert first.exit_code == 0, first.output
    before = _files(out)
    assert json.loads(before["run.json"])["status"] == "complete"

    def disk_full(folder: Path, text: str) -> str:  # the last output written, after all the others
        raise OSError(28, "No space left on device", str(folder / "summary.md"))

    monkeypatch.setattr("scfusion_ti.run.outputs.write_summary", disk_full)
    again = CliRunner().invoke(
        app, ["run", str(sequence), "--no-completion", "--frames", "3", "--out", str(out), "--overwrite", "--no-progress"]
    )
    # A UserError: `scfusion` (runners.cli.main) prints it as one line and exits 2.
    assert isinstance(again.exception, UserError), again.output
    message = str(again.exception)
    assert "\n" not in message and "No space left on device" in message and "unchanged" in message
    assert _files(out) == before  # every old file byte for byte, nothing of the failed run
    assert not any(p.name.startswith(".staging-") for p in out.iterdir())


def test_a_second_run_on_a_folder_being_written_is_refused(taichi_cpu, tmp_path: Path) -> None:
    from scfusion_ti.run.folder import RunFolderLock

    sequence = write_room_sequence(tmp_path / "scan")
    out = tmp_path / "run"
    out.mkdir()
    with RunFolderLock(out):  # as a first run holds it while it maps and writes
        result = CliRunner().invoke(
            app, ["run", str(sequence), "--no-completion", "--out", str(out), "--overwrite", "--no-progress"]
        )
    assert isinstance(result.exception, UserError), result.output
    assert "another scfusion run" in str(result.exception) and "\n" not in str(result.exception)
    assert _files(out) == {}
