"""Where the bounded map extent lies (DESIGN.md section 2)."""

from __future__ import annotations

import numpy as np

from scfusion_ti.config import MapConfig


def origin_around_camera(map_config: MapConfig, camera_in_map: np.ndarray) -> np.ndarray:
    """The map-frame min corner of voxel [0, 0, 0]: the extent centred on the camera in x and z,
    starting ``below_camera`` under it in y, snapped to whole blocks so that every block boundary
    (map height 0 included, where sub-maps are bottom-aligned to the floor) is a multiple of the
    block size. y is snapped down, so at least ``below_camera`` lies below the camera."""
    camera_in_map = np.asarray(camera_in_map, dtype=np.float64)
    assert camera_in_map.shape == (3,) and np.all(np.isfinite(camera_in_map)), "camera position must be finite (3,)"
    block = map_config.block_metres
    extent = np.asarray(map_config.grid_blocks, dtype=np.float64) * block
    lower = camera_in_map - np.array([extent[0] / 2, map_config.below_camera, extent[2] / 2])
    in_blocks = np.array([np.round(lower[0] / block), np.floor(lower[1] / block + 1e-9), np.round(lower[2] / block)])
    # Whole voxels times the voxel size: keeps (0 - origin) / voxel_size an integer in floating point.
    return in_blocks * map_config.block_size * map_config.voxel_size
