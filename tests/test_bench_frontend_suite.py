"""`scfusion speed frontend-suite` and its OctoMap reference: OctoMap marks what a synthetic scan
saw (the surface occupied, the air in front of it free), the suite's table and targets on hand-made
results, and one small suite end to end (no timing is asserted: the targets are the benchmark's)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from runners.bench_frontend import suite_table
from scfusion_ti.bench.frontend import cycled, default_octomap_every
from scfusion_ti.bench.frontend_suite import (
    NotRun,
    RunRow,
    SuiteOptions,
    run_arguments,
    scan_kinds,
    thread_speedups,
    unavailable,
    verdicts,
)
from scfusion_ti.bench.octomap_reference import DISCRETISED, OCTOMAP_RESOLUTION, RAYS, OctoMapIntegrator
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
from test_run_command import HEIGHT, WIDTH, K, scfusion_process, write_room_sequence

PIXEL = (80, 60)  # column, row: a ray that meets a wall (x = 2.187) off the voxel grid


def _pyoctomap():
    return pytest.importorskip("pyoctomap", reason="pyoctomap (the bench extra) is not installed")


def _scan() -> tuple[Frame, np.ndarray, np.ndarray]:
    """Frame 0 of the box room's orbit, and its camera centre and the surface point PIXEL sees,
    both from the room's own geometry."""
    pose = orbit_trajectory(10)[0]
    depth = box_room().render_depth(pose, K, WIDTH, HEIGHT)
    column, row = PIXEL
    ray = np.array([(column - K[0, 2]) / K[0, 0], (row - K[1, 2]) / K[1, 1], 1.0])
    surface = pose[:3, 3] + depth[row, column] * (pose[:3, :3] @ ray)
    return Frame(0, 0.0, depth, K, pose), pose[:3, 3], surface


@pytest.mark.parametrize("mode", [DISCRETISED, RAYS])
def test_octomap_marks_the_surface_occupied_and_the_ray_free(mode: str) -> None:
    octomap = OctoMapIntegrator(_pyoctomap(), mode)
    frame, camera, surface = _scan()
    room = box_room()
    # The checks below rest on these: the point is on a surface, well inside its voxel, and the
    # half-way point is in the air, far from any surface.
    assert room.surface_distance(surface[None])[0] < 1e-4
    offsets = surface / OCTOMAP_RESOLUTION - np.floor(surface / OCTOMAP_RESOLUTION)
    assert np.all((offsets > 0.02) & (offsets < 0.98))
    halfway = camera + 0.5 * (surface - camera)
    assert room.surface_distance(halfway[None])[0] > 0.3
    rays = octomap.integrate(frame)
    assert 0 < rays <= WIDTH * HEIGHT
    assert octomap.state_at(surface) == "occupied"
    assert octomap.state_at(halfway) == "free"
    beyond = surface + 0.6 * (surface - camera) / np.linalg.norm(surface - camera)  # behind the wall
    assert octomap.state_at(beyond) == "unknown"
    assert octomap.leaf_nodes() > 0 and octomap.memory_bytes() > 0


def test_discretised_inserts_give_the_map_pyoctomap_gives() -> None:
    """Deduplicating the end points in numpy first changes the work pyoctomap does, not the map."""
    pyoctomap = _pyoctomap()
    frame, _, _ = _scan()
    ours = OctoMapIntegrator(pyoctomap, DISCRETISED)
    ours.integrate(frame)
    from scfusion_ti.bench.octomap_reference import world_points

    reference = pyoctomap.OcTree(OCTOMAP_RESOLUTION)
    reference.insertPointCloud(np.ascontiguousarray(world_points(frame)), frame.pose[:3, 3].copy(), -1.0, False, True)
    assert ours.leaf_nodes() == reference.getNumLeafNodes()


def _row(kind: str, threads: int, ours: float, open3d: float, octomap: float | None = None) -> RunRow:
    return RunRow(kind, threads, ours, open3d, 100.0, 80.0, 15.0, octomap_ms=octomap,
                  ours_ms_octomap_frames=None if octomap is None else ours, octomap_frames=30, octomap_every=5,
                  octomap_mode=DISCRETISED)


def _verdict(rows: list, starts: str):
    return next(verdict for verdict in verdicts(rows) if verdict.target.startswith(starts))


def test_a_ratio_of_exactly_one_is_met_and_1_01_missed() -> None:
    assert _verdict([_row("walk", 1, 10.0, 10.0)], "ours / Open3D").met is True
    missed = _verdict([_row("walk", 1, 10.0, 10.0), _row("fast", 2, 10.1, 10.0)], "ours / Open3D")
    assert missed.met is False and "1 of 2 runs met" in missed.detail and "fast at 2 threads: 1.01" in missed.detail


def test_octomap_must_be_at_least_20_times_slower() -> None:
    assert _verdict([_row("walk", 1, 10.0, 10.0, octomap=200.0)], "ours >= 20x").met is True
    assert _verdict([_row("walk", 1, 10.0, 10.0, octomap=199.0)], "ours >= 20x").met is False
    assert _verdict([_row("walk", 1, 10.0, 10.0)], "ours >= 20x").met is None  # no OctoMap: nothing to judge


