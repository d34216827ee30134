"""The colour layer: RGB images folded into the voxels near the measured surface, checked against
the geometry of a flat wall seen head-on (which half of the wall is which colour, where the colour
camera's own optics and offset put the split), the running mean by hand, and its way through
save, load, export, mesh and the pipeline."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.mapping.colour_integrator import ColourIntegrator
from scfusion_ti.mapping.mesh import occupied_point_colours, occupied_points, occupied_surface_mesh, label_colors
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.sensor.frame import ColourImage, Frame

WIDTH, HEIGHT = 80, 60
K = intrinsics_matrix(72.0, 72.0, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
WORLD_TO_MAP = world_to_map_for_up("z")
MAP_TO_WORLD = np.linalg.inv(WORLD_TO_MAP)
ORIGIN = np.array([-1.6, -0.4, -3.2])
CAMERA_IN_MAP = np.array([0.0, 1.2, 0.0])
WALL_DEPTH = 2.0  # the wall's camera depth: map z = -2.0
RED, BLUE = (200, 30, 40), (20, 50, 210)


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=["map.extent=[3.2, 3.2, 3.2]", "output.colour=rgb", "colour.max_weight=1000"])


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config) -> OccupancyMap:
    return OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)


@pytest.fixture
def fresh_map(occupancy_map) -> OccupancyMap:
    occupancy_map.reset()
    return occupancy_map


def camera_pose() -> np.ndarray:
    """Camera-to-world of a camera at CAMERA_IN_MAP looking along map -z, image x along map x."""
    camera_to_map = np.eye(4)
    camera_to_map[:3, :3] = np.diag([1.0, -1.0, -1.0])
    camera_to_map[:3, 3] = CAMERA_IN_MAP
    return MAP_TO_WORLD @ camera_to_map


def wall_depth() -> np.ndarray:
    return np.full((HEIGHT, WIDTH), WALL_DEPTH, np.float32)


def split_image(width: int, height: int, left=RED, right=BLUE) -> np.ndarray:
    """Left half (u < width / 2) one colour, right half another."""
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[:, : width // 2] = left
    rgb[:, width // 2:] = right
    return rgb


def integrate(occupancy_map, config, rgb, colour_intrinsics=K, depth_to_colour=np.eye(4), settings=None):
    depth_integrator = DepthIntegrator(config.input, config.sensor_model)
    stats = depth_integrator.integrate(occupancy_map, wall_depth(), K, camera_pose())
    assert stats.integrated and stats.touched_blocks > 0
    ColourIntegrator(settings or config.colour).integrate(
        occupancy_map, depth_integrator, K, camera_pose(), rgb, colour_intrinsics,
        depth_to_colour,
    )


def coloured_voxels(occupancy_map):
    """(map-frame centres, mean colours) of the voxels with colour."""
    layer = occupancy_map.read_colour()
    seen = layer.weight > 0
    block, i, j, k = np.nonzero(seen)
    cells = layer.blocks[block].astype(np.int64) * occupancy_map.block_size + np.stack([i, j, k], axis=1)
    return occupancy_map.voxel_centers(cells), layer.colour[seen], layer.weight[seen]


@pytest.mark.slow
def test_voxels_near_the_wall_take_the_colour_of_the_pixel_they_project_to(fresh_map, config):
    integrate(fresh_map, config, split_image(WIDTH, HEIGHT))
    centres, colours, weights = coloured_voxels(fresh_map)
    voxel = fresh_map.voxel_size
    assert len(centres) > 500
    # Only voxels whose centre lies within the band (1 voxel) of the measured wall.
    camera_depth = CAMERA_IN_MAP[2] - centres[:, 2]
    assert np.all(np.abs(camera_depth - WALL_DEPTH) <= voxel + 1e-6)
    np.testing.assert_array_equal(weights, 1.0)
    # Image column u < W/2 is camera x < 0 (the principal point is the image centre): map x < 0.
    clear = np.abs(centres[:, 0]) > voxel
    left = clear & (centres[:, 0] < 0)
    right = clear & (centres[:, 0] > 0)
    assert left.sum() > 100 and right.sum() > 100
    np.testing.assert_allclose(colours[left], np.tile(RED, (left.sum(), 1)))
    np.testing.assert_allclose(colours[right], np.tile(BLUE, (right.sum(), 1)))


def test_the_colour_camera_s_own_intrinsics_and_offset_place_the_split(fresh_map, config):
    # A colour camera of twice the resolution, 0.3 m to the right of the depth camera: its image's
    # centre column looks along its own optical axis, so the wall's colour split lies at depth-camera
    # x = +0.3 m, not at 0.
    colour_k = intrinsics_matrix(144.0, 144.0, (2 * WIDTH - 1) / 2, (2 * HEIGHT - 1) / 2)
    depth_to_colour = np.eye(4)
    depth_to_colour[0, 3] = -0.3  # a point at depth-camera x = 0.3 is at colour-camera x = 0
    integrate(fresh_map, config, split_image(2 * WIDTH, 2 * HEIGHT), colour_k, depth_to_colour)
    centres, colours, _ = coloured_voxels(fresh_map)
    voxel = fresh_map.voxel_size
    x = centres[:, 0]
    left = x < 0.3 - voxel
    right = x > 0.3 + voxel
    assert left.sum() > 100 and right.sum() > 20
    np.testing.assert_allclose(colours[left], np.tile(RED, (left.sum(), 1)))
    np.testing.assert_allclose(colours[right], np.tile(BLUE, (right.sum(), 1)))
    # Voxels the shifted colour camera cannot see (beyond its image's left edge) have no colour.
    edge_x = (0.3 - (2 * WIDTH - 1) / 2 / 144.0 * WALL_DEPTH)  # the colour image's left edge on the wall
    depth_edge_x = -(WIDTH - 1) / 2 / 72.0 * WALL_DEPTH
    assert edge_x > depth_edge_x + 2 * voxel
    assert x.min() >= edge_x - voxel


def test_the_running_mean_by_hand(fresh_map, config):
    red, blue = split_image(WIDTH, HEIGHT, RED, RED), split_image(WIDTH, HEIGHT, BLUE, BLUE)
    for image in (red, red, blue):
        integrate(fresh_map, config, image)
    _, colours, weights = coloured_voxels(fresh_map)
    np.testing.assert_array_equal(weights, 3.0)
    expected = (2 * np.array(RED, np.float64) + np.array(BLUE)) / 3
    np.testing.assert_allclose(colours, np.tile(expected, (len(colours), 1)), atol=1e-3)


def test_the_weight_stops_at_max_weight(fresh_map, config):
    capped = config.colour.model_copy(update={"max_weight": 2})
    red, blue = split_image(WIDTH, HEIGHT, RED, RED), split_image(WIDTH, HEIGHT, BLUE, BLUE)
    for image in (red, red, blue):
        integrate(fresh_map, config, image, settings=capped)
    _, colours, weights = coloured_voxels(fresh_map)
    np.testing.assert_array_equal(weights, 2.0)
    expected = np.array(RED, np.float64) + (np.array(BLUE) - np.array(RED)) / 2
    np.testing.assert_allclose(colours, np.tile(expected, (len(colours), 1)), atol=1e-3)


@pytest.mark.slow
def test_save_and_load_keep_the_colour_bit_for_bit_and_reset_clears_it(fresh_map, config, tmp_path):
    integrate(fresh_map, config, split_image(WIDTH, HEIGHT))
    before = fresh_map.read_colour()
    fresh_map.save(tmp_path / "state.npz")
    fresh_map.reset()
    assert len(fresh_map.read_colour()) == 0
    loaded = OccupancyMap.load(tmp_path / "state.npz", config.map)  # the pool hands back the same object
    after = loaded.read_colour()
    np.testing.assert_array_equal(after.blocks, before.blocks)
    np.testing.assert_array_equal(after.colour, before.colour)
    np.testing.assert_array_equal(after.weight, before.weight)


def test_mesh_and_points_take_the_fused_colour_and_class_colours_elsewhere(fresh_map, config):
    integrate(fresh_map, config, split_image(WIDTH, HEIGHT))
    exported = fresh_map.export(config.sensor_model.observed_weight)
    assert exported["colour"].shape == (*exported["state"].shape, 3)
    mesh = occupied_surface_mesh(exported, "rgb")
    assert len(mesh.vertices) > 100 and mesh.rgb is not None
    x = mesh.vertices[:, 0]
    voxel = fresh_map.voxel_size
    for side, colour in ((x < -voxel, RED), (x > voxel, BLUE)):
        matches = np.all(mesh.rgb[side] == colour, axis=1)
        assert matches.mean() > 0.95, f"{matches.mean():.2f} of the vertices on that side have its colour"
    # Class colours for the mesh without --colour rgb, and for vertices where no RGB was seen.
    plain = occupied_surface_mesh(exported, "class")
    np.testing.assert_array_equal(plain.colors, label_colors(plain.labels))
    uncoloured = ~np.any([np.all(mesh.rgb == c, axis=1) for c in (RED, BLUE)], axis=0)
    np.testing.assert_array_equal(mesh.rgb[uncoloured], label_colors(mesh.labels)[uncoloured])
    points, labels = occupied_points(exported)
    colours = occupied_point_colours(exported, "rgb")
    assert colours.shape == (len(points), 3)
    assert np.all(colours[points[:, 0] < -voxel] == RED)


def test_a_map_without_colour_exports_no_colour_keys(fresh_map, config):
    DepthIntegrator(config.input, config.sensor_model).integrate(fresh_map, wall_depth(), K, camera_pose())
    exported = fresh_map.export(config.sensor_model.observed_weight)
    assert "colour" not in exported and "colour_weight" not in exported
    mesh = occupied_surface_mesh(exported, "rgb")  # rgb asked, none there: class colours
    np.testing.assert_array_equal(mesh.colors, label_colors(mesh.labels))


def coloured_frame(index: int) -> Frame:
    colour = ColourImage(split_image(WIDTH, HEIGHT), K.copy(), np.eye(4))
    return Frame(index, index / 30, wall_depth(), K.copy(), camera_pose(), colour=colour)


@pytest.mark.parametrize("mode", ["rgb", "class"])
@pytest.mark.slow
def test_the_pipeline_fuses_colour_only_with_output_colour_rgb(taichi_cpu, mode):
    config = load_config(overrides=["map.extent=[3.2, 3.2, 3.2]", "pipeline.completion=false", f"output.colour={mode}"])
    with SCFusion(config, OccupancyMap(config.map, ORIGIN, WORLD_TO_MAP)) as system:
        for index in range(3):
            system.integrate(coloured_frame(index))
        layer = system.map.read_colour()
        assert system.frames_coloured == (3 if mode == "rgb" else 0)
        if mode == "rgb":
            assert len(layer) > 0 and layer.weight.max() == 3.0
            assert len(system.timer.samples["colour"]) == 3
        else:
            assert len(layer) == 0
