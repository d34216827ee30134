"""v2 rooms: shapes, sizes, families, every class, exact non-interpenetration of turned pieces,
walkable floor from sparse to cluttered rooms, the new furniture, and its mesh."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from scfusion_ti import labels
from sim_sensor import furniture_family as fv
from sim_sensor.families import FAMILIES, FAMILY_NAMES
from sim_sensor.freespace import clearance, floor_raster, in_band, obstacle_mask
from sim_sensor.primitives import Box, Cylinder, Oval, Primitive
from sim_sensor.scene import Scene, build_scene, family_of, scene_mesh

SEEDS = range(30)
_DIRECTIONS = np.stack([np.cos(t := np.linspace(0, 2 * math.pi, 3600, endpoint=False)), np.sin(t)], axis=1)


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [build_scene(seed, "v2") for seed in SEEDS]


def _support(primitive: Primitive, u: np.ndarray) -> np.ndarray:
    """How far the primitive's footprint reaches along each unit direction u (N, 2)."""
    if isinstance(primitive, Cylinder):
        return u @ np.asarray(primitive.center_xy) + primitive.radius
    c, s = math.cos(primitive.yaw), math.sin(primitive.yaw)
    along, across = u @ np.array([c, s]), u @ np.array([-s, c])
    if isinstance(primitive, Box):
        hx, hy = primitive.half_size[:2]
        return u @ np.asarray(primitive.center[:2]) + hx * np.abs(along) + hy * np.abs(across)
    assert isinstance(primitive, Oval)
    return u @ np.asarray(primitive.center_xy) + np.hypot(primitive.radii[0] * along, primitive.radii[1] * across)


def _penetration(a: Primitive, b: Primitive) -> float:
    """How deep two solids (vertical prisms) overlap: their overlap in z or, if less, along the
    direction (of many, the boxes' own axes among them) in which their footprints overlap least.
    Separation along any one direction proves them apart, so this never understates it."""
    z = min(a.z_range[1], b.z_range[1]) - max(a.z_range[0], b.z_range[0])
    axes = [
        np.array([[math.cos(p.yaw), math.sin(p.yaw)], [-math.sin(p.yaw), math.cos(p.yaw)]]) for p in (a, b) if isinstance(p, Box)
    ]
    u = np.concatenate([_DIRECTIONS, *axes, *[-x for x in axes]])
    return min(z, float((_support(a, u) + _support(b, -u)).min()))


def _outline(primitive: Primitive, spacing: float = 0.01) -> np.ndarray:
    """Points every `spacing` (or closer) round a primitive's footprint."""
    if isinstance(primitive, Box):
        corners = primitive.footprint_polygon()
        edges = zip(corners, np.roll(corners, -1, axis=0))
        return np.concatenate([a + np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / spacing)))[:, None] * (b - a) for a, b in edges])
    radii = (primitive.radius,) * 2 if isinstance(primitive, Cylinder) else primitive.radii
    yaw = 0.0 if isinstance(primitive, Cylinder) else primitive.yaw
    t = np.linspace(0, 2 * math.pi, max(16, int(2 * math.pi * max(radii) / spacing)), endpoint=False)
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.stack([radii[0] * np.cos(t), radii[1] * np.sin(t)], axis=1)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(primitive.center_xy)


def test_shells_vary_in_shape_size_height_and_openings(scenes: list[Scene]) -> None:
    shapes = collections.Counter(scene.room.shape for scene in scenes)
    assert shapes["rectangle"] >= 3 and shapes["L"] >= 3 and shapes["U"] >= 3
    heights = [scene.room.height for scene in scenes]
    assert 2.2 <= min(heights) < 2.4 and 3.2 < max(heights) <= 3.5
    for scene in scenes:
        family = FAMILIES[scene.family]
        sides = np.ptp(scene.room.extent_xy, axis=0)
        assert np.all(sides >= min(family.side[0], 3.4) - 1e-9) and np.all(sides <= max(family.side[1], 6.0) + 1e-9)
        assert family.height[0] <= scene.room.height <= family.height[1]
        floors = [p for p in scene.primitives if p.label == labels.FLOOR and p.group < 0]
        assert all(p.bounds()[1, 2] == pytest.approx(0.0) for p in floors)
        kinds = collections.Counter(o.kind for o in scene.room.openings)
        assert kinds["door"] >= 1 and kinds["window"] >= 1
    windows = [o for scene in scenes for o in scene.room.openings if o.kind == "window"]
    doors = [o for scene in scenes for o in scene.room.openings if o.kind == "door"]
    assert min(o.z0 for o in windows) < 0.5 and max(o.z0 for o in windows) > 1.2  # sills v1 never has
    assert max(o.u1 - o.u0 for o in windows) > 2.0 and max(o.u1 - o.u0 for o in doors) > 1.2  # double doors