def test_two_threads_must_be_at_least_1_5_times_faster_per_kind() -> None:
    rows = [_row("walk", 1, 15.0, 20.0), _row("walk", 2, 10.0, 12.0),
            _row("fast", 1, 14.9, 20.0), _row("fast", 2, 10.0, 12.0), _row("redwood", 1, 5.0, 6.0)]
    assert thread_speedups(rows) == pytest.approx({"walk": 1.5, "fast": 1.49, "redwood": None})
    assert _verdict(rows, "walk:").met is True
    assert _verdict(rows, "fast:").met is False
    assert _verdict(rows, "redwood:").met is None


def test_unavailable_kinds_are_rows_and_named_in_the_verdicts() -> None:
    rows = [_row("walk", 1, 5.0, 10.0), NotRun("spin", None, "unavailable: no scan paths yet")]
    assert "not measured: spin" in _verdict(rows, "ours / Open3D").detail
    console = Console(record=True, width=250)
    console.print(suite_table(rows))
    text = console.export_text()
    for cell in ("walk", "0.50", "spin", "unavailable: no scan paths yet", "bytes/voxel", "blocks/frame Open3D"):
        assert cell in text


def test_the_redwood_kind_is_fed_cyclically_and_skipped_without_the_sample(tmp_path: Path) -> None:
    kinds = scan_kinds(tmp_path / "absent")
    assert list(kinds) == ["walk", "spin", "fast", "redwood"]
    assert "not found" in unavailable(kinds["redwood"])
    arguments = run_arguments(kinds["redwood"], 2, SuiteOptions(frames=150), tmp_path / "run.json")
    assert "--cycle" in arguments and arguments[arguments.index("--threads") + 1] == "2"
    fast = run_arguments(kinds["fast"], 1, SuiteOptions(), tmp_path / "run.json")
    assert fast[fast.index("--camera-speed") + 1] == "3"
    assert "--passes" not in fast  # bench frontend's default unless the suite is given --passes
    quick = run_arguments(kinds["fast"], 1, SuiteOptions(passes=2), tmp_path / "run.json")
    assert quick[quick.index("--passes") + 1] == "2"


def test_spin_is_unavailable_while_the_simulator_has_no_scan_paths(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path) -> None:
    import sim_sensor.source

    def open_sim_without_paths(source, options, *, frames=900, noise=True, sensor="kinect_v1", speed=1.0):
        raise AssertionError("never opened")

    monkeypatch.setattr(sim_sensor.source, "open_sim", open_sim_without_paths)
    assert "no scan paths" in unavailable(scan_kinds(tmp_path)["spin"])


def test_octomap_frames_cover_a_short_cycle() -> None:
    assert default_octomap_every(150) == 5 and default_octomap_every(4) == 1
    every = default_octomap_every(150, cycle_length=5)
    assert {number % 5 for number in range(0, 150, every)} == set(range(5))
    frames = cycled(["a", "b", "c"], 7)  # type: ignore[list-item]
    assert frames == ["a", "b", "c", "a", "b", "c", "a"]


@pytest.mark.slow
def test_a_missing_sample_is_reported_not_failed(tmp_path: Path) -> None:
    done = scfusion_process("speed", "frontend-suite", "--kinds", "redwood", "--redwood", str(tmp_path / "absent"))
    assert done.returncode == 0, done.stderr
    assert "unavailable" in done.stdout and "not measured" in done.stdout


@pytest.mark.slow
def test_frontend_suite_smoke_run(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    sequence = write_room_sequence(tmp_path / "scan", frames=3)
    out = tmp_path / "suite.json"
    done = scfusion_process("speed", "frontend-suite", "--kinds", "redwood", "--redwood", str(sequence),
                            "--frames", "6", "--threads", "1,2", "--passes", "1", "--json", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    for text in ("ours/Open3D", "OctoMap/ours", "bytes/voxel", "fed cyclically",
                 "redwood: our 2 threads >= 1.5x faster than our 1 thread"):
        assert text in done.stdout
    document = json.loads(out.read_text())
    assert [(row["kind"], row["threads"]) for row in document["rows"]] == [("redwood", 1), ("redwood", 2)]
    assert all(row["ours_ms"] > 0 and row["open3d_ms"] > 0 for row in document["rows"])
    assert len(document["verdicts"]) == 3


def test_steal_is_the_stolen_share_of_the_cpu_time_between_two_readings(tmp_path: Path) -> None:
    from scfusion_ti.bench.steal import cpu_times, steal_percent

    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal guest guest_nice: guest time is already in user.
    stat.write_text("cpu  100 0 50 800 10 0 0 40 7 0\ncpu0 50 0 25 400 5 0 0 20 0 0\n")
    before = cpu_times(stat)
    assert before == (1000, 40)
    stat.write_text("cpu  160 0 70 900 10 0 0 100 9 0\n")
    assert steal_percent(before, cpu_times(stat)) == pytest.approx(100 * 60 / 240)
    stat.write_text("cpu  1 2 3 4\n")  # a kernel without the steal field
    assert cpu_times(stat) is None and steal_percent(before, None) is None
    assert cpu_times(tmp_path / "missing") is None


@pytest.mark.slow
def test_the_thread_reference_times_its_kernel_and_needs_two_thread_counts() -> None:
    import subprocess
    import sys

    from runners.bench_frontend import thread_reference

    done = subprocess.run([sys.executable, "-m", "scfusion_ti.bench.thread_reference", "1"], capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    assert float(done.stdout.split()[-1]) > 0
    assert thread_reference([1]) is None and thread_reference([2]) is None
