"""Procedural rooms: sizes, classes, placement without interpenetration, walkable floor, mesh."""

from __future__ import annotations

import collections
import itertools
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti import labels
from sim_sensor import furniture as fu
from sim_sensor.freespace import clearance, floor_raster, obstacle_mask
from sim_sensor.primitives import Box, Cylinder
from sim_sensor.scene import Scene, build_scene, scene_mesh
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.voxelize import voxelize_room

SEEDS = range(40)
# v1's rooms as the code made them before v2 was added (benchmark rooms and shipped training data
# depend on them): for every seed here a checksum of the solids' bounds, for a few every solid's
# bounds, label, group and kind, the pieces, and every 10th pose of a 300-frame trajectory.
V1_ROOMS = Path(__file__).parent / "data" / "v1_rooms.npz"


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [build_scene(seed) for seed in SEEDS]


def test_room_dimensions_are_plausible(scenes: list[Scene]) -> None:
    shapes = collections.Counter(scene.room.shape for scene in scenes)
    assert shapes["rectangle"] >= 5 and shapes["L"] >= 5
    for scene in scenes:
        room = scene.room
        sides = np.ptp(room.extent_xy, axis=0)
        assert np.all((sides >= 3.0) & (sides <= 8.0))
        assert 2.4 <= room.height <= 3.0 and 0.1 <= room.wall_thickness <= 0.3
        floors = [p for p in scene.primitives if p.label == labels.FLOOR and p.group < 0]
        assert all(p.bounds()[1, 2] == pytest.approx(0.0) for p in floors)  # floor surface at z = 0
        kinds = collections.Counter(o.kind for o in room.openings)
        assert kinds["door"] >= 1 and kinds["window"] >= 1


def test_every_class_occurs_and_most_rooms_hold_six(scenes: list[Scene]) -> None:
    counts = [scene.labels_present() for scene in scenes]
    assert set().union(*counts) == set(range(1, labels.NUM_CLASSES))
    assert sum(len(c) >= 6 for c in counts) >= 0.8 * len(scenes)
    room_types = {scene.room_type for scene in scenes}
    assert len(room_types) >= 4


def test_pieces_do_not_interpenetrate_each_other_or_the_shell(scenes: list[Scene]) -> None:
    """Boxes of different pieces (and of a piece and the shell) overlap by less than 1 mm."""
    for scene in scenes:
        groups = collections.defaultdict(list)
        for primitive in scene.primitives:
            groups[primitive.group].append(primitive.bounds())
        for a, b in itertools.combinations(sorted(groups), 2):
            for box_a in groups[a]:
                for box_b in groups[b]:
                    overlap = np.minimum(box_a[1], box_b[1]) - np.maximum(box_a[0], box_b[0])
                    assert overlap.min() < 1e-3, (scene.seed, a, b)


def test_furniture_stands_inside_the_room_on_the_floor(scenes: list[Scene]) -> None:
    for scene in scenes:
        for piece in scene.pieces:
            lo, hi = piece.bounds
            assert scene.room.contains_rect(lo[:2], hi[:2]), (scene.seed, piece.name)
            assert hi[2] < scene.room.height
            wall_mounted = piece.name == "tv" and lo[2] > 0.5
            assert wall_mounted or lo[2] == pytest.approx(0.0, abs=1e-9), (scene.seed, piece.name)


def test_rooms_leave_an_open_walkable_area(scenes: list[Scene]) -> None:
    for scene in scenes:
        raster = floor_raster(scene.room, 0.05)
        field = clearance(obstacle_mask(scene.room, raster, scene.primitives), raster)
        open_area = (field >= 0.5).sum() * 0.05**2
        assert open_area >= min(3.0, 0.3 * scene.room.floor_area), scene.seed
        assert open_area <= 0.85 * scene.room.floor_area  # furnished, not empty


