"""The global sparse occupancy map (DESIGN.md section 4) and its per-frame integration.

Voxel blocks live under one Taichi `pointer` SNode over the bounded extent, `dense` block_size^3
inside, one dense child per field; the SNode tree comes from the process's pool (pool.py), so maps
can be made and released any number of times. Only the map owner's thread may call into this class.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Hashable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import taichi as ti

from scfusion_ti import runtime
from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import intrinsics_problem, pose_problem
from scfusion_ti.kernels import input_processing, mapping, raycast
from scfusion_ti.mapping import memory
from scfusion_ti.mapping.block_data import FIELD_DTYPES, UNALLOCATED_VALUES, BlockData
from scfusion_ti.mapping.export import MapLayout, map_npz_arrays, read_map_state, write_map_state
from scfusion_ti.mapping.placement import origin_around_camera
from scfusion_ti.mapping.pool import POOL, STORAGE_FIELDS, VoxelLayout

log = logging.getLogger("scfusion")


class OutOfExtentWarning(UserWarning):
    """Part of the observed space lies outside the bounded map extent and is ignored."""


@dataclass(frozen=True)
class IntegrationStats:
    """What one frame did to the map. ``rejected`` names why a frame was not integrated; the two
    timings (ti.sync included) are set by `integrate`, 0 from `update_map` alone."""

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


@ti.data_oriented
class OccupancyMap:
    """Log-odds occupancy, depth weight, label, label weight, completion stamp and the naive
    baseline's label per voxel. Public Taichi members for other stages' kernels: ``blocks`` (the
    pointer SNode, indexed by block), ``log_odds`` f32, ``depth_weight`` u8, ``label`` u8,
    ``label_weight`` f32, ``completion_stamp`` i32 (-1 never), ``naive_label`` u8 (indexed by voxel).
    Reading an unallocated voxel gives 0 in every field (completion_stamp too: check
    ``ti.is_active(m.blocks, b)``); kernels that write into unallocated space call
    ``kernels.mapping.ensure_block_active`` once per block first."""

    def __new__(cls, config: Config, origin: np.ndarray, world_to_map: np.ndarray) -> "OccupancyMap":
        # The fields come from the process's pool (pool.py), and a released map of the same layout
        # and compiled constants comes back as this very object, so that its kernels do not compile again.
        if runtime.current_arch() is None:
            raise RuntimeError("OccupancyMap needs Taichi: call scfusion_ti.runtime.init_taichi first")
        return POOL.take(cls, voxel_layout(config), compiled_constants(config))

    def __init__(self, config: Config, origin: np.ndarray, world_to_map: np.ndarray) -> None:
        origin = np.array(origin, dtype=np.float64)
        world_to_map = np.array(world_to_map, dtype=np.float64)
        assert origin.shape == (3,) and np.all(np.isfinite(origin)), "origin must be finite float64[3]"
        assert world_to_map.shape == (4, 4) and pose_problem(world_to_map) is None, "world_to_map must be rigid 4x4"
        assert np.allclose(world_to_map[:3, 3], 0), "world_to_map must be a pure rotation"
        self.config = config
        self.origin = origin
        self.world_to_map = world_to_map
        self.voxel_size = float(config.map.voxel_size)
        self.block_size = int(config.map.block_size)
        gx, gy, gz = (int(n) for n in config.map.grid_blocks)
        self.grid_blocks: tuple[int, int, int] = (gx, gy, gz)
        self.shape: tuple[int, int, int] = (gx * self.block_size, gy * self.block_size, gz * self.block_size)
        self.sensor = mapping.SensorConstants.from_config(config)
        # The depth weight from which a voxel counts as observed (sensor_model.observed_weight).
        self.observed_weight = float(config.sensor_model.observed_weight)
        self.frame_count = 0
        self._stamp = 0  # increases with every update (touched_stamp compares against it), 0 when cleared
        self._warned_out_of_extent = False
        self._depth: ti.Ndarray | None = None
        for name in STORAGE_FIELDS:  # the Taichi members, from the storage the pool gave __new__
            setattr(self, name, getattr(self._storage, name))

    @classmethod
    def around_camera(cls, config: Config, first_pose: np.ndarray, world_to_map: np.ndarray) -> "OccupancyMap":
        """The extent placed around the first camera (DESIGN.md section 2)."""
        camera_in_map = (np.asarray(world_to_map, np.float64) @ np.asarray(first_pose, np.float64))[:3, 3]
        return cls(config, origin_around_camera(config.map, camera_in_map), world_to_map)

    @property
    def num_grid_blocks(self) -> int:
        return int(np.prod(self.grid_blocks))

    @property
    def layout(self) -> MapLayout:
        return MapLayout(self.origin, self.voxel_size, self.block_size, self.grid_blocks, self.world_to_map)

    # --- per frame ------------------------------------------------------------------------------
    def integrate(self, depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray) -> IntegrationStats:
        """Input processing then mapping of one frame; pose is camera-to-world. Returns what it did,
        with both stages timed (ti.sync included). A frame with an unusable pose or intrinsics is
        not integrated: the stats say why."""
        problem = _camera_problem(intrinsics, pose)
        if problem is not None:
            log.warning("frame %d not integrated: %s", self.frame_count, problem)
            return IntegrationStats(frame_index=self.frame_count, rejected=problem)
        ti.sync()
        start = time.perf_counter()
        self.process_input(depth)
        ti.sync()
        processed = time.perf_counter()
        stats = self.update_map(intrinsics, pose)
        ti.sync()
        done = time.perf_counter()
        return replace(stats, input_ms=(processed - start) * 1e3, mapping_ms=(done - processed) * 1e3)

    def process_input(self, depth: np.ndarray) -> None:
        """Copy a (H, W) float32 depth image (metres) in, making unusable values holes (0)."""
        depth = np.asarray(depth)
        assert depth.ndim == 2 and depth.dtype == np.float32, "depth must be (H, W) float32 metres"
        if self._depth is None or tuple(self._depth.shape) != depth.shape:
            self._depth = ti.ndarray(ti.f32, shape=depth.shape)
        settings = self.config.input
        # The numpy array goes to the kernel as is: read in place on the CPU, copied over on CUDA.
        input_processing.clean_depth(
            np.ascontiguousarray(depth), self._depth, settings.depth_min, settings.depth_max,
            self.counters, mapping.VALID_PIXELS,
        )

    def processed_depth(self) -> np.ndarray:
        """The last processed depth image (holes 0)."""
        assert self._depth is not None, "no frame processed yet"
        return self._depth.to_numpy()

    def update_map(self, intrinsics: np.ndarray, pose: np.ndarray) -> IntegrationStats:
        """Allocate blocks along the rays of the last processed depth and update their voxels."""
        assert self._depth is not None, "process_input first"
        problem = _camera_problem(intrinsics, pose)
        if problem is not None:
            log.warning("frame %d not integrated: %s", self.frame_count, problem)
            return IntegrationStats(frame_index=self.frame_count, rejected=problem)
        intrinsics = np.asarray(intrinsics, np.float64)
        camera_to_map = self.world_to_map @ np.asarray(pose, np.float64)
        self._allocate_blocks(intrinsics, camera_to_map)
        self._update_touched_blocks(intrinsics, camera_to_map)
        counters = self.counters.to_numpy()
        stats = IntegrationStats(
            frame_index=self.frame_count,
            valid_pixels=int(counters[mapping.VALID_PIXELS]),
            touched_blocks=int(counters[mapping.TOUCHED_BLOCKS]),
            new_blocks=int(counters[mapping.NEW_BLOCKS]),
            out_of_extent=bool(counters[mapping.OUT_OF_EXTENT]),
        )
        self.frame_count += 1
        if stats.out_of_extent:
            self._warn_out_of_extent(stats.frame_index)
        return stats

    def _allocate_blocks(self, intrinsics: np.ndarray, camera_to_map: np.ndarray) -> None:
        self._stamp += 1
        block_metres = self.voxel_size * self.block_size
        pixel_to_grid = camera_to_map[:3, :3] @ np.linalg.inv(intrinsics) / block_metres
        camera_in_grid = (camera_to_map[:3, 3] - self.origin) / block_metres
        model = self.config.sensor_model
        free_stride = max(model.allocation_stride, model.free_space_stride)
        mapping.allocate_blocks_along_rays(
            self, self._depth, _mat3(pixel_to_grid), _vec3(camera_in_grid),
            model.allocation_stride, free_stride, model.ray_start, model.mu, self._stamp,
        )

    def _update_touched_blocks(self, intrinsics: np.ndarray, camera_to_map: np.ndarray) -> None:
        map_to_camera = np.linalg.inv(camera_to_map)
        voxel_to_pixel = intrinsics @ map_to_camera[:3, :3] * self.voxel_size
        offset = intrinsics @ (map_to_camera[:3, :3] @ self.origin + map_to_camera[:3, 3])
        mapping.update_touched_blocks(self, self._depth, _mat3(voxel_to_pixel), _vec3(offset))

    def _warn_out_of_extent(self, frame_index: int) -> None:
        if self._warned_out_of_extent:
            return
        self._warned_out_of_extent = True
        extent = " x ".join(f"{n * self.block_size * self.voxel_size:.1f}" for n in self.grid_blocks)
        warnings.warn(
            f"frame {frame_index}: the camera sees beyond the map extent ({extent} m, map.extent); "
            "that part is ignored (warned once per map)",
            OutOfExtentWarning,
            stacklevel=3,
        )

    # --- queries --------------------------------------------------------------------------------
    def active_blocks(self) -> np.ndarray:
        """(N, 3) int32 indices of the allocated blocks, in lexicographic order."""
        listed = np.zeros((self.num_grid_blocks, 3), dtype=np.int32)
        mapping.list_active_blocks(self, listed)
        count = int(self.counters[mapping.LISTED_BLOCKS])
        blocks = listed[:count]
        return np.ascontiguousarray(blocks[np.lexsort(blocks.T[::-1])])

    def num_active_blocks(self) -> int:
        return int(len(self.active_blocks()))

    def read_blocks(self, blocks: np.ndarray | None = None) -> BlockData:
        """Every field of the given allocated blocks (default: all), bit for bit."""
        blocks = self.active_blocks() if blocks is None else np.ascontiguousarray(blocks, dtype=np.int32)
        data = BlockData.empty(blocks, self.block_size)
        if len(data):
            mapping.gather_blocks(self, data.blocks, *(data.fields[name] for name in _FIELD_ORDER))
        return data

    def write_blocks(self, data: BlockData) -> None:
        """Allocate the given blocks and overwrite all their voxels."""
        assert data.block_size == self.block_size, "block size differs from the map's"
        assert np.all((data.blocks >= 0) & (data.blocks < np.array(self.grid_blocks))), "blocks outside the grid"
        if len(data):
            fields = (np.ascontiguousarray(data.fields[name]) for name in _FIELD_ORDER)
            mapping.scatter_blocks(self, data.blocks, *fields)

    def read_voxels(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Every field at (N, 3) voxel indices; unallocated voxels read as UNALLOCATED_VALUES."""
        indices = np.asarray(indices, np.int64).reshape(-1, 3)
        assert np.all((indices >= 0) & (indices < np.array(self.shape))), "voxel indices outside the map"
        allocated = set(map(tuple, self.active_blocks()))
        wanted = np.unique(indices // self.block_size, axis=0)
        present = np.array([b for b in map(tuple, wanted) if b in allocated], np.int32).reshape(-1, 3)
        data = self.read_blocks(present)
        row_of = {tuple(b): n for n, b in enumerate(present)}
        rows = np.array([row_of.get(tuple(b), -1) for b in indices // self.block_size], np.int64)
        local = indices % self.block_size
        values = {}
        for name, array in data.fields.items():
            out = np.full(len(indices), UNALLOCATED_VALUES[name], dtype=FIELD_DTYPES[name])
            hit = rows >= 0
            out[hit] = array[rows[hit], local[hit, 0], local[hit, 1], local[hit, 2]]
            values[name] = out
        return values

    def voxel_centers(self, indices: np.ndarray) -> np.ndarray:
        """Map-frame centres of (N, 3) voxel indices."""
        return self.origin + (np.asarray(indices, np.float64) + 0.5) * self.voxel_size

    def voxel_index(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) int64 indices of the voxels holding map-frame points."""
        return np.floor((np.asarray(points, np.float64) - self.origin) / self.voxel_size).astype(np.int64)

    def render(
        self,
        pose: np.ndarray,
        intrinsics: np.ndarray,
        width: int,
        height: int,
        near: float | None = None,
        far: float | None = None,
        naive_label: bool = False,
        min_depth_weight: int = 1,
        max_height: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast (depth float32 metres, label int32) images of the first occupied voxel seen from a
        camera-to-world pose; no hit: depth 0, label -1. naive_label: the naive baseline's labels.
        min_depth_weight: only voxels with at least this depth weight count as occupied (2,
        sensor_model.observed_weight: what depth observed, leaving out completion-only voxels);
        max_height: map-frame y above which voxels are ignored (e.g. below the ceiling)."""
        assert pose_problem(pose) is None and intrinsics_problem(intrinsics) is None, "pose/intrinsics unusable"
        near = self.config.sensor_model.ray_start if near is None else near
        far = self.config.input.depth_max if far is None else far
        camera_to_map = self.world_to_map @ np.asarray(pose, np.float64)
        pixel_to_voxels = camera_to_map[:3, :3] @ np.linalg.inv(np.asarray(intrinsics, np.float64)) / self.voxel_size
        camera_in_voxels = (camera_to_map[:3, 3] - self.origin) / self.voxel_size
        depth = np.zeros((height, width), np.float32)
        labels = np.zeros((height, width), np.int32)
        y_limit = self.shape[1]
        if max_height is not None:
            y_limit = int(np.clip(np.floor((max_height - self.origin[1]) / self.voxel_size), 0, self.shape[1]))
        raycast.render_first_occupied(
            self, depth, labels, _mat3(pixel_to_voxels), _vec3(camera_in_voxels), near, far, int(naive_label),
            max(1, int(min_depth_weight)), y_limit,
        )
        return depth, labels

    # --- exports --------------------------------------------------------------------------------
    def export(self) -> dict[str, np.ndarray]:
        """The map.npz arrays (docs/FORMATS.md) over the dense crop of the allocated blocks."""
        return map_npz_arrays(self.read_blocks(), self.layout, self.config.sensor_model.observed_weight)

    def save(self, path: Path | str) -> None:
        """The whole map state (all fields of all blocks, layout, frame count), exactly."""
        write_map_state(path, self.read_blocks(), self.layout, self.frame_count)

    @classmethod
    def load(cls, path: Path | str, config: Config) -> "OccupancyMap":
        """A map saved by `save`; its layout must match the config's map section."""
        data, layout, frame_count = read_map_state(path)
        expected = (config.map.voxel_size, config.map.block_size, tuple(config.map.grid_blocks))
        found = (layout.voxel_size, layout.block_size, layout.grid_blocks)
        if found != expected:
            raise UserError(
                f"{path}: map saved with voxel size {found[0]}, block size {found[1]}, grid {found[2]}; "
                f"the config asks for {expected[0]}, {expected[1]}, {expected[2]}"
            )
        loaded = cls(config, layout.origin, layout.world_to_map)
        loaded.write_blocks(data)
        loaded.frame_count = frame_count
        return loaded

    def measured_bytes_per_voxel(self) -> float:
        """Resident host memory per allocated voxel of this block size (`memory.measured_bytes_per_voxel`)."""
        return memory.measured_bytes_per_voxel(self.block_size)

    # --- lifetime -------------------------------------------------------------------------------
    def reset(self, origin: np.ndarray | None = None) -> None:
        """Free every block and zero the bookkeeping: the map is as new (its one out-of-extent warning
        stays spent), placed at `origin` if given. The same as `release` then a new map of this
        config, which the pool turns into this object with its storage cleared (pool.py)."""
        self._storage.clear()
        self._stamp = 0
        self.frame_count = 0
        if origin is not None:
            origin = np.array(origin, dtype=np.float64)
            assert origin.shape == (3,) and np.all(np.isfinite(origin)), "origin must be finite float64[3]"
            self.origin = origin

    def reset_around_camera(self, first_pose: np.ndarray) -> None:
        """`reset`, placed around a new first camera as `around_camera` places a new map."""
        camera_in_map = (self.world_to_map @ np.asarray(first_pose, np.float64))[:3, 3]
        self.reset(origin_around_camera(self.config.map, camera_in_map))

    def release(self) -> None:
        """Give the map's storage back to the process's pool, for the next map of its layout; a second
        call does nothing. The map is unusable afterwards: drop it, since the next OccupancyMap of
        the same layout and sensor model may be this very object, re-initialised."""
        self._depth = None
        POOL.give_back(self)


# The per-field arguments of gather_blocks and scatter_blocks, in their order.
_FIELD_ORDER = tuple(FIELD_DTYPES)


def voxel_layout(config: Config) -> VoxelLayout:
    """The layout of the SNode tree of a map made with `config`."""
    return VoxelLayout(int(config.map.block_size), tuple(int(n) for n in config.map.grid_blocks))


def compiled_constants(config: Config) -> Hashable:
    """What the kernels bake in from a map made with `config`, beyond its layout (the sensor model
    in kernel units); maps that agree on it and the layout can share compiled kernels."""
    return mapping.SensorConstants.from_config(config)


def _camera_problem(intrinsics: np.ndarray, pose: np.ndarray) -> str | None:
    return intrinsics_problem(np.asarray(intrinsics)) or pose_problem(np.asarray(pose))


def _mat3(matrix: np.ndarray) -> ti.Matrix:
    return ti.Matrix(np.asarray(matrix, np.float64).tolist(), dt=ti.f32)


def _vec3(vector: np.ndarray) -> ti.Vector:
    return ti.Vector(np.asarray(vector, np.float64).tolist(), dt=ti.f32)
