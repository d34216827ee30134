"""The semantic voxelizer against analytic volumes, on plain, offset and rotated map grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scfusion_ti import labels
from scfusion_ti.geometry import world_to_map_for_up
from sim_sensor.primitives import Box, Cylinder, Oval
from sim_sensor.scene import build_scene
from sim_sensor.voxelize import room_grid, voxelize, voxelize_room

VOXEL = 0.05


def _grid_around(lo_world: np.ndarray, hi_world: np.ndarray, world_to_map: np.ndarray, offset: float) -> tuple:
    """A map-frame grid covering a world box with a margin, its origin shifted by `offset` voxels."""
    corners = np.array([[x, y, z] for x in (lo_world[0], hi_world[0]) for y in (lo_world[1], hi_world[1]) for z in (lo_world[2], hi_world[2])])
    in_map = corners @ world_to_map[:3, :3].T
    origin = np.floor(in_map.min(axis=0) / VOXEL) * VOXEL - 3 * VOXEL + offset * VOXEL
    shape = tuple(int(n) for n in np.ceil((in_map.max(axis=0) - origin) / VOXEL) + 3)
    return origin, shape


def _within_one_layer(count: int, extents: np.ndarray) -> bool:
    """count * v^3 lies between the volumes of the box shrunk and grown by one voxel per axis."""
    volume = count * VOXEL**3
    return float(np.prod(np.maximum(extents - VOXEL, 0))) <= volume <= float(np.prod(extents + VOXEL))


@pytest.mark.parametrize("up, offset", [("y", 0.0), ("y", 0.5), ("z", 0.0), ("z", 0.5), ("x", 0.37)])
def test_box_fills_its_analytic_volume(up: str, offset: float) -> None:
    rng = np.random.default_rng(7)
    world_to_map = world_to_map_for_up(up)
    for _ in range(5):
        extents = rng.uniform(0.3, 1.2, size=3)
        center = rng.uniform(-2, 2, size=3)
        box = Box(center=tuple(center), half_size=tuple(extents / 2), label=labels.TABLE)
        origin, shape = _grid_around(center - extents / 2, center + extents / 2, world_to_map, offset)
        grid = voxelize([box], origin, shape, VOXEL, world_to_map)
        count = int((grid == labels.TABLE).sum())
        assert _within_one_layer(count, extents), (count * VOXEL**3, np.prod(extents))
        assert set(np.unique(grid)) == {0, labels.TABLE}


def test_aligned_box_gives_exact_counts_per_axis() -> None:
    # Box faces halfway between voxel centres: exactly extent / v voxels along each axis.
    box = Box(center=(0.5, 0.3, 0.2), half_size=(0.5, 0.3, 0.2), label=labels.BED)
    grid = voxelize([box], np.array([-0.1, -0.1, -0.1]), (30, 20, 15), VOXEL)
    filled = np.argwhere(grid == labels.BED)
    assert len(filled) == 20 * 12 * 8
    assert filled.min(axis=0).tolist() == [2, 2, 2] and filled.max(axis=0).tolist() == [21, 13, 9]


def test_rotated_grid_is_the_world_grid_turned() -> None:
    """z-up to y-up takes world (x, y, z) to map (x, z, -y): the map grid is the world grid with
    its y and z axes swapped and the new z reversed."""
    scene = build_scene(3)
    world_origin = np.array([0.4, 0.6, 0.2])
    shape = (40, 36, 32)  # world x, y, z
    world = voxelize(scene, world_origin, shape, VOXEL)
    world_to_map = world_to_map_for_up("z")
    # Map voxel (i, j, k) covers world x in cell i, z in cell j, y in cell (ny - 1 - k).
    map_origin = np.array([world_origin[0], world_origin[2], -(world_origin[1] + shape[1] * VOXEL)])
    in_map = voxelize(scene, map_origin, (shape[0], shape[2], shape[1]), VOXEL, world_to_map)
    np.testing.assert_array_equal(in_map, np.transpose(world, (0, 2, 1))[:, :, ::-1])
    assert len(np.unique(world)) >= 3  # the window saw floor, wall and more


def test_yawed_box_and_cylinder_volumes() -> None:
    box = Box(center=(0.0, 0.0, 0.5), half_size=(0.6, 0.25, 0.4), label=labels.SOFA, yaw=math.radians(33))
    cylinder = Cylinder(center_xy=(2.0, 0.0), z_min=0.0, z_max=0.9, radius=0.35, label=labels.OBJECTS)
    grid = voxelize([box, cylinder], np.array([-1.5, -1.5, -0.2]), (100, 60, 30), VOXEL)
    box_volume = (grid == labels.SOFA).sum() * VOXEL**3
    cylinder_volume = (grid == labels.OBJECTS).sum() * VOXEL**3
    assert box_volume == pytest.approx(1.2 * 0.5 * 0.8, rel=0.08)
    assert math.pi * (0.35 - VOXEL) ** 2 * 0.85 <= cylinder_volume <= math.pi * (0.35 + VOXEL) ** 2 * 0.95


def _ellipse_perimeter(a: float, b: float) -> float:
    """Ramanujan's second approximation (relative error below 1e-9 for these ratios)."""
    h = ((a - b) / (a + b)) ** 2
    return math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))


