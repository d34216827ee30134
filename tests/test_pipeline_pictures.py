"""The pictures of a run: the ray-cast render can leave out completion-only voxels (depth weight
below 2) and everything above a height, and the views and the latency plot are written as PNGs.

A hand-built 32^3-voxel region (1.6 m at 5 cm) of a 12.8 x 6.4 x 12.8 m map, in map-frame
coordinates from its min corner: an observed wall at z layers 24-25, and in front of it a
completion-only slab (w = 1) at z layers 12-13 over map y 0-0.8 m."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from scfusion_ti.backend.stats import CompletionEvent, LatencyTrace
from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.labels import CHAIR, WALL
from scfusion_ti.mapping import BlockData, OccupancyMap
from scfusion_ti.mapping.block_data import FIELD_DTYPES, UNALLOCATED_VALUES
from scfusion_ti.run.latency_plot import write_latency_plot
from scfusion_ti.geometry import look_at
from scfusion_ti.run.pictures import write_views

VOXEL = 0.05
REGION = 32  # voxels per side, 4 x 4 x 4 blocks
CORNER_BLOCK = np.array([12, 4, 12])
K = intrinsics_matrix(40.0, 40.0, 31.5, 31.5)


def region_fields() -> dict[str, np.ndarray]:
    shape = (REGION,) * 3
    fields = {name: np.full(shape, UNALLOCATED_VALUES[name], dtype) for name, dtype in FIELD_DTYPES.items()}
    for field, wall, slab in (("log_odds", 5.0, 0.06), ("depth_weight", 10, 1), ("label", WALL, CHAIR)):
        fields[field][:, :, 24:26] = wall
        fields[field][:, :16, 12:14] = slab
    return fields


def write_region(occupancy_map: OccupancyMap, fields: dict[str, np.ndarray]) -> None:
    per_side = REGION // occupancy_map.block_size
    local = np.argwhere(np.ones((per_side,) * 3, bool))
    data = BlockData.empty(CORNER_BLOCK + local, occupancy_map.block_size)
    size = occupancy_map.block_size
    for name, array in fields.items():
        by_block = array.reshape(per_side, size, per_side, size, per_side, size).transpose(0, 2, 4, 1, 3, 5)
        data.fields[name][:] = by_block[local[:, 0], local[:, 1], local[:, 2]]
    occupancy_map.write_blocks(data)


@pytest.fixture
def occupancy_map(taichi_cpu) -> Iterator[OccupancyMap]:
    world_to_map = world_to_map_for_up("z")
    config = load_config(overrides=["map.extent=[12.8, 6.4, 12.8]"])
    occupancy_map = OccupancyMap.around_camera(config.map, np.eye(4), world_to_map)
    write_region(occupancy_map, region_fields())
    yield occupancy_map
    occupancy_map.release()


def world_pose(occupancy_map: OccupancyMap, camera_to_region: np.ndarray) -> np.ndarray:
    """A camera-to-world pose from one given in the region's map-frame coordinates."""
    region_to_map = np.eye(4)
    region_to_map[:3, 3] = occupancy_map.origin + CORNER_BLOCK * occupancy_map.block_size * VOXEL
    return np.linalg.inv(occupancy_map.world_to_map) @ region_to_map @ camera_to_region


def facing_the_wall(occupancy_map: OccupancyMap) -> np.ndarray:
    """At the region's x-y centre, 0.1 m in, looking along map +z (image down = map +y)."""
    pose = np.eye(4)
    pose[:3, 3] = (0.8, 0.8, 0.1)
    return world_pose(occupancy_map, pose)


def test_render_leaves_out_completion_only_voxels_when_asked(occupancy_map) -> None:
    camera = facing_the_wall(occupancy_map)
    depth, labels = occupancy_map.render(camera, K, 64, 64)
    top, bottom = (slice(4, 28), slice(8, 56)), (slice(36, 60), slice(8, 56))  # image rows above / below y = 0.8
    assert np.all(labels[top] == CHAIR) and np.all(labels[bottom] == WALL)
    assert np.allclose(depth[top], 12 * VOXEL - 0.1, atol=0.03)
    observed_depth, observed_labels = occupancy_map.render(camera, K, 64, 64, min_depth_weight=2)
    assert np.all(observed_labels[top] == WALL) and np.all(observed_labels[bottom] == WALL)
    assert np.allclose(observed_depth[top], 24 * VOXEL - 0.1, atol=0.03)


def test_render_ignores_what_lies_above_max_height(occupancy_map) -> None:
    # Straight down from 1.5 m onto the chair slab (z 0.6-0.7 m, y 0-0.8 m): its top at 0.8 m, or
    # with everything above 0.5 m ignored, its inside at 0.5 m.
    above = world_pose(occupancy_map, look_at(np.array([0.8, 1.5, 0.65]), np.array([0.8, 0.0, 0.65]),
                                              np.array([0.0, 0.0, 1.0])))
    cut = occupancy_map.origin[1] + CORNER_BLOCK[1] * occupancy_map.block_size * VOXEL + 0.5
    on_slab = (slice(30, 34), slice(24, 40))
    depth, labels = occupancy_map.render(above, K, 64, 64, far=3.0)
    assert np.all(labels[on_slab] == CHAIR) and np.allclose(depth[on_slab], 1.5 - 0.8, atol=0.03)
    cut_depth, cut_labels = occupancy_map.render(above, K, 64, 64, far=3.0, max_height=cut)
    assert np.all(cut_labels[on_slab] == CHAIR) and np.allclose(cut_depth[on_slab], 1.5 - 0.5, atol=0.03)
    assert np.all(cut_depth[cut_labels != -1] >= 1.0 - 0.03)  # nothing above the cut is seen


def test_views_and_latency_pictures_are_written(occupancy_map, tmp_path: Path) -> None:
    observed_weight = Config().sensor_model.observed_weight
    exported = occupancy_map.export(observed_weight)
    written = write_views(tmp_path, occupancy_map, exported, facing_the_wall(occupancy_map), mapping_only=False,
                          observed_weight=observed_weight)
    assert written == ["views.png"]
    image = matplotlib.image.imread(tmp_path / "views.png")
    assert image.shape[0] > 500 and image.shape[1] > 800 and image[..., :3].std() > 0.05
    trace = LatencyTrace(frame_seconds=[0.0, 0.033, 0.067, 2.0], front_end_ms=[10.0, 12.0, 30.0, 11.0],
                         queue_length=[0, 2, 3, 1], events=[CompletionEvent(1.0, "fused", (0, 0, 0), 3)])
    assert write_latency_plot(tmp_path, trace, 30.0, mapping_only=False) == ["latency.png"]
    assert matplotlib.image.imread(tmp_path / "latency.png").shape[0] > 300
    assert write_latency_plot(tmp_path, LatencyTrace(), 30.0, mapping_only=True) == []