def test_every_class_occurs_in_v2_rooms(scenes: list[Scene]) -> None:
    present = [scene.labels_present() for scene in scenes]
    assert set().union(*present) == set(range(1, labels.NUM_CLASSES))
    assert sum(len(p) >= 6 for p in present) >= 0.7 * len(scenes)
    assert len({scene.room_type for scene in scenes}) >= 4


def test_rooms_carry_their_family(scenes: list[Scene]) -> None:
    assert {scene.family for scene in scenes} == set(FAMILY_NAMES)
    for scene in scenes:
        assert scene.generator == "v2" and scene.family == family_of(scene.seed)
        info = scene.to_json()
        assert info["generator"] == "v2" and info["family"] == scene.family
        assert all("yaw" in piece for piece in info["pieces"])
    shares = collections.Counter(family_of(seed) for seed in range(1000))  # cheap: nothing is built
    assert set(shares) == set(FAMILY_NAMES) and min(shares.values()) > 150
    with pytest.raises(ValueError):
        family_of(-1)


def test_pieces_do_not_interpenetrate_each_other_or_the_shell(scenes: list[Scene]) -> None:
    """Solids of different pieces (and of a piece and the shell) overlap by less than 1 mm,
    exactly for turned boxes, cylinders and ovals."""
    for scene in scenes:
        bounds = np.array([p.bounds() for p in scene.primitives])
        groups = np.array([p.group for p in scene.primitives])
        overlap = np.minimum(bounds[:, None, 1], bounds[None, :, 1]) - np.maximum(bounds[:, None, 0], bounds[None, :, 0])
        near = (overlap.min(axis=2) >= 1e-3) & (groups[:, None] < groups[None, :])  # boxes that overlap: check exactly
        for i, j in np.argwhere(near):
            a, b = scene.primitives[i], scene.primitives[j]
            assert _penetration(a, b) < 1e-3, (scene.seed, a, b)


def test_the_overlap_measure_tells_turned_neighbours_from_overlapping_ones() -> None:
    square = Box(center=(0.0, 0.0, 0.5), half_size=(0.5, 0.5, 0.5), label=labels.TABLE, yaw=math.pi / 4)
    beside = Box(center=(0.9, 0.9, 0.5), half_size=(0.5, 0.5, 0.5), label=labels.BED)  # AABBs overlap, solids 6.6 cm apart
    into = Box(center=(0.75, 0.75, 0.5), half_size=(0.5, 0.5, 0.5), label=labels.BED)  # its corner 14.6 cm into the diamond
    oval = Oval(center_xy=(0.0, 1.0), z_min=0.0, z_max=1.0, radii=(0.6, 0.29), label=labels.SOFA)
    assert _penetration(square, beside) == pytest.approx(0.5 - 0.8 / math.sqrt(2), abs=1e-4)
    assert _penetration(square, into) == pytest.approx(0.5 - 0.5 / math.sqrt(2), abs=1e-4)
    assert _penetration(square, oval) == pytest.approx(0.5 * math.sqrt(2) - 0.71, abs=1e-4)  # 0.29 below, apart by 3 mm
    assert _penetration(square, Cylinder((0.0, 0.0), 1.2, 1.5, 0.3, labels.CHAIR)) < 0  # above it


def test_furniture_stands_inside_the_room_on_the_floor(scenes: list[Scene]) -> None:
    for scene in scenes:
        for primitive in scene.primitives:
            if primitive.group >= 0:
                assert scene.room.contains_xy(_outline(primitive)).all(), (scene.seed, primitive)
        for piece in scene.pieces:
            lo, hi = piece.bounds
            assert hi[2] < scene.room.height
            wall_mounted = piece.name == "tv" and lo[2] > 0.5
            assert wall_mounted or lo[2] == pytest.approx(0.0, abs=1e-9), (scene.seed, piece.name)


