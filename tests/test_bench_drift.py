"""`scfusion speed drift`: the surface precision helper on hand-made grids, the drift levels, the
benchmark end to end on a tiny analytic-room sequence with its ground truth (zero drift scores what a
plain run's eval-scene scores; a large drift lowers the surface precision; a drifted level is what
`scfusion run` with the same stream settings makes), and bad input as one-line errors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.bench.drift import DriftLevel, drift_levels, surface_precision
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import MapPrediction, VoxelGrid, load_ground_truth, load_map_prediction
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.labels import WALL
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.scannet_writer import ScanNetWriter
from scfusion_ti.testing.analytic_room import WALL_THICKNESS, box_room, orbit_trajectory

VOXEL = 0.05
WIDTH, HEIGHT, FRAMES = 160, 120, 10
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
LARGE_DRIFT = 0.2  # m per sqrt(s): about 0.2 m of walk over the sequence's 0.33 s, several voxels


# --- the surface precision helper -------------------------------------------------------------


def _plane_truth(layer: int = 5, shape: tuple[int, int, int] = (12, 12, 12)) -> VoxelGrid:
    label = np.zeros(shape, np.uint8)
    label[:, :, layer] = WALL  # a one-voxel plane: every voxel of it is surface
    return VoxelGrid(label, np.array([0.3, -0.2, 0.1]), VOXEL)


def _prediction(occupied: np.ndarray, origin: np.ndarray, world_to_map: np.ndarray = np.eye(4)) -> MapPrediction:
    return MapPrediction(label=occupied.astype(np.uint8), occupied=occupied, observed=np.ones(occupied.shape, bool),
                         origin=origin, voxel_size=VOXEL, world_to_map=world_to_map)


@pytest.mark.parametrize(("shift", "expected"), [(0, 1.0), (1, 1.0), (2, 0.0), (-2, 0.0), (3, 0.0)])
def test_a_map_plane_shifted_from_the_ground_truth_plane(shift: int, expected: float) -> None:
    truth = _plane_truth()
    occupied = np.roll(truth.label != 0, shift, axis=2)
    result = surface_precision(truth, _prediction(occupied, truth.origin.copy()))
    assert result.surface_voxels == 12 * 12
    assert result.precision == pytest.approx(expected)


def test_the_map_frame_and_grid_are_independent_of_the_ground_truth_grid() -> None:
    """The same planes stored in the y-up map frame (map (x, y, z) = world (x, z, -y)) on a grid offset by
    whole voxels: the lookup goes through world_to_map, not through shared indices."""
    truth = _plane_truth(shape=(12, 8, 12))
    world_to_map = world_to_map_for_up("z")
    world_max = truth.origin + np.array(truth.label.shape) * VOXEL
    for shift, expected in ((1, 1.0), (2, 0.0)):
        world = np.roll(truth.label != 0, shift, axis=2)
        in_map = np.transpose(world, (0, 2, 1))[:, :, ::-1]
        padded = np.pad(in_map, 3)  # 3 more voxels on each side of the map's grid
        origin = np.array([truth.origin[0], truth.origin[2], -world_max[1]]) - 3 * VOXEL
        result = surface_precision(truth, _prediction(padded, origin, world_to_map))
        assert result.surface_voxels == 12 * 8 and result.precision == pytest.approx(expected)


def test_surfaces_just_outside_the_ground_truth_grid_are_judged() -> None:
    truth = _plane_truth(layer=0)  # the plane on the grid's lowest layer
    occupied = np.zeros((12, 12, 4), bool)
    for layer, expected in ((0, 1.0), (1, 0.0)):  # one voxel below the grid, then two
        occupied[:] = False
        occupied[:, :, 1 - layer] = True
        origin = truth.origin - np.array([0.0, 0.0, 2 * VOXEL])  # map layer 2 is the ground truth's layer 0
        result = surface_precision(truth, _prediction(occupied, origin))
        assert result.precision == pytest.approx(expected)


def test_an_empty_map_has_no_surface_precision() -> None:
    truth = _plane_truth()
    result = surface_precision(truth, _prediction(np.zeros((4, 4, 4), bool), truth.origin))
    assert (result.surface_voxels, result.precision) == (0, None)


def test_drift_levels_default_fixed_and_pairwise() -> None:
    assert [level.drift_m for level in drift_levels(None, None)] == [0.0, 0.002, 0.005, 0.01, 0.02]
    assert {level.drift_deg for level in drift_levels(None, None)} == {0.0}
    assert drift_levels([0.0, 0.01], [0.5]) == [DriftLevel(0.0, 0.5), DriftLevel(0.01, 0.5)]
    assert drift_levels([0.0, 0.01], [0.0, 0.2]) == [DriftLevel(0.0, 0.0), DriftLevel(0.01, 0.2)]
    for drift_m, drift_deg in (([-0.01], None), ([math.nan], None), ([0.01], [-1.0]), ([0.0, 0.01, 0.02], [1.0, 2.0])):
        with pytest.raises(UserError):
            drift_levels(drift_m, drift_deg)


# --- end to end ---------------------------------------------------------------------------------


def _write_sequence(root: Path) -> Path:
    room = box_room()
    writer = ScanNetWriter(root, K)
    for index, pose in enumerate(orbit_trajectory(FRAMES)):
        writer.write(Frame(index, index / 30.0, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose))
    return root


def _room_ground_truth(path: Path) -> None:
    """gt_voxels.npz of the analytic room: the label of the solid at each voxel centre, shell included."""
    room = box_room()
    low = room.interior.low - WALL_THICKNESS - VOXEL
    shape = np.ceil((room.interior.high + WALL_THICKNESS + VOXEL - low) / VOXEL).astype(int)
    axes = [low[axis] + (np.arange(shape[axis]) + 0.5) * VOXEL for axis in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    np.savez(path, label=room.label_at(centres), origin=low, voxel_size=np.float64(VOXEL))


@pytest.fixture(scope="module")
def room_with_truth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = _write_sequence(tmp_path_factory.mktemp("drift") / "scan")
    _room_ground_truth(root / "gt_voxels.npz")
    return root


def _invoke(*args: str):
    return CliRunner().invoke(app, [str(arg) for arg in args])


def _plain_run(source: Path, out: Path, *more: str) -> dict:
    """`scfusion run` then `scfusion eval-scene`, as a user scores a run: eval-scene's JSON."""
    result = _invoke("run", source, "--no-completion", "--out", out, "--no-progress", "--frames", FRAMES, *more)
    assert result.exit_code == 0, result.output
    result = _invoke("eval-scene", out)
    assert result.exit_code == 0, result.output
    return json.loads((out / "scene_eval.json").read_text())


