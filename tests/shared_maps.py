"""One map per map configuration for the whole test process, placed anew for each use, and the
switch that runs the in-process pipeline tests only in their own process (test_pipeline_process.py).

Taichi never gives a pointer SNode's memory back (taichi-dev/taichi#5777) and a process that made
about a dozen filled maps crashes, so the pipeline tests share their maps across modules."""

from __future__ import annotations

import os

import numpy as np
import pytest

from scfusion_ti.config import Config
from scfusion_ti.mapping import OccupancyMap

PIPELINE_MAP = "map.extent=[12.8, 6.4, 12.8]"  # the map override the pipeline tests share
CHILD_ENV = "SCFUSION_PIPELINE_CHILD"
IN_CHILD_MODULES = ("test_pipeline_end_to_end.py", "test_pipeline_worker.py", "test_pipeline_pictures.py")


def skip_unless_in_own_process() -> None:
    """Skip the calling test module unless test_pipeline_process.py started this process for it."""
    if os.environ.get(CHILD_ENV) != "1":
        pytest.skip(f"runs in its own process (test_pipeline_process.py); directly: {CHILD_ENV}=1 pytest FILE",
                    allow_module_level=True)
_MAPS: dict[tuple, OccupancyMap] = {}


def _key(config: Config, world_to_map: np.ndarray) -> tuple:
    # What the map's kernels read from its config; pipeline, network and CRF settings do not matter.
    return (config.map, config.input, config.sensor_model, config.submap, config.fusion,
            tuple(np.asarray(world_to_map, np.float64).ravel()))


def placed_map(config: Config, first_pose: np.ndarray, world_to_map: np.ndarray) -> OccupancyMap:
    """An empty map for `config`, its extent around `first_pose` (Taichi must be initialised)."""
    key = _key(config, world_to_map)
    if key not in _MAPS:
        _MAPS[key] = OccupancyMap.around_camera(config, first_pose, world_to_map)
    occupancy_map = _MAPS[key]
    occupancy_map.reset_around_camera(first_pose)
    return occupancy_map
