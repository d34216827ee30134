"""Depth frames into an occupancy map (DESIGN.md section 4): the one way depth gets into a map.

The integrator holds its parameters (the `input` and `sensor_model` config sections) and a scratch
buffer for the processed depth, never map state: one integrator may serve any number of maps, one
at a time, and a map may be fed by any integrator (nvblox's split of layers and integrators).

The sensor model's constants are baked into the voxel-update kernel, which Taichi compiles once per
object passed as its template argument; so the constants travel in a small object interned per
value (`_compiled_sensor_model`), and integrators with the same sensor model on maps of the same
voxel size share compiled kernels (with the map pool, pool.py, a process compiles them once).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import taichi as ti

from scfusion_ti import runtime
from scfusion_ti.config import InputConfig, SensorModelConfig
from scfusion_ti.geometry import compose, intrinsics_problem, inverse3, pose_problem
from scfusion_ti.kernels import input_processing, mapping
from scfusion_ti.mapping.occupancy_map import OccupancyMap

log = logging.getLogger("scfusion")


@dataclass(frozen=True)
class IntegrationStats:
    """What one frame did to the map. ``rejected`` names why a frame was not integrated; the two
    stage timings are in milliseconds, ti.sync included."""

    frame_index: int  # the map's frame_count before this frame
    valid_pixels: int = 0
    touched_blocks: int = 0
    new_blocks: int = 0
    out_of_extent: bool = False
    input_ms: float = 0.0
    mapping_ms: float = 0.0
    rejected: str | None = None

    @property
    def integrated(self) -> bool:
        return self.rejected is None

    @property
    def fused_nothing(self) -> str | None:
        """Why an integrated frame changed no voxel (no valid depth, or every ray outside the
        extent), or None if it touched the map."""
        if not self.integrated or self.touched_blocks > 0:
            return None
        return "no depth in the input range (all holes)" if self.valid_pixels == 0 else "entirely outside the map extent"


@ti.data_oriented
class _CompiledSensorModel:
    """The template argument of the voxel update: ``sensor`` is read at compile time."""

    def __init__(self, sensor: mapping.SensorConstants) -> None:
        self.sensor = sensor


@functools.lru_cache(maxsize=None)
def _compiled_sensor_model(sensor: mapping.SensorConstants) -> _CompiledSensorModel:
    return _CompiledSensorModel(sensor)


class DepthIntegrator:
    """Input processing (depth outside [input.depth_min, input.depth_max], NaN and inf become holes)
    then the projective log-odds update of the sensor model (sensor_model section) into a map.
    Only the map owner's thread may call it."""

    def __init__(self, input_settings: InputConfig, sensor_model: SensorModelConfig) -> None:
        self.input_settings = input_settings
        self.sensor_model = sensor_model
        self._depth: ti.Ndarray | None = None  # the processed image, flat (H * W): the kernels index it by row
        self._image_shape: tuple[int, int] = (0, 0)
        # The kernel writes the map's counters here (read in place on the CPU, copied back on CUDA).
        self._counters = np.zeros(mapping.NUM_COUNTERS, np.int32)
        self._compiled: dict[float, _CompiledSensorModel] = {}  # by the map's voxel size

    def integrate(
        self, occupancy_map: OccupancyMap, depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray
    ) -> IntegrationStats:
        """Process one (H, W) float32 depth image (metres) taken from a camera-to-world `pose` with
        3x3 `intrinsics`, and update the map's voxels along its rays. Returns what it did, both
        stages timed. A frame with an unusable pose or intrinsics changes nothing: the stats say why."""
        depth = np.asarray(depth)
        assert depth.ndim == 2 and depth.dtype == np.float32, "depth must be (H, W) float32 metres"
        problem = intrinsics_problem(np.asarray(intrinsics)) or pose_problem(np.asarray(pose))
        if problem is not None:
            log.warning("frame %d not integrated: %s", occupancy_map.frame_count, problem)
            return IntegrationStats(frame_index=occupancy_map.frame_count, rejected=problem)
        ti.sync()
        start = time.perf_counter()
        self._process_input(occupancy_map, depth)
        ti.sync()
        processed = time.perf_counter()
        stats = self._update_map(occupancy_map, np.asarray(intrinsics, np.float64), np.asarray(pose, np.float64))
        ti.sync()
        done = time.perf_counter()
        return replace(stats, input_ms=(processed - start) * 1e3, mapping_ms=(done - processed) * 1e3)

    def processed_depth(self) -> np.ndarray:
        """The last processed depth image (H, W) (holes 0)."""
        return self.processed_depth_field().to_numpy().reshape(self._image_shape)

    def processed_depth_field(self) -> ti.Ndarray:
        """The last processed depth image as the kernels' ndarray, flat (H * W, row after row; the
        image's shape: `processed_depth_shape`), for the colour integrator."""
        assert self._depth is not None, "no frame processed yet"
        return self._depth

    @property
    def processed_depth_shape(self) -> tuple[int, int]:
        """(H, W) of the last processed depth image."""
        return self._image_shape

    def _process_input(self, occupancy_map: OccupancyMap, depth: np.ndarray) -> None:
        if self._depth is None or self._image_shape != depth.shape:
            self._depth = ti.ndarray(ti.f32, shape=depth.size)
            self._image_shape = (int(depth.shape[0]), int(depth.shape[1]))
        settings = self.input_settings
        # The numpy array goes to the kernel as is (a flat view): read in place on the CPU, copied over on CUDA.
        input_processing.clean_depth(
            np.ascontiguousarray(depth).reshape(-1), self._depth, settings.depth_min, settings.depth_max,
            occupancy_map.counters, mapping.VALID_PIXELS, runtime.serial_loops(),
        )

    def _update_map(self, occupancy_map: OccupancyMap, intrinsics: np.ndarray, pose: np.ndarray) -> IntegrationStats:
        model = self.sensor_model
        mapping.integrate_depth(
            occupancy_map, self._sensor_for(occupancy_map.voxel_size), self._depth, *self._image_shape,
            self._frame_parameters(occupancy_map, intrinsics, pose), model.allocation_stride,
            max(model.allocation_stride, model.free_space_stride), occupancy_map.next_touch_stamp(), self._counters,
            runtime.serial_loops(),
        )
        counters = self._counters
        stats = IntegrationStats(
            frame_index=occupancy_map.frame_count,
            valid_pixels=int(counters[mapping.VALID_PIXELS]),
            touched_blocks=int(counters[mapping.TOUCHED_BLOCKS]),
            new_blocks=int(counters[mapping.NEW_BLOCKS]),
            out_of_extent=bool(counters[mapping.OUT_OF_EXTENT]),
        )
        occupancy_map.frame_count += 1
        if stats.out_of_extent:
            occupancy_map.warn_out_of_extent(stats.frame_index)
        return stats

    def _frame_parameters(self, occupancy_map: OccupancyMap, intrinsics: np.ndarray, pose: np.ndarray) -> np.ndarray:
        camera_to_map = compose(occupancy_map.world_to_map, pose)
        block_metres = occupancy_map.voxel_size * occupancy_map.block_size
        pixel_to_grid = compose(camera_to_map[:3, :3], inverse3(intrinsics)) / block_metres
        camera_in_grid = (camera_to_map[:3, 3] - occupancy_map.origin) / block_metres
        voxel_to_pixel, offset = occupancy_map.voxel_projection(intrinsics, pose)
        return mapping.frame_parameters(
            pixel_to_grid, camera_in_grid, voxel_to_pixel, offset, self.sensor_model.ray_start, self.sensor_model.mu
        )

    def _sensor_for(self, voxel_size: float) -> _CompiledSensorModel:
        # Looked up once per voxel size, not rebuilt and hashed every frame.
        compiled = self._compiled.get(voxel_size)
        if compiled is None:
            sensor = mapping.SensorConstants.from_settings(self.sensor_model, voxel_size)
            compiled = self._compiled[voxel_size] = _compiled_sensor_model(sensor)
        return compiled

