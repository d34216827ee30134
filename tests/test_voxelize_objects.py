"""Ground-truth object instances (sim_sensor/voxelize.py `voxelize_sources`, `voxelize_objects`) and the
room facts the label-trust metrics read (sim_sensor/room_truth.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti import labels
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.trust import distance_beyond_boxes
from scfusion_ti.geometry import world_to_map_for_up
from sim_sensor.primitives import Box, with_group
from sim_sensor.room_truth import room_truth, scene_of_source, shell_boxes
from sim_sensor.scene import Scene, build_scene
from sim_sensor.voxelize import room_grid, voxelize, voxelize_objects, voxelize_sources

VOXEL = 0.05
DINING_SEED = 1  # v1 room 1 has a dining table with two chairs


@pytest.mark.parametrize("seed, generator", [(1, "v1"), (7, "v2")])
def test_voxelize_sources_gives_exactly_voxelize_on_a_generated_room(seed: int, generator: str) -> None:
    scene = build_scene(seed, generator)
    origin, shape = room_grid(scene, VOXEL)
    sources = voxelize_sources(scene, origin, shape, VOXEL)
    label_of = np.array([p.label for p in scene.primitives], dtype=np.uint8)
    assert sources.dtype == np.int32 and sources.min() >= -1 and sources.max() < len(scene.primitives)
    painted = np.where(sources >= 0, label_of[np.maximum(sources, 0)], 0)
    np.testing.assert_array_equal(painted, voxelize(scene, origin, shape, VOXEL))


def test_voxelize_sources_matches_on_a_rotated_offset_map_grid() -> None:
    scene = build_scene(3)
    world_to_map = world_to_map_for_up("z")
    origin, shape = np.array([0.33, -0.2, -3.1]), (60, 50, 55)  # map frame, half a room
    sources = voxelize_sources(scene, origin, shape, VOXEL, world_to_map)
    label_of = np.array([p.label for p in scene.primitives], dtype=np.uint8)
    painted = np.where(sources >= 0, label_of[np.maximum(sources, 0)], 0)
    grid = voxelize(scene, origin, shape, VOXEL, world_to_map)
    np.testing.assert_array_equal(painted, grid)
    assert len(np.unique(grid)) >= 4


def test_voxelize_objects_separates_the_two_chairs_of_one_dining_set() -> None:
    scene = build_scene(DINING_SEED)
    origin, shape = room_grid(scene, VOXEL)
    objects = voxelize_objects(scene, origin, shape, VOXEL)
    np.testing.assert_array_equal(objects.label, voxelize(scene, origin, shape, VOXEL))
    dining = next(p.group for p in scene.pieces if p.name == "dining table")
    mine = np.flatnonzero(objects.groups == dining)
    chairs = [k for k in mine if objects.classes[k] == labels.CHAIR]
    tables = [k for k in mine if objects.classes[k] == labels.TABLE]
    assert len(chairs) == 2 and len(tables) == 1
    sizes = [int((objects.instance == k).sum()) for k in chairs]
    assert min(sizes) > 100  # each a whole chair, not a fragment
    # The two chairs lie apart: their voxels' centroids more than a chair's width apart.
    centroids = [np.argwhere(objects.instance == k).mean(axis=0) * VOXEL for k in chairs]
    assert np.linalg.norm(centroids[0][:2] - centroids[1][:2]) > 0.4


def test_every_object_voxel_carries_its_object_class_and_piece() -> None:
    scene = build_scene(DINING_SEED)
    origin, shape = room_grid(scene, VOXEL)
    objects = voxelize_objects(scene, origin, shape, VOXEL)
    sources = voxelize_sources(scene, origin, shape, VOXEL)
    group_of = np.array([p.group for p in scene.primitives])
    inside = objects.instance >= 0
    assert objects.instance.dtype == np.int32 and objects.instance.max() == objects.count - 1
    np.testing.assert_array_equal(objects.label[inside], objects.classes[objects.instance[inside]])
    np.testing.assert_array_equal(group_of[sources[inside]], objects.groups[objects.instance[inside]])
    # Exactly the furniture is in an object: the shell and empty space are not.
    furniture = (sources >= 0) & (group_of[np.maximum(sources, 0)] >= 0)
    np.testing.assert_array_equal(inside, furniture)
    assert set(np.unique(objects.instance)) == set(range(-1, objects.count))  # no object without voxels
    assert all(scene.pieces[g].group == g for g in objects.groups)


def _piece(*boxes: Box, group: int) -> list:
    return [with_group(box, group) for box in boxes]


def test_one_piece_splits_into_its_separate_solids_of_a_class_and_touching_ones_join() -> None:
    room = build_scene(0).room  # only the scene's primitives are voxelized
    chair = lambda x: Box(center=(x, 0.5, 0.5), half_size=(0.2, 0.2, 0.2), label=labels.CHAIR)  # noqa: E731
    primitives = (
        *_piece(chair(0.5), chair(1.5), Box(center=(1.0, 1.5, 0.4), half_size=(0.6, 0.3, 0.4), label=labels.TABLE),
                group=0),  # two chairs 0.6 m apart and a table: three objects
        *_piece(chair(2.5), chair(2.9), group=1),  # two chairs that touch (0.4 m apart, 0.4 m wide): one object
    )
    scene = Scene(seed=0, room=room, room_type="test", primitives=primitives, pieces=())
    objects = voxelize_objects(scene, np.zeros(3), (80, 50, 30), VOXEL)
    assert objects.classes.tolist() == [labels.CHAIR, labels.CHAIR, labels.TABLE, labels.CHAIR]
    assert objects.groups.tolist() == [0, 0, 0, 1]
    assert [int((objects.instance == k).sum()) for k in range(4)] == [8**3, 8**3, 24 * 12 * 16, 16 * 8 * 8]


def test_the_shell_boxes_hold_the_whole_room_and_leave_out_the_l_notch() -> None:
    for seed, generator in ((0, "v1"), (1, "v1"), (7, "v2")):  # an L, a rectangle, a U
        scene = build_scene(seed, generator)
        boxes = shell_boxes(scene.room)
        assert len(boxes) == len(scene.room.rects)
        np.testing.assert_allclose([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)], scene.bounds())
        grid = voxelize(scene, *room_grid(scene, VOXEL), VOXEL)
        origin = room_grid(scene, VOXEL)[0]
        centres = origin + (np.argwhere(grid != 0) + 0.5) * VOXEL
        assert distance_beyond_boxes(centres, boxes).max() < 0.5 * VOXEL
    room = build_scene(0).room
    assert room.shape == "L"
    (lo, hi) = room.extent_xy
    corners = [np.array([x, y]) for x in (lo[0] + 0.01, hi[0] - 0.01) for y in (lo[1] + 0.01, hi[1] - 0.01)]
    notch = [c for c in corners if not room.contains_xy(c)[0]]
    assert len(notch) == 1  # the bounding box corner the L leaves out
    point = np.array([[*notch[0], 1.0]])
    assert distance_beyond_boxes(point, shell_boxes(room))[0] > 0.3  # deep in the notch: outside


def test_room_truth_matches_the_recorded_ground_truth_grid() -> None:
    scene = build_scene(DINING_SEED)
    truth = room_truth(scene, VOXEL)
    grid, origin = voxelize(scene, *room_grid(scene, VOXEL), VOXEL), room_grid(scene, VOXEL)[0]
    assert truth.name == f"sim:{DINING_SEED}" and truth.voxel_size == VOXEL
    np.testing.assert_array_equal(truth.origin, origin)
    np.testing.assert_array_equal(truth.objects.label, grid)
    assert room_truth(build_scene(7, "v2"), VOXEL).name == "v2:7"


def test_scene_of_source_reads_sim_seeds_and_room_json(tmp_path: Path) -> None:
    scene, name = scene_of_source("sim:3")
    assert name == "sim:3" and scene.seed == 3 and scene.generator == "v1"
    assert scene_of_source(tmp_path) is None  # no room.json: not a simulated room
    (tmp_path / "room.json").write_text(json.dumps({"seed": 7, "generator": "v2", "room": {}}))
    scene, name = scene_of_source(tmp_path)
    assert name == "v2:7" and scene.primitives == build_scene(7, "v2").primitives
    (tmp_path / "room.json").write_text(json.dumps({"seed": 2}))  # recordings of v1 rooms name no generator
    assert scene_of_source(str(tmp_path))[1] == "v1:2"
    (tmp_path / "room.json").write_text("{not json")
    with pytest.raises(UserError, match="room.json"):
        scene_of_source(tmp_path)
    with pytest.raises(UserError, match="sim:SEED"):
        scene_of_source("sim:x")
