"""Extraction of a box into the network's two channels, against numpy on the map's export."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.submap import extract_submap
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory
from scfusion_ti.testing.dense_map import read_dense, voxel_mask, write_dense

WIDTH, HEIGHT = 160, 120
K = intrinsics_matrix(577.87 / 4, 577.87 / 4, (WIDTH - 1) / 2, (HEIGHT - 1) / 2)
OBSERVED_WEIGHT = Config().sensor_model.observed_weight
ORIGIN = np.array([-3.2, -0.4, -3.2])
SIZE = 64


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=["map.extent=[6.4, 3.2, 6.4]", "map.below_camera=1.6"])


@pytest.fixture(scope="module")
def room_map(taichi_cpu, config) -> OccupancyMap:
    """The analytic room after 6 frames, plus completion-only voxels (w = 1, L > 0) in unobserved
    space, as fusion leaves them."""
    occupancy_map = OccupancyMap(config.map, ORIGIN, world_to_map_for_up("z"))
    integrator = DepthIntegrator(config.input, config.sensor_model)
    room = box_room()
    for pose in orbit_trajectory(6):
        integrator.integrate(occupancy_map, room.render_depth(pose, K, WIDTH, HEIGHT), K, pose)
    fields, allocated = read_dense(occupancy_map)
    rng = np.random.default_rng(5)
    unknown = (fields["depth_weight"] == 0) & voxel_mask(allocated, occupancy_map.block_size)
    completed = unknown & (rng.random(unknown.shape) < 0.3)
    fields["depth_weight"][completed] = 1
    fields["log_odds"][completed] = np.float32(np.log2(0.51 / 0.49))
    write_dense(occupancy_map, fields, allocated)
    occupancy_map.frame_count = 6
    return occupancy_map


def reference_input(exported: dict[str, np.ndarray], anchor: np.ndarray, map_origin: np.ndarray) -> np.ndarray:
    """The two channels from the dense export (numpy, float64): voxels outside its crop are unknown."""
    crop_low = np.round((exported["origin"] - map_origin) / exported["voxel_size"]).astype(int)
    expected = np.zeros((2, SIZE, SIZE, SIZE))
    expected[1] = 1.0
    index = np.stack(np.meshgrid(*[np.arange(SIZE) + a - c for a, c in zip(anchor, crop_low)], indexing="ij"), -1)
    inside = np.all((index >= 0) & (index < np.array(exported["state"].shape)), axis=-1)
    i, j, k = index[inside].T
    observed = exported["observed"][i, j, k]
    p = exported["occupancy"][i, j, k].astype(np.float64)
    expected[0][inside] = np.where(observed, np.clip(2 * p - 1, -1, 1), 0.0)
    expected[1][inside] = np.where(observed, 0.0, 1.0)
    return expected


@pytest.mark.parametrize(
    "anchor",
    [(32, 0, 32), (45, -3, 70), (-30, 20, 100), (100, 40, -20), (500, 0, 0)],
    ids=["inside", "unaligned", "past-low-x-and-high-z", "past-high-x-y-and-low-z", "outside"],
)
def test_extraction_matches_numpy_on_the_export(room_map, anchor):
    anchor = np.array(anchor)
    extracted = extract_submap(room_map, anchor, SIZE, OBSERVED_WEIGHT)
    assert extracted.network_input.shape == (2, SIZE, SIZE, SIZE) and extracted.network_input.dtype == np.float32
    assert extracted.frame == room_map.frame_count
    np.testing.assert_array_equal(extracted.anchor, anchor)
    expected = reference_input(room_map.export(OBSERVED_WEIGHT), anchor, room_map.origin)
    np.testing.assert_array_equal(extracted.network_input[1], expected[1])
    np.testing.assert_allclose(extracted.network_input[0], expected[0], atol=2e-6, rtol=0)


def test_extraction_sees_every_voxel_state(room_map):
    """The inside box holds observed free and occupied voxels, completion-only voxels (mask 1, 0)
    and unallocated ones, so the comparison above covers every branch."""
    extracted = extract_submap(room_map, np.array([32, 0, 32]), SIZE, OBSERVED_WEIGHT)
    occupancy, unknown = extracted.network_input
    assert (occupancy > 0.5).sum() > 500 and (occupancy < -0.5).sum() > 10_000
    assert np.all(occupancy[unknown == 1] == 0) and 0.05 < unknown.mean() < 0.95
    fields, _ = read_dense(room_map)
    box = tuple(slice(a, a + SIZE) for a in (32, 0, 32))
    completion_only = fields["depth_weight"][box] == 1
    assert completion_only.sum() > 100 and np.all(unknown[completion_only] == 1)


def test_extraction_fills_the_given_array(room_map):
    out = np.full((2, SIZE, SIZE, SIZE), 7.0, np.float32)
    extracted = extract_submap(room_map, np.array([500, 0, 0]), SIZE, OBSERVED_WEIGHT, out=out)
    assert extracted.network_input is out
    assert np.all(out[0] == 0) and np.all(out[1] == 1)
