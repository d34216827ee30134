"""`scfusion run` end to end on tiny ScanNet exports of the analytic room (160x120, 10 frames) and
on the Redwood sample: the run folder's files and keys, frame counts, and one-line fatal errors.

Each run is a fresh process, as users run it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.mapping.export import MAP_NPZ_KEYS
from scfusion_ti.pipeline import STAGES
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.scannet_writer import ScanNetWriter
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory

REPO_ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT, FRAMES = 160, 120, 10
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
RUN_FILES = (
    "map.npz", "map_state.npz", "mesh.ply", "points.ply", "config.yaml", "timings.json", "summary.md", "views.png",
    "latency.png", "run.json",
)
SUMMARY_KEYS = {"mean_ms", "std_ms", "p95_ms", "count"}


def write_room_sequence(root: Path, frames: int = FRAMES) -> Path:
    """The analytic box room seen along an orbit, as a ScanNet export (world z up, floor at 0)."""
    room = box_room()
    writer = ScanNetWriter(root, K)
    for index, pose in enumerate(orbit_trajectory(frames)):
        writer.write(Frame(index, index / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose))
    return root


@pytest.fixture(scope="module")
def room_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """With a gt_voxels.npz, as our simulator's recordings (what sim:SEED reads) have."""
    root = write_room_sequence(tmp_path_factory.mktemp("room") / "scan")
    np.savez(root / "gt_voxels.npz", label=np.ones((2, 2, 2), np.uint8), origin=np.zeros(3), voxel_size=0.05)
    return root


