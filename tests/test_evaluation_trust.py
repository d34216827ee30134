"""Label-trust metrics (scfusion_ti/evaluation/trust.py) on hand-built grids with known answers, and
their place in `scfusion eval-scene` for a simulated room."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.trust import (
    OUTSIDE_MARGIN,
    distance_beyond_boxes,
    object_trust,
    occupied_centres_world,
    outside_room,
    trust_markdown,
)
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.labels import CHAIR, FLOOR, SOFA, TABLE, WALL

VOXEL = 0.05


def _two_objects() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Object 0 (a chair): 30 occupied voxels, 20 labelled chair and 10 table, plus 6 voxels the
    map left empty; object 1 (a sofa): 10 occupied voxels, all sofa (too few to score)."""
    instance = np.full((10, 10, 10), -1, dtype=np.int32)
    instance[0:4, 0:3, 0:3] = 0  # 36 voxels
    instance[6:8, 0:5, 0:1] = 1  # 10 voxels
    label = np.zeros(instance.shape, dtype=np.uint8)
    occupied = np.zeros(instance.shape, dtype=bool)
    chair = np.argwhere(instance == 0)
    occupied[tuple(chair[:30].T)] = True
    label[tuple(chair[:20].T)] = CHAIR
    label[tuple(chair[20:30].T)] = TABLE
    label[tuple(chair[30:].T)] = WALL  # labelled but not occupied: does not count
    occupied[instance == 1] = True
    label[instance == 1] = SOFA
    occupied[9, 9, 9] = True  # occupied, on no object
    label[9, 9, 9] = FLOOR
    return instance, np.array([CHAIR, SOFA], np.uint8), label, occupied


def test_an_object_labelled_20_chair_and_10_table_has_majority_share_two_thirds() -> None:
    instance, classes, label, occupied = _two_objects()
    trust = object_trust(instance, classes, label, occupied, min_voxels=20)
    assert trust.voxels.tolist() == [30, 10]
    assert trust.majority_label.tolist() == [CHAIR, SOFA]
    assert trust.majority_share[0] == pytest.approx(2 / 3) and trust.majority_share[1] == 1.0
    assert trust.scored.tolist() == [True, False]  # the sofa has 10 < 20 voxels
    assert trust.mean_majority_share == pytest.approx(2 / 3)
    assert trust.majority_correct == 1.0
    summary = trust.as_dict()
    assert summary["objects"] == 2 and summary["scored"] == 1 and summary["min_voxels"] == 20
    assert summary["per_class"] == {"chair": {"objects": 1, "mean_majority_share": pytest.approx(2 / 3),
                                              "majority_correct": 1.0}}
    json.dumps(summary)
    # With a lower threshold both count: mean (2/3 + 1) / 2, both majorities right.
    both = object_trust(instance, classes, label, occupied, min_voxels=10)
    assert both.mean_majority_share == pytest.approx((2 / 3 + 1) / 2) and both.majority_correct == 1.0


def test_a_wrong_majority_unlabelled_voxels_and_ties() -> None:
    instance, classes, label, occupied = _two_objects()
    # The chair's 20 chair voxels become unlabelled (0): the majority is 0 (not its class) at 2/3.
    label = np.where(label == CHAIR, 0, label).astype(np.uint8)
    trust = object_trust(instance, classes, label, occupied)
    assert trust.majority_label[0] == 0 and trust.majority_share[0] == pytest.approx(2 / 3)
    assert trust.majority_correct == 0.0
    # A 15 / 15 tie goes to the lower class id (chair 5 before table 8).
    tie = np.zeros_like(label)
    chair = np.argwhere((instance == 0) & occupied)
    tie[tuple(chair[:15].T)] = TABLE
    tie[tuple(chair[15:].T)] = CHAIR
    tied = object_trust(instance, classes, tie, occupied)
    assert tied.majority_label[0] == CHAIR and tied.majority_share[0] == 0.5


def test_an_object_the_map_missed_is_not_scored() -> None:
    instance, classes, label, _ = _two_objects()
    trust = object_trust(instance, classes, label, np.zeros(instance.shape, bool))
    assert trust.voxels.tolist() == [0, 0] and trust.majority_label.tolist() == [-1, -1]
    assert np.isnan(trust.majority_share).all()
    assert trust.mean_majority_share is None and trust.majority_correct is None
    assert trust.as_dict()["per_class"] == {}


def test_object_trust_refuses_mismatched_grids_and_bad_ids() -> None:
    instance, classes, label, occupied = _two_objects()
    with pytest.raises(ValueError, match="share one grid"):
        object_trust(instance, classes, label[:-1], occupied[:-1])
    with pytest.raises(ValueError, match="instance ids"):
        object_trust(instance, classes[:1], label, occupied)
    with pytest.raises(ValueError, match="predicted labels"):
        object_trust(instance, classes, np.full(label.shape, 12, np.uint8), occupied)


ROOM_SHELL = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])