def test_rooms_stay_walkable_from_sparse_to_cluttered(scenes: list[Scene]) -> None:
    covered = []
    for scene in scenes:
        raster = floor_raster(scene.room, 0.05)
        field = clearance(obstacle_mask(scene.room, raster, scene.primitives), raster)
        open_area = (field >= 0.5).sum() * 0.05**2
        assert open_area >= min(3.0, 0.2 * scene.room.floor_area), scene.seed
        assert open_area <= 0.9 * scene.room.floor_area  # furnished, not empty
        covered.append(sum(np.prod(np.ptp(p.bounds, axis=0)[:2]) for p in scene.pieces) / scene.room.floor_area)
    assert min(covered) < 0.12 and max(covered) > 0.3
    counts = [len(scene.pieces) for scene in scenes]
    assert min(counts) <= 4 and max(counts) >= 12


def test_clearance_never_overstates_the_distance_to_turned_solids(scenes: list[Scene]) -> None:
    for scene in scenes[:6]:
        raster = floor_raster(scene.room, 0.05)
        field = clearance(obstacle_mask(scene.room, raster, scene.primitives), raster)
        xy = raster.centres().reshape(-1, 2)
        nearest = np.full(len(xy), np.inf)
        for p in scene.primitives:
            if p.group >= 0 and in_band(p):
                z = np.full((len(xy), 1), 0.5 * sum(p.z_range))
                nearest = np.minimum(nearest, p.distance(np.concatenate([xy, z], axis=1)))
        assert np.all(field.ravel() <= nearest + 1e-9), scene.seed


