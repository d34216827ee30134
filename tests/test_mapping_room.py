"""The occupancy map after a short sweep through the analytic box room, against the room's exact
geometry and the exactly rendered depth: surfaces, free space, unknown space, renders, exports."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.labels import COLORS, WALL
from scfusion_ti.mapping import STATE_EMPTY, STATE_OCCUPIED, STATE_UNKNOWN, DepthIntegrator, OccupancyMap
from scfusion_ti.mapping.export import MAP_NPZ_KEYS, write_map_npz
from scfusion_ti.mapping.mesh import (
    FRAME_COMMENT,
    UNLABELLED_COLOR,
    occupied_points,
    occupied_surface_mesh,
    write_mesh_ply,
    write_points_ply,
)
from scfusion_ti.testing.analytic_room import Room, box_room, orbit_trajectory

WIDTH, HEIGHT = 160, 120
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
WORLD_TO_MAP = world_to_map_for_up("z")
VOXEL = 0.05
SIGMA = 0.7 * VOXEL
FRAMES = 12


@dataclass
class Scan:
    room: Room
    poses: list[np.ndarray]
    depths: list[np.ndarray]
    occupancy_map: OccupancyMap
    exported: dict[str, np.ndarray]
    centres_world: np.ndarray  # (X, Y, Z, 3) world positions of the exported crop's voxel centres
    # Per frame, per crop voxel (flattened): camera depth of the centre, and the true depth
    # measured at its nearest pixel (0 outside the image or behind the camera).
    z: np.ndarray
    measured: np.ndarray


@pytest.fixture(scope="module")
def scan(taichi_cpu) -> Scan:
    room = box_room()
    poses = orbit_trajectory(FRAMES)
    depths = [room.render_depth(pose, K, WIDTH, HEIGHT) for pose in poses]
    config = Config()
    occupancy_map = OccupancyMap.around_camera(config.map, poses[0], WORLD_TO_MAP)
    integrator = DepthIntegrator(config.input, config.sensor_model)
    for depth, pose in zip(depths, poses):
        stats = integrator.integrate(occupancy_map, depth, K, pose)
        assert stats.integrated and not stats.out_of_extent
    exported = occupancy_map.export(config.sensor_model.observed_weight)
    shape = exported["state"].shape
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    centres_map = exported["origin"] + (grid + 0.5) * exported["voxel_size"]
    centres_world = centres_map @ np.linalg.inv(WORLD_TO_MAP)[:3, :3].T
    z, measured = [], []
    for depth, pose in zip(depths, poses):
        world_to_camera = np.linalg.inv(pose)
        camera = centres_world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(K[0, 0] * camera[:, 0] / camera[:, 2] + K[0, 2] + 0.5)
            v = np.floor(K[1, 1] * camera[:, 1] / camera[:, 2] + K[1, 2] + 0.5)
        inside = (camera[:, 2] > 0) & (u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT)
        seen = np.zeros(len(grid), np.float32)
        seen[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
        z.append(camera[:, 2])
        measured.append(seen)
    return Scan(
        room, poses, depths, occupancy_map, exported, centres_world.reshape(*shape, 3), np.array(z), np.array(measured)
    )


def flat(scan: Scan, key: str) -> np.ndarray:
    return scan.exported[key].reshape(-1)


def surface_layer(state: np.ndarray) -> np.ndarray:
    """Occupied voxels with an empty 6-neighbour (the visible surface)."""
    occupied, empty = state == STATE_OCCUPIED, np.pad(state == STATE_EMPTY, 1)
    touching = np.zeros_like(occupied)
    for axis in range(3):
        for shift in (-1, 1):
            touching |= np.roll(empty, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return occupied & touching


def test_the_extent_is_centred_on_the_first_camera(scan) -> None:
    occupancy_map = scan.occupancy_map
    camera = (WORLD_TO_MAP @ scan.poses[0])[:3, 3]
    extent = np.asarray(occupancy_map.shape) * VOXEL
    centre = occupancy_map.origin + extent / 2
    block = VOXEL * occupancy_map.block_size
    assert np.all(np.abs((centre - camera)[[0, 2]]) <= block / 2 + 1e-9)
    assert 3.2 <= camera[1] - occupancy_map.origin[1] < 3.2 + block


def test_the_visible_surface_lies_within_one_voxel_of_the_true_surface(scan) -> None:
    layer = surface_layer(scan.exported["state"])
    assert layer.sum() > 2000
    distance = scan.room.surface_distance(scan.centres_world[layer])
    assert np.mean(distance <= VOXEL) >= 0.98


def test_every_occupied_voxel_is_solid_or_just_behind_an_observed_surface(scan) -> None:
    occupied = flat(scan, "state") == STATE_OCCUPIED
    centres = scan.centres_world.reshape(-1, 3)[occupied]
    solid = scan.room.is_solid(centres)
    # In a solid: at most 6 sigma (plus the half voxel of a centre) behind the air it was seen from.
    assert np.all(scan.room.distance_to_air(centres[solid]) <= 6 * SIGMA + VOXEL / 2)
    # In the air: on a surface up to discretisation, or behind a surface some frame saw, within
    # 6 sigma (behind the 0.2 m walls, which are thinner than 6 sigma).
    air = ~solid
    behind = (scan.z[:, occupied] - scan.measured[:, occupied] > 0) & (
        scan.z[:, occupied] - scan.measured[:, occupied] <= 6 * SIGMA + VOXEL / 2
    ) & (scan.measured[:, occupied] > 0)
    on_surface = scan.room.distance_to_solid(centres) <= VOXEL
    assert np.all(on_surface[air] | behind[:, air].any(axis=0))


def test_the_true_surface_in_view_is_occupied(scan) -> None:
    centres = scan.centres_world.reshape(-1, 3)
    solid = scan.room.is_solid(centres)
    near_air = np.zeros(len(centres), bool)
    near_air[solid] = scan.room.distance_to_air(centres[solid]) <= VOXEL
    # Seen: some frame's pixel shows this very surface (the voxel just behind what it measured).
    gap = scan.z - scan.measured
    seen = ((scan.measured > 0) & (gap > 0) & (gap <= VOXEL)).any(axis=0)
    surface_in_view = near_air & seen
    assert surface_in_view.sum() > 2000
    assert np.mean(flat(scan, "state")[surface_in_view] == STATE_OCCUPIED) >= 0.90


def test_the_space_between_camera_and_walls_is_empty(scan) -> None:
    centres = scan.centres_world.reshape(-1, 3)
    clear_air = scan.room.distance_to_solid(centres) > 6 * SIGMA + VOXEL
    in_front = ((scan.measured > 0) & (scan.z > 0.2) & (scan.z < scan.measured - 0.2)).any(axis=0)
    free = clear_air & in_front
    assert free.sum() > 50_000
    state = flat(scan, "state")[free]
    assert np.all(state != STATE_OCCUPIED)
    assert np.mean(state == STATE_EMPTY) >= 0.99


def test_voxels_beyond_the_reach_of_the_rays_stay_unknown(scan) -> None:
    gap = scan.z - scan.measured
    reached = ((scan.measured > 0) & (scan.z > 0) & (gap <= 6 * SIGMA + VOXEL)).any(axis=0)
    unreached = ~reached
    assert unreached.sum() > 50_000
    assert np.all(flat(scan, "state")[unreached] == STATE_UNKNOWN)
    # Deep inside the walls and objects in particular.
    centres = scan.centres_world.reshape(-1, 3)
    solid = scan.room.is_solid(centres)
    deep = np.zeros(len(centres), bool)
    deep[solid] = scan.room.distance_to_air(centres[solid]) > 6 * SIGMA + VOXEL
    assert deep.sum() > 500 and np.all(flat(scan, "state")[deep] == STATE_UNKNOWN)


def test_a_render_from_a_scanned_pose_matches_the_true_depth(scan) -> None:
    for index in (0, FRAMES // 2):
        depth, labels = scan.occupancy_map.render(scan.poses[index], K, WIDTH, HEIGHT)
        truth = scan.depths[index]
        hit = depth > 0
        assert np.mean(hit[truth > 0]) >= 0.97
        assert np.mean(np.abs(depth - truth)[hit & (truth > 0)] <= 2 * VOXEL) >= 0.97
        assert np.all(labels[hit] == 0) and np.all(labels[~hit] == -1)


def test_map_npz_has_the_documented_keys_and_consistent_values(scan, tmp_path: Path) -> None:
    exported = scan.exported
    assert set(MAP_NPZ_KEYS) <= set(exported)
    dtypes = {
        "state": np.uint8, "occupancy": np.float32, "log_odds": np.float32, "depth_weight": np.float32,
        "observed": np.bool_, "label": np.uint8, "label_weight": np.float32, "completion_stamp": np.int32,
        "origin": np.float64, "voxel_size": np.float64, "world_to_map": np.float64,
    }
    for key, dtype in dtypes.items():
        assert exported[key].dtype == dtype, key
    weight, log_odds, state = exported["depth_weight"], exported["log_odds"], exported["state"]
    assert np.array_equal(state == STATE_UNKNOWN, weight == 0)
    assert np.array_equal(state == STATE_OCCUPIED, (weight > 0) & (log_odds > 0))
    assert np.array_equal(exported["observed"], weight >= 2)
    assert np.all(exported["occupancy"][state == STATE_UNKNOWN] == 0.5)
    known = state != STATE_UNKNOWN
    assert np.allclose(exported["occupancy"][known], 1 / (1 + 2.0 ** -log_odds[known]), atol=1e-6)
    # The crop origin is a block corner of the map, and the crop covers exactly the allocated blocks.
    blocks = scan.occupancy_map.active_blocks()
    block = VOXEL * scan.occupancy_map.block_size
    expected_origin = scan.occupancy_map.origin + blocks.min(axis=0) * block
    assert np.allclose(exported["origin"], expected_origin)
    assert exported["state"].shape == tuple((blocks.max(axis=0) - blocks.min(axis=0) + 1) * 8)
    assert np.array_equal(exported["world_to_map"], WORLD_TO_MAP)
    path = tmp_path / "map.npz"
    write_map_npz(path, exported)
    with np.load(path) as stored:
        for key in MAP_NPZ_KEYS:
            assert np.array_equal(stored[key], exported[key]), key


def test_save_then_load_gives_identical_arrays(scan, tmp_path: Path) -> None:
    path = tmp_path / "map_state"  # no suffix: the file must still be where it was asked to be
    scan.occupancy_map.save(path)
    loaded = OccupancyMap.load(path, Config().map)
    try:
        original, again = scan.occupancy_map.read_blocks(), loaded.read_blocks()
        assert np.array_equal(original.blocks, again.blocks)
        for name, array in original.fields.items():
            assert array.dtype == again.fields[name].dtype
            assert array.tobytes() == again.fields[name].tobytes(), name
        assert loaded.frame_count == scan.occupancy_map.frame_count == FRAMES
        assert np.array_equal(loaded.origin, scan.occupancy_map.origin)
        assert np.array_equal(loaded.world_to_map, scan.occupancy_map.world_to_map)
    finally:
        loaded.release()


def test_load_refuses_a_missing_file_a_foreign_file_and_another_layout(scan, tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        OccupancyMap.load(tmp_path / "nothing.npz", Config().map)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, something=np.zeros(3))
    with pytest.raises(UserError, match="foreign.npz: not a scfusion map state"):
        OccupancyMap.load(foreign, Config().map)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(UserError, match="garbage.npz"):
        OccupancyMap.load(garbage, Config().map)
    path = tmp_path / "state.npz"
    scan.occupancy_map.save(path)
    from scfusion_ti.config import load_config

    with pytest.raises(UserError, match="voxel size"):
        OccupancyMap.load(path, load_config(overrides=["map.voxel_size=0.04"]).map)


def test_the_mesh_follows_the_true_surface_and_opens_as_ply(scan, tmp_path: Path) -> None:
    mesh = occupied_surface_mesh(scan.exported)
    assert len(mesh.faces) > 1000
    world = mesh.vertices @ np.linalg.inv(WORLD_TO_MAP)[:3, :3].T
    # Vertices sit half-way between occupied and empty voxel centres: near the surface, or (for the
    # occluded air just behind a surface, which the sensor model calls occupied) within 6 sigma.
    distance = scan.room.surface_distance(world)
    assert np.mean(distance <= VOXEL) >= 0.95
    assert np.all(distance <= 6 * SIGMA + VOXEL)
    assert np.all(mesh.colors == UNLABELLED_COLOR)  # depth alone labels nothing
    path = tmp_path / "mesh.ply"
    write_mesh_ply(path, mesh)
    assert FRAME_COMMENT.encode() in path.read_bytes()[:1000]
    loaded = trimesh.load(path, process=False)
    assert np.allclose(loaded.vertices, mesh.vertices, atol=1e-5)
    assert np.array_equal(loaded.faces, mesh.faces)
    assert np.array_equal(loaded.visual.vertex_colors[:, :3], mesh.colors)


def test_mesh_vertices_take_the_label_of_their_occupied_voxel(scan) -> None:
    labelled = dict(scan.exported)
    labels = np.zeros_like(labelled["label"])
    labels[labelled["state"] == STATE_OCCUPIED] = WALL
    labelled["label"] = labels
    mesh = occupied_surface_mesh(labelled)
    assert np.all(mesh.labels == WALL) and np.all(mesh.colors == COLORS[WALL])


def test_the_point_cloud_holds_every_occupied_voxel_with_its_label(scan, tmp_path: Path) -> None:
    points, labels = occupied_points(scan.exported)
    assert len(points) == int((scan.exported["state"] == STATE_OCCUPIED).sum())
    world = points @ np.linalg.inv(WORLD_TO_MAP)[:3, :3].T
    assert np.mean(scan.room.is_solid(world) | (scan.room.distance_to_solid(world) <= VOXEL)) >= 0.99
    labels = labels.copy()
    labels[::2] = WALL
    path = tmp_path / "points.ply"
    write_points_ply(path, points, labels)
    loaded = trimesh.load(path, process=False)
    assert np.allclose(loaded.vertices, points, atol=1e-5)
    assert np.array_equal(loaded.metadata["_ply_raw"]["vertex"]["data"]["label"], labels)
    assert np.array_equal(loaded.colors[::2, :3], np.tile(COLORS[WALL], (len(points[::2]), 1)))