@pytest.mark.slow
def test_zero_drift_scores_a_plain_run_and_large_drift_lowers_surface_precision(
    taichi_cpu, room_with_truth: Path, tmp_path: Path
) -> None:
    out = tmp_path / "drift.json"
    result = _invoke("speed", "drift", room_with_truth, "--frames", FRAMES, "--drift-m", 0, "--drift-m", LARGE_DRIFT,
                     "--seed", 0, "--json", out)
    assert result.exit_code == 0, result.output
    assert "surface" in result.output and "wrote" in result.output
    document = json.loads(out.read_text())
    zero, large = document["levels"]
    assert (zero["drift_m"], large["drift_m"]) == (0.0, LARGE_DRIFT)
    assert len(zero["runs"]) == 1 and zero["runs"][0]["seed"] is None  # nothing random: one run
    assert zero["mean"]["final_translation_error_m"] == 0.0 and zero["runs"][0]["frames_integrated"] == FRAMES

    # Zero drift: the geometric scores of a plain run's eval-scene, and the helper's precision of its map.
    plain = _plain_run(room_with_truth, tmp_path / "plain")
    assert zero["runs"][0]["geometric"] == plain["geometric"]["all"]
    truth = load_ground_truth(tmp_path / "plain" / "gt_voxels.npz")
    plain_surface = surface_precision(truth, load_map_prediction(tmp_path / "plain" / "map.npz"))
    assert zero["mean"]["surface_precision"] == plain_surface.precision
    assert zero["mean"]["surface_precision"] > 0.9  # exact depth of the analytic room

    # The large drift: a drifted run's eval-scene and stream.csv agree with the bench's level.
    assert large["mean"]["surface_precision"] < zero["mean"]["surface_precision"] - 0.02  # 0.990 -> 0.935 here
    drifted = _plain_run(room_with_truth, tmp_path / "drifted", "--set", f"stream.pose_drift_m={LARGE_DRIFT}",
                         "--set", "stream.seed=0")
    assert large["runs"][0]["geometric"] == drifted["geometric"]["all"]
    with open(tmp_path / "drifted" / "stream.csv") as rows:
        last = list(csv.DictReader(rows))[-1]
    assert large["mean"]["final_translation_error_m"] == pytest.approx(float(last["translation_error_m"]))
    assert large["mean"]["final_translation_error_m"] > 0.05


def _one_line_error(result) -> str:
    """The one-line UserError message of a failed invocation (asserting that it is one)."""
    assert result.exit_code != 0
    assert isinstance(result.exception, UserError), result.output
    message = str(result.exception)
    assert "\n" not in message and "Traceback" not in result.output
    return message


def test_a_folder_without_ground_truth_is_a_one_line_error(tmp_path: Path) -> None:
    source = _write_sequence(tmp_path / "scan")
    message = _one_line_error(_invoke("speed", "drift", source, "--frames", 2))
    assert "gt_voxels.npz" in message and "no ground truth" in message, message


@pytest.mark.parametrize(("args", "words"), [
    (("--drift-m", "-0.01"), ("--drift-m", ">= 0")),
    (("--drift-m", "0", "--drift-deg", "-1"), ("--drift-deg", ">= 0")),
    (("--drift-m", "0", "--drift-m", "0.01", "--drift-deg", "1", "--drift-deg", "2", "--drift-deg", "3"),
     ("--drift-deg", "one per --drift-m")),
    (("--seed", "-1"), ("--seed", ">= 0")),
])
def test_bad_drift_settings_are_one_line_errors(room_with_truth: Path, args: tuple[str, ...],
                                                words: tuple[str, ...]) -> None:
    message = _one_line_error(_invoke("speed", "drift", room_with_truth, "--frames", 2, *args))
    assert all(word in message for word in words), message
