"""Five real (noisy, holey) Redwood frames: they integrate, and the map's visible surface seen from
frame 0 lies on frame 0's measured depth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from scfusion_ti.config import Config
from scfusion_ti.geometry import auto_up_axis, intrinsics_matrix, world_to_map_for_up
from scfusion_ti.mapping import STATE_OCCUPIED, DepthIntegrator, OccupancyMap

K = intrinsics_matrix(525.0, 525.0, 319.5, 239.5)
VOXEL = 0.05


def read_trajectory(path: Path) -> list[np.ndarray]:
    """Redwood .log: per frame a line 'id id next' then the 4x4 camera-to-world, row major."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return [np.array(rows[i + 1 : i + 5], dtype=np.float64) for i in range(0, len(rows), 5)]


@pytest.fixture(scope="module")
def redwood(taichi_cpu, redwood_sample: Path):
    poses = read_trajectory(redwood_sample / "trajectory.log")
    depth_files = sorted((redwood_sample / "depth").glob("*.png"))
    depths = [cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0 for path in depth_files]
    world_to_map = world_to_map_for_up(auto_up_axis(poses[0]))
    config = Config()
    occupancy_map = OccupancyMap.around_camera(config.map, poses[0], world_to_map)
    integrator = DepthIntegrator(config.input, config.sensor_model)
    stats = [integrator.integrate(occupancy_map, depth, K, pose) for depth, pose in zip(depths, poses)]
    yield occupancy_map, depths, poses, stats
    occupancy_map.release()


def test_the_five_frames_integrate(redwood) -> None:
    occupancy_map, depths, _, stats = redwood
    assert len(stats) == len(depths) == 5
    for frame_stats, depth in zip(stats, depths):
        assert frame_stats.integrated and not frame_stats.out_of_extent
        in_range = (depth >= 0.1) & (depth <= 5.0)
        assert frame_stats.valid_pixels == int(in_range.sum())
    assert occupancy_map.frame_count == 5
    assert (occupancy_map.export(Config().sensor_model.observed_weight)["state"] == STATE_OCCUPIED).sum() > 5000


def test_the_visible_surface_from_frame_0_lies_on_its_depth(redwood) -> None:
    occupancy_map, depths, poses, _ = redwood
    rendered, _ = occupancy_map.render(poses[0], K, 640, 480)
    measured = np.where((depths[0] >= 0.1) & (depths[0] <= 5.0), depths[0], 0)
    both = (rendered > 0) & (measured > 0)
    assert np.mean(rendered[measured > 0] > 0) >= 0.95
    error = np.abs(rendered - measured)
    assert np.mean(error[both] <= 2 * VOXEL) >= 0.90
    # The misses are silhouettes: a 5 cm voxel spans 10-17 pixels here, so rays passing within half a
    # voxel of a nearer object's edge hit it. Away from depth edges nearly every pixel agrees.
    window = np.ones((13, 13), np.uint8)
    highest = cv2.dilate(np.where(measured > 0, measured, -1e3).astype(np.float32), window)
    lowest = cv2.erode(np.where(measured > 0, measured, 1e3).astype(np.float32), window)
    smooth = both & (highest - lowest < 0.1)
    assert smooth.sum() > 0.5 * both.sum()
    assert np.mean(error[smooth] <= 2 * VOXEL) >= 0.97