@pytest.fixture(scope="module")
def bad_frame_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The room with frame 3's pose lost (all -inf, as ScanNet marks it) and frame 6's depth unreadable."""
    root = write_room_sequence(tmp_path_factory.mktemp("bad") / "scan")
    np.savetxt(root / "pose" / "3.txt", np.full((4, 4), -np.inf))
    (root / "depth" / "6.png").write_bytes(b"not a png at all")
    return root


def scfusion_process(*args: str, cwd: Path = REPO_ROOT) -> subprocess.CompletedProcess:
    """The console script's entry point in a fresh process (main() turns UserError into one line)."""
    return subprocess.run(
        [sys.executable, "-m", "runners.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300,
        env={**os.environ, "COLUMNS": "200"},
    )


def run_mapping_only(source: Path | str, out: Path, *more: str) -> subprocess.CompletedProcess:
    done = scfusion_process("run", str(source), "--no-completion", "--out", str(out), "--no-progress", *more)
    assert done.returncode == 0, done.stderr
    return done


def check_timings_schema(timings: dict) -> None:
    assert set(timings) == {"stages", "per_frame", "frames", "completion", "colour"}
    assert set(timings["colour"]) == {"mode", "frames_coloured", "integration"}
    assert set(timings["colour"]["integration"]) == SUMMARY_KEYS
    assert set(timings["stages"]) == set(STAGES)
    for summary in timings["stages"].values():
        assert set(summary) == SUMMARY_KEYS
    assert set(timings["per_frame"]) == {"mean_ms", "std_ms", "p95_ms"}
    frames = timings["frames"]
    assert set(frames) == {"received", "integrated", "empty", "dropped", "rejected", "skipped", "upstream_dropped"}
    # Every frame received is in exactly one other count, interrupted or not (frames lost upstream are not received).
    assert frames["received"] == sum(frames[kind] for kind in ("integrated", "empty", "dropped", "rejected", "skipped"))
    assert set(timings["completion"]) == {
        "submaps", "per_second", "lag_frames_mean", "lag_frames_p95", "queue_dropped", "worker_errors"
    }


@pytest.mark.slow
def test_run_writes_every_output_with_the_documented_keys(room_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = run_mapping_only(room_sequence, out)
    assert "mapping only" in done.stdout and "Input processing" in done.stdout and "Average per frame" in done.stdout
    for name in (*RUN_FILES, "gt_voxels.npz"):
        assert (out / name).is_file(), name
    with np.load(out / "gt_voxels.npz") as copied:
        assert copied["label"].shape == (2, 2, 2)

    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    assert timings["frames"] == {"received": FRAMES, "integrated": FRAMES, "empty": 0, "dropped": 0, "rejected": 0, "skipped": 0,
                                  "upstream_dropped": 0}
    for stage in ("input_processing", "mapping"):
        assert timings["stages"][stage]["count"] == FRAMES and timings["stages"][stage]["mean_ms"] > 0
    for stage in ("submap_extraction", "completion", "submap_fusion", "crf"):  # off in a mapping-only run
        assert timings["stages"][stage] == {"mean_ms": 0.0, "std_ms": 0.0, "p95_ms": 0.0, "count": 0}
    assert set(timings["completion"].values()) == {0}
    assert timings["per_frame"]["mean_ms"] >= timings["stages"]["mapping"]["mean_ms"]

    with np.load(out / "map.npz") as arrays:
        assert set(MAP_NPZ_KEYS) <= set(arrays.files)
        state = arrays["state"]
        assert state.dtype == np.uint8 and (state == 2).sum() > 1000 and (state == 1).sum() > 1000
        assert arrays["world_to_map"].shape == (4, 4) and arrays["origin"].shape == (3,)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    points = trimesh.load(out / "points.ply", process=False)
    assert len(mesh.faces) > 100 and len(points.vertices) == (state == 2).sum()
    # In the recording's world frame (z up): every mesh vertex within a voxel of the room's inside
    # (vertices lie between an occupied and an empty voxel centre, the walls' inner faces).
    interior = box_room().interior
    assert np.all(mesh.vertices >= interior.low - 0.05) and np.all(mesh.vertices <= interior.high + 0.05)
    assert mesh.vertices[:, 2].min() < 0.1 < 1.0 < mesh.vertices[:, 2].max()  # the floor at z = 0 and the walls: z up
    labels = mesh.metadata["_ply_raw"]["vertex"]["data"]["label"]
    assert labels.dtype == np.uint8 and len(labels) == len(mesh.vertices)

    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["pipeline"]["completion"] is False
    summary = (out / "summary.md").read_text()
    assert "mapping only" in summary and "| Mapping |" in summary and f"{FRAMES} integrated" in summary
    marker = json.loads((out / "run.json").read_text())
    assert marker["format"] == "scfusion-run" and (marker["status"], marker["stopped_by"]) == ("complete", None)
    assert marker["frames"] == timings["frames"] and set(marker["outputs"]) == {*RUN_FILES, "gt_voxels.npz"}


@pytest.mark.slow
def test_the_map_frame_is_an_option_for_mesh_and_points(room_sequence: Path, tmp_path: Path) -> None:
    world = tmp_path / "world"
    map_frame = tmp_path / "map"
    run_mapping_only(room_sequence, world, "--frames", "3")
    run_mapping_only(room_sequence, map_frame, "--frames", "3", "--set", "output.frame=map")
    with np.load(world / "map.npz") as arrays:
        world_to_map = arrays["world_to_map"]
    for name in ("mesh.ply", "points.ply"):
        in_world = trimesh.load(world / name, process=False).vertices
        in_map = trimesh.load(map_frame / name, process=False).vertices
        np.testing.assert_allclose(in_map, in_world @ world_to_map[:3, :3].T, atol=1e-5)
        assert b"map frame" in (map_frame / name).read_bytes()[:500]
        assert b"world frame" in (world / name).read_bytes()[:500]


@pytest.mark.slow
def test_bad_frames_are_counted_as_skipped(bad_frame_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    run_mapping_only(bad_frame_sequence, out)
    timings = json.loads((out / "timings.json").read_text())
    assert timings["frames"] == {
        "received": FRAMES, "integrated": FRAMES - 2, "empty": 0, "dropped": 0, "rejected": 0, "skipped": 2,
        "upstream_dropped": 0,
    }
    assert timings["stages"]["mapping"]["count"] == FRAMES - 2
    summary = (out / "summary.md").read_text()
    assert "lost tracking" in summary and "unreadable depth" in summary


@pytest.mark.slow
def test_run_refuses_a_non_empty_out_unless_overwrite(room_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    refused = scfusion_process("run", str(room_sequence), "--no-completion", "--out", str(out))
    assert refused.returncode == 2
    assert refused.stderr.strip().count("\n") == 0 and "--overwrite" in refused.stderr and str(out) in refused.stderr
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]

    run_mapping_only(room_sequence, out, "--overwrite", "--frames", "3")
    assert (out / "notes.txt").read_text() == "mine"  # only a run's own files are replaced
    assert json.loads((out / "timings.json").read_text())["frames"]["integrated"] == 3


@pytest.mark.slow
def test_without_out_a_timestamped_folder_and_runs_latest(room_sequence: Path, tmp_path: Path) -> None:
    done = scfusion_process("run", str(room_sequence), "--no-completion", "--frames", "2", "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    folders = [p for p in (tmp_path / "runs").iterdir() if not p.is_symlink()]
    assert len(folders) == 1 and (folders[0] / "timings.json").is_file()
    latest = tmp_path / "runs" / "latest"
    assert latest.is_symlink() and latest.resolve() == folders[0].resolve()


def test_run_on_the_redwood_sample(redwood_sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "redwood"
    run_mapping_only(redwood_sample, out)
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    assert timings["frames"] == {"received": 5, "integrated": 5, "empty": 0, "dropped": 0, "rejected": 0, "skipped": 0,
                                  "upstream_dropped": 0}
    with np.load(out / "map.npz") as arrays:
        assert (arrays["state"] == 2).sum() > 1000


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("run", "{room}", "--checkpoint", "{missing}/weights.pt", "--out", "{out}"), "--checkpoint file not found"),
        (("run", "{room}", "--set", "network.width=0.5", "--out", "{out}"), "0.5 was asked for"),
        (("run", "{missing}", "--no-completion", "--out", "{out}"), "folder not found"),
        (("run", "{unknown}", "--no-completion", "--out", "{out}"), "unknown sequence layout"),
        (("run", "{all_lost}", "--no-completion", "--out", "{out}"), "no frame with a usable pose"),
        (("run", "{room}", "--no-completion", "--set", "map.voxel_size=true", "--out", "{out}"), "not true/false"),
        (("run", "{room}", "--no-completion", "--set", "map.voxel_size=.inf", "--out", "{out}"), "finite number"),
        # About 2 TiB for a room scan at 1 mm: refused with the numbers before any frame.
        (("run", "{room}", "--no-completion", "--set", "map.voxel_size=0.001", "--out", "{out}"), "GiB"),
        (("run", "{room}", "--no-completion", "--set", "map.extent=[1e9, 1e9, 1e9]", "--out", "{out}"), "2^31"),
        (("run", "{room}", "--sensor", "realsense_d435", "--out", "{out}"), "--sensor applies to sim: sources only"),
        (("profile", "{room}", "--verify"), "--verify checks --find-max-rate's answer"),
        (("profile", "{room}", "--sensor", "ideal"), "--sensor applies to sim: sources only"),
        (("profile", "{room}", "--path", "spin"), "--path applies to sim: sources only"),
        (("profile", "sim:0", "--path", "orbit", "--find-max-rate"), "unknown scan path 'orbit'"),
        (("profile", "sim:0", "--sensor", "kinect_v9", "--find-max-rate"), "kinect_v9"),
    ],
)
def test_fatal_inputs_are_one_line_errors_with_exit_2(
    room_sequence: Path, tmp_path: Path, args: tuple[str, ...], says: str
) -> None:
    unknown = tmp_path / "unknown"
    unknown.mkdir()
    (unknown / "readme.txt").write_text("no frames here")
    all_lost = tmp_path / "all_lost"
    write_room_sequence(all_lost, frames=2)
    for number in range(2):
        np.savetxt(all_lost / "pose" / f"{number}.txt", np.full((4, 4), -np.inf))
    out = tmp_path / "out"
    paths = dict(room=room_sequence, missing=tmp_path / "missing", unknown=unknown, all_lost=all_lost, out=out)
    done = scfusion_process(*(arg.format(**paths) for arg in args))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], done.stderr
    assert not out.exists()  # a run that cannot start leaves no folder behind