def test_v1_rooms_are_unchanged(scenes: list[Scene]) -> None:
    with np.load(V1_ROOMS) as recorded:
        expected = {key: recorded[key] for key in recorded.files}
    weights = np.arange(1, 7).reshape(2, 3)
    for scene in scenes:
        bounds = np.array([p.bounds() for p in scene.primitives])
        count, checksum = expected["checksums"][scene.seed]
        assert len(scene.primitives) == count and float((bounds * weights).sum()) == pytest.approx(checksum, rel=1e-12, abs=1e-9)
        if f"bounds_{scene.seed}" not in expected:
            continue
        np.testing.assert_allclose(bounds, expected[f"bounds_{scene.seed}"], rtol=0, atol=1e-9)
        assert [p.label for p in scene.primitives] == expected[f"labels_{scene.seed}"].tolist()
        assert [p.group for p in scene.primitives] == expected[f"groups_{scene.seed}"].tolist()
        assert [type(p).__name__ for p in scene.primitives] == expected[f"kinds_{scene.seed}"].tolist()
        assert [p.name for p in scene.pieces] + [scene.room_type] == expected[f"pieces_{scene.seed}"].tolist()
        poses = plan_trajectory(scene, 300).poses[::10]
        np.testing.assert_allclose(poses, expected[f"poses_{scene.seed}"], rtol=0, atol=1e-9)
        assert scene.generator == "v1" and scene.family is None and "generator" not in scene.to_json()
    grid, _ = voxelize_room(scenes[2], 0.05)
    np.testing.assert_array_equal(np.bincount(grid.ravel(), minlength=labels.NUM_CLASSES), expected["voxel_counts_2"])


def test_same_seed_same_room_and_different_seeds_differ() -> None:
    assert build_scene(17) == build_scene(17)
    assert build_scene(17).primitives != build_scene(18).primitives


@pytest.mark.parametrize("seed", range(8))
def test_furniture_sizes_are_plausible(seed: int) -> None:
    rng = np.random.default_rng(seed)

    def size(piece: fu.Piece) -> np.ndarray:
        return np.ptp(piece.bounds(), axis=0)

    def height_of(piece: fu.Piece, label: int) -> float:
        return max(p.bounds()[1, 2] for p in piece.parts if p.label == label)

    chair = fu.chair(rng)
    assert 0.75 <= size(chair)[2] <= 1.0 and 0.4 <= size(chair)[0] <= 0.55
    assert 0.7 <= height_of(fu.table(rng, "dining"), labels.TABLE) <= 0.8
    assert 0.35 <= height_of(fu.table(rng, "coffee"), labels.TABLE) <= 0.5
    bed = fu.bed(rng)
    assert 1.95 <= size(bed)[1] <= 2.25 and 0.9 <= size(bed)[0] <= 1.85
    sofa = fu.sofa(rng)
    assert 0.8 <= size(sofa)[1] <= 0.95 and 1.4 <= size(sofa)[0] <= 2.6 and size(sofa)[2] <= 1.1
    assert 1.85 <= size(fu.wardrobe(rng, 2.5))[2] <= 2.2
    tv = fu.tv_unit(rng)
    screen = max((p for p in tv.parts if p.label == labels.TV), key=lambda p: np.prod(np.ptp(p.bounds(), axis=0)[[0, 2]]))
    assert 0.04 <= np.ptp(screen.bounds(), axis=0)[1] <= 0.08  # a thin screen
    labels_of = {label for piece in (bed, sofa, tv, fu.bookshelf(rng, 2.4)) for label in (p.label for p in piece.parts)}
    assert labels.OBJECTS in labels_of  # pillows, books, items


def test_mesh_carries_one_class_per_face_and_the_solid_volume() -> None:
    scene = build_scene(6)
    labelled = scene_mesh(scene)
    assert len(labelled.face_labels) == len(labelled.mesh.faces)
    assert set(np.unique(labelled.face_labels)) == scene.labels_present()
    boxes_only = [p for p in scene.primitives if isinstance(p, Box)]
    box_mesh = scene_mesh(Scene(scene.seed, scene.room, scene.room_type, tuple(boxes_only), ()))
    analytic = sum(8 * np.prod(p.half_size) for p in boxes_only)
    assert box_mesh.mesh.volume == pytest.approx(analytic, rel=1e-9)
    colours = labelled.coloured().visual.face_colors[:, :3]
    np.testing.assert_array_equal(colours, labels.COLORS[labelled.face_labels])
    assert any(isinstance(p, Cylinder) for p in scene.primitives)