@pytest.mark.parametrize("yaw", [0.0, 0.4, math.radians(90), 2.5])
def test_oval_fills_its_analytic_volume(yaw: float) -> None:
    """Voxel centres inside the oval: their cells cover it shrunk by a cell's half diagonal and lie
    within it grown by as much (Steiner: area of an ellipse grown by r = area + perimeter r + pi r^2)."""
    a, b, z0, z1 = 0.7, 0.35, 0.1, 0.8
    oval = Oval(center_xy=(0.31, -0.22), z_min=z0, z_max=z1, radii=(a, b), label=labels.TABLE, yaw=yaw)
    grid = voxelize([oval], np.array([-1.0, -1.0, 0.0]), (40, 40, 20), VOXEL)
    volume = (grid == labels.TABLE).sum() * VOXEL**3
    r, area, perimeter = VOXEL * math.sqrt(0.5), math.pi * a * b, _ellipse_perimeter(a, b)
    assert (area - perimeter * r) * (z1 - z0 - VOXEL) <= volume <= (area + perimeter * r + math.pi * r * r) * (z1 - z0 + VOXEL)
    assert volume == pytest.approx(area * (z1 - z0), rel=0.05)


def test_turned_solids_voxelize_exactly() -> None:
    """Every voxel whose centre lies in a yawed box, a cylinder or a yawed oval gets its label and
    no other does: the bounding boxes that limit the search never cut a solid short."""
    rng = np.random.default_rng(3)
    origin, shape = np.array([-1.2, -1.1, -0.05]), (48, 44, 24)
    axes = [origin[k] + (np.arange(shape[k]) + 0.5) * VOXEL for k in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    for _ in range(6):
        centre = rng.uniform(-0.3, 0.3, size=2)
        solids = [
            Box(center=(*centre, 0.5), half_size=tuple(rng.uniform(0.02, 0.6, size=3)), label=labels.BED, yaw=float(rng.uniform(-3, 3))),
            Cylinder(center_xy=tuple(centre), z_min=0.1, z_max=0.9, radius=float(rng.uniform(0.01, 0.5)), label=labels.CHAIR),
            Oval(center_xy=tuple(centre), z_min=0.2, z_max=0.7, radii=tuple(rng.uniform(0.02, 0.7, size=2)),
                 label=labels.TABLE, yaw=float(rng.uniform(-3, 3))),
        ]
        for solid in solids:
            grid = voxelize([solid], origin, shape, VOXEL)
            expected = solid.contains(centres, min_half=0.5 * VOXEL).reshape(shape)
            np.testing.assert_array_equal(grid == solid.label, expected)
            assert expected.any()


def test_oval_distance_bounds_and_mesh() -> None:
    oval = Oval(center_xy=(1.0, 2.0), z_min=0.2, z_max=0.9, radii=(0.8, 0.35), label=labels.TABLE, yaw=0.7)
    angles = np.linspace(0, 2 * math.pi, 200_001)
    c, s = math.cos(0.7), math.sin(0.7)
    local = np.stack([0.8 * np.cos(angles), 0.35 * np.sin(angles)], axis=1)
    outline = local @ np.array([[c, s], [-s, c]]) + np.array([1.0, 2.0])
    points = np.random.default_rng(1).uniform([-0.5, 0.5], [2.5, 3.5], size=(500, 2))
    nearest = np.min(np.linalg.norm(points[:, None] - outline[None, ::50], axis=2), axis=1)
    inside = oval.contains_xy(points)
    assert inside.any() and (~inside).any()
    np.testing.assert_allclose(oval.distance_xy(points)[~inside], nearest[~inside], atol=2e-4)
    assert np.all(oval.distance_xy(points)[inside] == 0.0)
    above = np.c_[points, np.full(len(points), 1.2)]
    np.testing.assert_allclose(oval.distance(above), np.hypot(oval.distance_xy(points), 0.3))
    bounds = oval.bounds()
    np.testing.assert_allclose(bounds[:, :2], [outline.min(axis=0), outline.max(axis=0)], atol=1e-9)  # tight
    mesh = oval.to_mesh()
    assert np.all(mesh.vertices >= bounds[0] - 1e-9) and np.all(mesh.vertices <= bounds[1] + 1e-9)
    assert mesh.volume == pytest.approx(math.pi * 0.8 * 0.35 * 0.7, rel=0.01)
    moved = oval.moved(math.pi / 2, np.array([1.0, 0.0, 0.5]))
    assert moved.center_xy == pytest.approx((-1.0, 1.0)) and moved.yaw == pytest.approx(0.7 + math.pi / 2)
    assert moved.z_range == pytest.approx((0.7, 1.4))


def test_overlap_priority_does_not_depend_on_order() -> None:
    wall = Box(center=(0.0, 0.0, 0.0), half_size=(0.5, 0.5, 0.5), label=labels.WALL)
    thing = Box(center=(0.3, 0.0, 0.0), half_size=(0.4, 0.2, 0.2), label=labels.OBJECTS)
    args = (np.array([-1.0, -1.0, -1.0]), (40, 40, 40), VOXEL)
    forward, backward = voxelize([wall, thing], *args), voxelize([thing, wall], *args)
    np.testing.assert_array_equal(forward, backward)
    assert forward[26, 20, 20] == labels.OBJECTS  # inside both: the object wins over the wall
    assert forward[12, 20, 20] == labels.WALL


def test_thin_parts_still_get_one_voxel_layer() -> None:
    pane = Box(center=(0.0, 0.013, 1.0), half_size=(0.5, 0.01, 0.5), label=labels.WINDOW)  # 2 cm thick
    leg = Cylinder(center_xy=(0.52, 0.52), z_min=0.0, z_max=0.5, radius=0.015, label=labels.CHAIR)
    grid = voxelize([pane, leg], np.array([-1.0, -1.0, 0.0]), (40, 40, 40), VOXEL)
    pane_voxels = np.argwhere(grid == labels.WINDOW)
    assert len(np.unique(pane_voxels[:, 1])) == 1  # exactly one layer across the pane
    assert len(pane_voxels) == 20 * 20
    leg_columns = {tuple(v[:2]) for v in np.argwhere(grid == labels.CHAIR)}
    assert 1 <= len(leg_columns) <= 4
    assert (grid == labels.CHAIR).sum() == 10 * len(leg_columns)


def test_submap_equals_the_slice_of_the_room_grid() -> None:
    scene = build_scene(5)
    full, origin = voxelize_room(scene, VOXEL)
    corner = np.array([7, 11, 2])
    sub = voxelize(scene, origin + corner * VOXEL, (64, 64, 40), VOXEL)
    expected = np.zeros_like(sub)
    piece = full[corner[0] : corner[0] + 64, corner[1] : corner[1] + 64, corner[2] : corner[2] + 40]
    expected[: piece.shape[0], : piece.shape[1], : piece.shape[2]] = piece
    np.testing.assert_array_equal(sub, expected)


def test_room_grid_holds_the_shell() -> None:
    scene = build_scene(2)
    grid, origin = voxelize_room(scene, VOXEL)
    _, shape = room_grid(scene, VOXEL)
    assert grid.shape == shape and grid.dtype == np.uint8
    floor_layer = int(round(-origin[2] / VOXEL)) - 1  # the voxel layer just below z = 0
    inside = scene.room.contains_xy(np.array([scene.room.centroid_xy()]))[0]
    i, j = ((scene.room.centroid_xy() - origin[:2]) / VOXEL).astype(int)
    assert inside and grid[i, j, floor_layer] == labels.FLOOR and grid[i, j, floor_layer + 1] != labels.FLOOR
    ceiling_layer = int((scene.room.height - origin[2]) / VOXEL) + 1
    assert grid[i, j, ceiling_layer] == labels.CEILING