def test_pieces_turn_any_way(scenes: list[Scene]) -> None:
    def off_axis(yaw: float) -> bool:
        return abs((yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4) > math.radians(1)

    turned = [scene for scene in scenes if any(off_axis(p.yaw) for p in scene.pieces)]
    assert len(turned) >= len(scenes) / 3
    names = collections.Counter(p.name for scene in scenes for p in scene.pieces)
    for name in ("bed", "sofa", "tv", "shelves", "wardrobe", "drawers", "desk", "dining table", "clutter"):
        assert names[name] > 0, name
    assert names["bunk bed"] + names["L-sofa"] > 0
    assert any(isinstance(p, Oval) for scene in scenes for p in scene.primitives)


def test_same_seed_same_room_and_generators_differ() -> None:
    assert build_scene(11, "v2") == build_scene(11, "v2")
    assert build_scene(11, "v2").primitives != build_scene(12, "v2").primitives
    assert build_scene(11, "v2").primitives != build_scene(11).primitives
    with pytest.raises(ValueError):
        build_scene(1, "v3")


def _size(piece: fv.Piece) -> np.ndarray:
    return np.ptp(piece.bounds(), axis=0)


def _top(piece: fv.Piece, label: int) -> float:
    return max(p.bounds()[1, 2] for p in piece.parts if p.label == label)


@pytest.mark.parametrize("seed", range(6))
def test_v2_furniture_is_plausible(seed: int) -> None:
    rng = np.random.default_rng(seed)
    family = FAMILIES[FAMILY_NAMES[seed % len(FAMILY_NAMES)]]
    for kind, (_, _, heights) in fv.TABLE_SIZES.items():
        for shape in ("rectangle", "round", "oval"):
            table = fv.table(rng, family, kind, shape)
            assert heights[0] <= _top(table, labels.TABLE) <= heights[1]
    oval = fv.table(rng, family, "dining", "oval")
    assert any(isinstance(p, Oval) and p.label == labels.TABLE for p in oval.parts) and not oval.against_wall
    for chair in (fv.dining_chair(rng, family), fv.office_chair(rng, family), fv.armchair(rng, family)):
        assert 0.6 <= _size(chair)[2] <= 1.35 and {p.label for p in chair.parts} <= {labels.CHAIR, labels.OBJECTS}
    stool = fv.stool(rng, family)
    assert 0.42 <= _size(stool)[2] <= 0.8 and _size(stool)[0] <= 0.45
    spokes = [p for p in fv.office_chair(rng, family).parts if isinstance(p, Box) and p.yaw != 0.0]
    assert len(spokes) == 5  # the star base: turned boxes inside a piece
    two, three, corner = (fv.sofa(rng, family, kind) for kind in ("two", "three", "L"))
    assert 1.1 <= _size(two)[0] <= 2.3 and 1.6 <= _size(three)[0] <= 3.1 and _size(corner)[1] > 1.3
    assert corner.name == "L-sofa" and _size(corner)[1] > _size(three)[1] - 0.3
    single, double = fv.bed(rng, family, "single"), fv.bed(rng, family, "double")
    assert _size(single)[0] <= 1.15 and 1.3 <= _size(double)[0] <= 2.1 and 1.9 <= _size(double)[1] <= 2.3
    bunk = fv.bunk_bed(rng, family, 2.3)
    mattresses = sorted(p.bounds()[1, 2] for p in bunk.parts if p.label == labels.BED and np.ptp(p.bounds(), axis=0)[0] > 1.5)
    assert mattresses[0] < 0.6 and mattresses[-1] > 1.2 and _size(bunk)[2] <= 2.25
    assert labels.OBJECTS in {p.label for p in bunk.parts}
    wardrobe = fv.wardrobe(rng, family, 2.3)
    assert 1.7 <= _size(wardrobe)[2] <= 2.3 and 0.6 <= _size(wardrobe)[0] <= 2.7
    drawers = fv.chest_of_drawers(rng, family, 2.3)
    fronts = [p for p in drawers.parts if np.ptp(p.bounds(), axis=0)[1] < 0.02 and np.ptp(p.bounds(), axis=0)[2] > 0.05]
    assert len(fronts) >= 2
    for kind in fv.CABINET_SIZES:
        cabinet = fv.cabinet(rng, family, kind, 2.3)
        assert _top(cabinet, labels.FURNITURE) <= fv.CABINET_SIZES[kind][2][1] + 1e-9
    for max_height in (2.1, 3.0):
        tv = fv.tv_unit(rng, family, max_height)
        screen = max((p for p in tv.parts if p.label == labels.TV), key=lambda p: np.prod(np.ptp(p.bounds(), axis=0)[[0, 2]]))
        assert 0.03 <= np.ptp(screen.bounds(), axis=0)[1] <= 0.1 and tv.bounds()[1, 2] <= max_height
        assert 0.3 <= np.ptp(screen.bounds(), axis=0)[0] <= 1.9


def test_objects_stand_on_floors_beds_shelves_and_tables() -> None:
    rng = np.random.default_rng(0)
    family = FAMILIES["eclectic"]
    def holds_objects(make) -> bool:  # in at least one of a few tries
        return any(labels.OBJECTS in {p.label for p in make().parts} for _ in range(8))
    assert holds_objects(lambda: fv.shelves(rng, family, 2.3))
    assert holds_objects(lambda: fv.table(rng, family, "dining", "oval"))
    assert holds_objects(lambda: fv.bed(rng, family, "double"))
    items = [fv.floor_item(rng) for _ in range(20)]
    assert all({p.label for p in item.parts} == {labels.OBJECTS} and item.bounds()[0, 2] == pytest.approx(0.0) for item in items)
    on_beds = [p for p in fv.bed(rng, family, "single").parts if p.label == labels.OBJECTS]
    assert on_beds  # at least the pillow


def test_mesh_carries_one_class_per_face_and_the_solid_volume(scenes: list[Scene]) -> None:
    scene = next(s for s in scenes if any(isinstance(p, Oval) for p in s.primitives))
    labelled = scene_mesh(scene)
    assert len(labelled.face_labels) == len(labelled.mesh.faces)
    assert set(np.unique(labelled.face_labels)) == scene.labels_present()
    boxes = [p for p in scene.primitives if isinstance(p, Box)]
    box_mesh = scene_mesh(Scene(scene.seed, scene.room, scene.room_type, tuple(boxes), ()))
    assert box_mesh.mesh.volume == pytest.approx(sum(8 * np.prod(p.half_size) for p in boxes), rel=1e-9)