def test_distance_beyond_boxes_is_per_axis_and_over_a_union() -> None:
    points = np.array([[0.5, 0.5, 0.5], [-0.1, 0.5, 0.5], [1.2, 0.5, 0.5], [1.2, -0.1, 0.5], [1.2, 1.3, -0.05]])
    np.testing.assert_allclose(distance_beyond_boxes(points, ROOM_SHELL), [0.0, 0.1, 0.2, 0.2, 0.3])
    # An L: [0, 2] x [0, 1] and [0, 1] x [1, 2]; the notch (1.5, 1.5) is 0.5 from both arms.
    ell = np.array([[[0, 0, 0], [2, 1, 1]], [[0, 1, 0], [1, 2, 1]]], dtype=np.float64)
    np.testing.assert_allclose(distance_beyond_boxes([[1.5, 1.5, 0.5], [0.5, 1.5, 0.5], [1.9, 1.2, 0.5]], ell),
                               [0.5, 0.0, 0.2])


def test_voxels_10_cm_outside_do_not_count_and_20_cm_outside_do() -> None:
    # A map grid in the world frame: voxel centres at -0.275 + (i + 0.5) 0.05, i.e. -0.25, -0.20, ...
    origin = np.full(3, -0.275)
    occupied = np.zeros((30, 30, 30), dtype=bool)
    centre = lambda x: int(round((x - origin[0]) / VOXEL - 0.5))  # noqa: E731
    occupied[centre(0.5), centre(0.5), centre(0.5)] = True  # inside
    occupied[centre(0.5), centre(0.5), centre(-0.10)] = True  # 10 cm below the floor: within the margin
    occupied[centre(1.10), centre(0.5), centre(0.5)] = True  # 10 cm beyond a wall
    occupied[centre(-0.20), centre(0.5), centre(0.5)] = True  # 20 cm beyond the other wall
    occupied[centre(0.5), centre(1.20), centre(1.20)] = True  # 20 cm beyond on two axes
    np.testing.assert_allclose(np.sort(occupied_centres_world(occupied, origin, VOXEL)[:, 2]),
                               [-0.1, 0.5, 0.5, 0.5, 1.2], atol=1e-12)
    result = outside_room(occupied, origin, VOXEL, None, ROOM_SHELL)
    assert (result.occupied, result.outside) == (5, 2) and result.share == pytest.approx(0.4)
    assert result.farthest == pytest.approx(0.2) and result.margin == OUTSIDE_MARGIN
    assert result.mapping_occupied is None and result.as_dict()["mapping_only"] is None
    # The mapping-only voxels: the inside one and the one 20 cm beyond the wall.
    mapping = np.zeros_like(occupied)
    mapping[centre(0.5), centre(0.5), centre(0.5)] = mapping[centre(-0.20), centre(0.5), centre(0.5)] = True
    both = outside_room(occupied, origin, VOXEL, None, ROOM_SHELL, mapping_occupied=mapping)
    assert (both.mapping_occupied, both.mapping_outside, both.mapping_share) == (2, 1, 0.5)
    assert json.loads(json.dumps(both.as_dict()))["mapping_only"] == {"occupied": 2, "outside": 1, "share": 0.5}
    # A wider margin counts none; an empty map has no share.
    assert outside_room(occupied, origin, VOXEL, None, ROOM_SHELL, margin=0.25).outside == 0
    empty = outside_room(np.zeros_like(occupied), origin, VOXEL, None, ROOM_SHELL)
    assert (empty.occupied, empty.share, empty.farthest) == (0, None, 0.0)


def test_outside_room_brings_a_y_up_map_back_to_the_world() -> None:
    """The same voxels stored in the z-up -> y-up map frame (map (x, y, z) = world (x, z, -y))."""
    world_origin = np.full(3, -0.275)
    world = np.zeros((30, 30, 30), dtype=bool)
    world[15, 15, 15] = True  # (0.5, 0.5, 0.5)
    world[15, 29, 15] = True  # world y = 1.20: 20 cm beyond
    world[15, 15, 3] = True  # world z = -0.10: within the margin
    rotation = world_to_map_for_up("z")
    in_map = np.transpose(world, (0, 2, 1))[:, :, ::-1]
    map_origin = np.array([world_origin[0], world_origin[2], -(world_origin[1] + 30 * VOXEL)])
    np.testing.assert_allclose(np.sort(occupied_centres_world(in_map, map_origin, VOXEL, rotation), axis=0),
                               np.sort(occupied_centres_world(world, world_origin, VOXEL), axis=0), atol=1e-9)
    result = outside_room(in_map, map_origin, VOXEL, rotation, ROOM_SHELL)
    assert (result.occupied, result.outside) == (3, 1)


def test_the_markdown_table_names_both_numbers() -> None:
    instance, classes, label, occupied = _two_objects()
    objects = object_trust(instance, classes, label, occupied)
    outside = outside_room(occupied, np.zeros(3), VOXEL, None, ROOM_SHELL, mapping_occupied=occupied)
    table = trust_markdown(objects, outside)
    assert "| mean majority share (1 = one object, one label) | 0.667 |" in table
    assert "1 / 2" in table and "15 cm" in table and "mapping-only" in table
    assert trust_markdown(None, None).count("\n") == 1


