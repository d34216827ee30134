"""Scene-level evaluation: grid resampling between frames, surface shells, hand-computed IoUs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import (
    MapPrediction,
    VoxelGrid,
    load_map_prediction,
    sample_on_grid,
    scene_confusions,
    scene_scores,
    surface_shell,
)
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.labels import CHAIR, WALL

VOXEL = 0.05


def _room_truth() -> VoxelGrid:
    label = np.zeros((20, 16, 12), dtype=np.uint8)
    label[2:8, 3:9, 0:5] = WALL
    label[10:14, 4:12, 2:10] = CHAIR
    return VoxelGrid(label, np.array([-0.5, 0.25, 0.0]), VOXEL)


def _prediction_like(truth: VoxelGrid, label: np.ndarray | None = None) -> MapPrediction:
    label = truth.label if label is None else label
    return MapPrediction(
        label=label,
        occupied=label != 0,
        observed=np.zeros(label.shape, dtype=bool),
        origin=truth.origin.copy(),
        voxel_size=truth.voxel_size,
        world_to_map=np.eye(4),
    )


def test_a_grid_against_itself_scores_one() -> None:
    truth = _room_truth()
    scores = scene_scores(scene_confusions(truth, _prediction_like(truth)))
    for key in ("surface", "filled"):
        assert scores[key]["IoU"]["Wall"] == pytest.approx(1.0)
        assert scores[key]["IoU"]["Chair"] == pytest.approx(1.0)
        assert scores[key]["IoU"]["Mean"] == pytest.approx(1.0)
    assert scores["geometric"]["all"]["IoU"] == pytest.approx(1.0)


def test_a_shifted_copy_scores_the_hand_computed_iou() -> None:
    label = np.zeros((12, 10, 10), dtype=np.uint8)
    label[2:6, 2:6, 2:6] = WALL  # 64 voxels
    truth = VoxelGrid(label, np.zeros(3), VOXEL)
    shifted = np.roll(label, 1, axis=0)
    scores = scene_scores(scene_confusions(truth, _prediction_like(truth, shifted)))
    # Overlap 3x4x4 = 48 of a union 64 + 64 - 48 = 80.
    assert scores["filled"]["IoU"]["Wall"] == pytest.approx(48 / 80)
    assert scores["filled"]["Precision"]["Wall"] == pytest.approx(48 / 64)
    assert scores["geometric"]["all"]["IoU"] == pytest.approx(48 / 80)
    # Shells: 64 - 2x2x2 = 56 voxels each; overlap = shell(shifted) & shell(truth), counted here
    # independently of surface_shell: the faces shared by the two cubes minus the interiors.
    truth_shell = np.zeros_like(label, dtype=bool)
    truth_shell[2:6, 2:6, 2:6] = True
    truth_shell[3:5, 3:5, 3:5] = False
    shifted_shell = np.roll(truth_shell, 1, axis=0)
    overlap = np.count_nonzero(truth_shell & shifted_shell)
    union = np.count_nonzero(truth_shell | shifted_shell)
    assert scores["surface"]["IoU"]["Wall"] == pytest.approx(overlap / union)


def test_a_map_in_a_rotated_frame_evaluates_like_the_identity_frame() -> None:
    truth = _room_truth()
    identity = scene_scores(scene_confusions(truth, _prediction_like(truth)))
    # Store the same labels in the z-up -> y-up map frame: map (x, y, z) = world (x, z, -y).
    rotation = world_to_map_for_up("z")
    world_label = truth.label
    map_label = np.transpose(world_label, (0, 2, 1))[:, :, ::-1].copy()
    world_max = truth.origin + np.array(world_label.shape) * VOXEL
    map_origin = np.array([truth.origin[0], truth.origin[2], -world_max[1]])
    rotated = MapPrediction(
        label=map_label,
        occupied=map_label != 0,
        observed=np.zeros(map_label.shape, dtype=bool),
        origin=map_origin,
        voxel_size=VOXEL,
        world_to_map=rotation,
    )
    sampled = sample_on_grid(rotated, truth)
    np.testing.assert_array_equal(sampled["label"], truth.label)
    assert scene_scores(scene_confusions(truth, rotated)) == identity


def test_the_shell_of_a_filled_box_is_its_boundary_layer() -> None:
    occupied = np.zeros((9, 9, 9), dtype=bool)
    occupied[2:7, 2:7, 2:7] = True
    shell = surface_shell(occupied)
    assert shell.sum() == 5**3 - 3**3
    assert not shell[3:6, 3:6, 3:6].any()
    assert shell[2, 4, 4] and shell[6, 4, 4] and shell[4, 2, 4]


def test_a_box_touching_the_grid_border_has_its_border_face_in_the_shell() -> None:
    occupied = np.zeros((4, 4, 4), dtype=bool)
    occupied[0:3, 0:3, 0:3] = True
    assert surface_shell(occupied).sum() == 27 - 1


def test_classes_absent_from_the_ground_truth_are_left_out_of_the_mean() -> None:
    truth = _room_truth()
    predicted = truth.label.copy()
    predicted[predicted == CHAIR] = 0  # chair missed entirely, wall perfect
    scores = scene_scores(scene_confusions(truth, _prediction_like(truth, predicted)))
    assert scores["filled"]["IoU"]["Chair"] == 0.0
    assert scores["filled"]["IoU"]["Bed"] is None
    assert scores["filled"]["IoU"]["Mean"] == pytest.approx(0.5)


def test_unobserved_geometry_counts_only_voxels_depth_never_saw() -> None:
    label = np.zeros((10, 10, 10), dtype=np.uint8)
    label[0:10, 0:5, :] = WALL  # 500 occupied
    truth = VoxelGrid(label, np.zeros(3), VOXEL)
    prediction = _prediction_like(truth)
    observed = np.zeros(label.shape, dtype=bool)
    observed[:, 0:2, :] = True  # depth saw 200 of the occupied voxels
    occupied = prediction.occupied.copy()
    occupied[:, 4, :] = False  # the unobserved part misses 100 of its 300
    prediction = MapPrediction(
        label=np.where(occupied, label, 0).astype(np.uint8), occupied=occupied, observed=observed,
        origin=prediction.origin, voxel_size=VOXEL, world_to_map=np.eye(4),
    )
    scores = scene_scores(scene_confusions(truth, prediction))
    assert scores["geometric"]["unobserved"]["IoU"] == pytest.approx(200 / 300)
    assert scores["geometric"]["all"]["IoU"] == pytest.approx(400 / 500)


def test_naive_runs_read_their_separate_label_map_where_completed(tmp_path: Path) -> None:
    shape = (4, 4, 4)
    state = np.full(shape, 2, dtype=np.uint8)  # all occupied by depth
    naive = np.zeros(shape, dtype=np.uint8)
    naive[0] = CHAIR
    stamp = np.full(shape, -1, dtype=np.int32)
    stamp[:2] = 5  # the first two x-slabs were completed
    path = tmp_path / "map.npz"
    np.savez(path, state=state, label=np.zeros(shape, np.uint8), observed=np.ones(shape, bool),
             completion_stamp=stamp, naive_label=naive, origin=np.zeros(3), voxel_size=np.float64(VOXEL),
             world_to_map=np.eye(4))
    prediction = load_map_prediction(path, fusion_mode="naive")
    assert prediction.label[0].min() == CHAIR and prediction.occupied[0].all()
    assert not prediction.occupied[1].any()  # completed, naive said empty
    assert prediction.occupied[2:].all() and prediction.label[2:].max() == 0  # depth only


def test_eval_scene_cli_writes_json_and_markdown(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from runners.cli import app

    truth = _room_truth()
    np.savez(tmp_path / "gt_voxels.npz", label=truth.label, origin=truth.origin, voxel_size=truth.voxel_size)
    label = truth.label
    np.savez(tmp_path / "map.npz", state=np.where(label != 0, 2, 1).astype(np.uint8), label=label,
             observed=np.ones(label.shape, bool), completion_stamp=np.zeros(label.shape, np.int32),
             origin=truth.origin, voxel_size=np.float64(VOXEL), world_to_map=np.eye(4))
    incomplete = CliRunner().invoke(app, ["eval-scene", str(tmp_path)])  # no run.json: the run never finished
    assert isinstance(incomplete.exception, UserError) and "incomplete run folder" in str(incomplete.exception)
    assert not (tmp_path / "scene_eval.json").exists()
    (tmp_path / "run.json").write_text(json.dumps({"format": "scfusion-run", "status": "complete"}))
    result = CliRunner().invoke(app, ["eval-scene", str(tmp_path)])
    assert result.exit_code == 0, result.output
    scores = json.loads((tmp_path / "scene_eval.json").read_text())
    assert scores["filled"]["IoU"]["Mean"] == pytest.approx(1.0)
    assert "(-s)" in (tmp_path / "scene_eval.md").read_text()