# --- scfusion eval-scene on a simulated room ----------------------------------------------------------------

SEED = 1  # a v1 room with a dining table and two chairs


def _simulated_run(folder: Path, source: str, spill: bool) -> dict:
    """A run folder whose map is exactly room SEED's ground truth (observed by depth) on a map grid
    padded by 10 voxels (0.5 m) all round, plus (spill) one unobserved slab of wall 0.3 m beyond the
    room's max-x wall and one 0.075 m beyond its min-y wall (both beyond the truth grid, which ends
    less than a voxel beyond the shell)."""
    from sim_sensor.voxelize import voxelize_room
    from sim_sensor.scene import build_scene

    truth, origin = voxelize_room(build_scene(SEED), VOXEL)
    folder.mkdir()
    np.savez(folder / "gt_voxels.npz", label=truth, origin=origin, voxel_size=np.float64(VOXEL))
    pad = 10
    label = np.pad(truth, pad)
    observed = label != 0
    if spill:  # map x = world x; the room's shell ends at the grid's last truth voxel
        label[-pad + 5, pad:-pad, pad:-pad] = WALL  # centre 5.5 voxels = 0.275 m beyond
        label[pad:-pad, pad - 2, pad:-pad] = WALL  # centre 1.5 voxels = 0.075 m beyond
    shape = label.shape
    np.savez(folder / "map.npz", state=np.where(label != 0, 2, 1).astype(np.uint8), label=label, observed=observed,
             completion_stamp=np.zeros(shape, np.int32), origin=origin - pad * VOXEL, voxel_size=np.float64(VOXEL),
             world_to_map=np.eye(4))
    (folder / "run.json").write_text(json.dumps({"format": "scfusion-run", "status": "complete", "source": source}))
    return {"truth": truth, "label": label, "observed": observed, "pad": pad}


def _eval_scene(*args: str):
    from typer.testing import CliRunner

    from runners.cli import app

    return CliRunner().invoke(app, ["eval-scene", *args])


def test_eval_scene_adds_label_trust_for_a_simulated_room(tmp_path: Path) -> None:
    run = _simulated_run(tmp_path / "run", f"sim:{SEED}", spill=True)
    result = _eval_scene(str(tmp_path / "run"))
    assert result.exit_code == 0, result.output
    scores = json.loads((tmp_path / "run" / "scene_eval.json").read_text())
    trust = scores["trust"]
    assert trust["room"] == f"sim:{SEED}"
    objects = trust["objects"]
    assert objects["mean_majority_share"] == 1.0 and objects["majority_correct"] == 1.0
    assert 0 < objects["scored"] <= objects["objects"] and "chair" in objects["per_class"]
    outside = trust["outside_room"]
    truth_voxels = int((run["truth"] != 0).sum())
    slab = int((run["label"][-run["pad"] + 5] != 0).sum())
    near = int((run["label"][:, run["pad"] - 2] != 0).sum())
    assert outside["occupied"] == truth_voxels + slab + near
    # The truth grid ends less than a voxel beyond the shell: the slab lies 0.275 to 0.325 m beyond it.
    assert outside["outside"] == slab and 0.275 <= outside["farthest_m"] < 0.325
    assert outside["mapping_only"] == {"occupied": truth_voxels, "outside": 0, "share": 0.0}
    markdown = (tmp_path / "run" / "scene_eval.md").read_text()
    assert "Label trust" in markdown and "(-f)" in markdown and "Label trust" in result.output


@pytest.mark.slow
def test_eval_scene_without_a_simulated_room_has_no_trust_and_a_wrong_room_is_caught(tmp_path: Path) -> None:
    _simulated_run(tmp_path / "plain", "/some/recording", spill=False)
    result = _eval_scene(str(tmp_path / "plain"))
    assert result.exit_code == 0, result.output
    assert "trust" not in json.loads((tmp_path / "plain" / "scene_eval.json").read_text())
    # --room names the room when the source does not.
    result = _eval_scene(str(tmp_path / "plain"), "--room", f"sim:{SEED}")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "plain" / "scene_eval.json").read_text())["trust"]["room"] == f"sim:{SEED}"
    # Another room than the ground truth's: a note and no numbers, or an error when asked for by --room.
    _simulated_run(tmp_path / "other", f"sim:{SEED + 1}", spill=False)
    result = _eval_scene(str(tmp_path / "other"))
    assert result.exit_code == 0, result.output
    assert "trust" not in json.loads((tmp_path / "other" / "scene_eval.json").read_text())
    wrong = _eval_scene(str(tmp_path / "other"), "--room", f"sim:{SEED + 1}")
    assert isinstance(wrong.exception, UserError) and "does not voxelize" in str(wrong.exception)
    nowhere = _eval_scene(str(tmp_path / "other"), "--room", str(tmp_path))
    assert isinstance(nowhere.exception, UserError) and "room.json" in str(nowhere.exception)
