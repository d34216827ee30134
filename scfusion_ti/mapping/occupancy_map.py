"""The global sparse occupancy map (DESIGN.md section 4): storage only.

Voxel blocks live under one Taichi `pointer` SNode over the bounded extent, `dense` block_size^3
inside, one dense child per field; the SNode tree comes from the process's pool (pool.py), so maps
can be made and released any number of times. The map knows its layout (voxel and block size,
block grid), where it lies (origin, world_to_map) and how many frames went in; what writes into it
is elsewhere and takes its own settings: depth (depth_integrator.py), completed sub-maps
(fusion/submap_fusion.py), the CRF's labels (fusion/crf_write_back.py). Only the map owner's thread
may call into this class.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import taichi as ti

import scfusion_ti.mapping.memory as memory
from scfusion_ti import runtime
from scfusion_ti.config import MapConfig
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import affine_inverse, compose, intrinsics_problem, inverse3, pose_problem
from scfusion_ti.kernels import as_mat3, as_vec3, mapping, raycast
from scfusion_ti.kernels import blocks as block_kernels
from scfusion_ti.mapping.block_data import FIELD_DTYPES, UNALLOCATED_VALUES, BlockData, ColourBlocks
from scfusion_ti.mapping.export import MapLayout, map_npz_arrays, read_map_state, write_map_state
from scfusion_ti.mapping.placement import origin_around_camera
from scfusion_ti.mapping.pool import POOL, STORAGE_FIELDS, VoxelLayout, VoxelStorage


class OutOfExtentWarning(UserWarning):
    """Part of the observed space lies outside the bounded map extent and is ignored."""


@ti.data_oriented
class OccupancyMap:
    """Log-odds occupancy, depth weight, label, label weight, completion stamp and the naive
    baseline's label per voxel. Public Taichi members for other stages' kernels: ``blocks`` (the
    pointer SNode, indexed by block), ``log_odds`` f32, ``depth_weight`` u8, ``label`` u8,
    ``label_weight`` f32, ``completion_stamp`` i32 (-1 never), ``naive_label`` u8 (indexed by voxel).
    Reading an unallocated voxel gives 0 in every field (completion_stamp too: check
    ``ti.is_active(m.blocks, b)``); kernels that write into unallocated space call
    ``kernels.mapping.ensure_block_active`` once per block first."""

    # Set by the pool in __new__ (pool.py); __init__ copies its Taichi members (STORAGE_FIELDS) onto
    # the map, of which these are read here.
    _storage: VoxelStorage
    counters: Any  # ti.field(ti.i32), the kernels' counters (kernels/mapping.py)
    blocks: Any  # the pointer SNodes of the map's blocks and of its colour layer's (kernels/blocks.py)
    colour_blocks: Any
    colour: Any  # ti.Vector.field(3, ti.f32) and ti.field(ti.f32): the colour layer (kernels/colour.py)
    colour_weight: Any

    def __new__(cls, settings: MapConfig, origin: np.ndarray, world_to_map: np.ndarray) -> "OccupancyMap":
        # The fields come from the process's pool (pool.py), and a released map of the same layout
        # comes back as this very object, so that its kernels do not compile again.
        if runtime.current_arch() is None:
            raise RuntimeError("OccupancyMap needs Taichi: call scfusion_ti.runtime.init_taichi first")
        layout = voxel_layout(settings)
        if POOL.tree_count(layout) == 0:  # a layout this process already holds has shown it fits
            check_map_fits(settings)
        return POOL.take(cls, layout)

    def __init__(self, settings: MapConfig, origin: np.ndarray, world_to_map: np.ndarray) -> None:
        """A map of the `map` config section's layout whose voxel (0, 0, 0) has its low corner at
        map-frame `origin`; `world_to_map` is the rotation from the world (the poses') frame."""
        origin = np.array(origin, dtype=np.float64)
        world_to_map = np.array(world_to_map, dtype=np.float64)
        assert origin.shape == (3,) and np.all(np.isfinite(origin)), "origin must be finite float64[3]"
        assert world_to_map.shape == (4, 4) and pose_problem(world_to_map) is None, "world_to_map must be rigid 4x4"
        assert np.allclose(world_to_map[:3, 3], 0), "world_to_map must be a pure rotation"
        self.settings = settings
        self.origin = origin
        self.world_to_map = world_to_map
        self.voxel_size = float(settings.voxel_size)
        self.block_size = int(settings.block_size)
        gx, gy, gz = (int(n) for n in settings.grid_blocks)
        self.grid_blocks: tuple[int, int, int] = (gx, gy, gz)
        self.shape: tuple[int, int, int] = (gx * self.block_size, gy * self.block_size, gz * self.block_size)
        self.frame_count = 0  # frames integrated (the depth integrator counts them)
        self._stamp = 0  # increases with every depth update (touched_stamp compares against it), 0 when cleared
        self._warned_out_of_extent = False
        for name in STORAGE_FIELDS:  # the Taichi members, from the storage the pool gave __new__
            setattr(self, name, getattr(self._storage, name))

    @classmethod
    def around_camera(cls, settings: MapConfig, first_pose: np.ndarray, world_to_map: np.ndarray) -> "OccupancyMap":
        """The extent placed around the first camera (DESIGN.md section 2)."""
        camera_in_map = (np.asarray(world_to_map, np.float64) @ np.asarray(first_pose, np.float64))[:3, 3]
        return cls(settings, origin_around_camera(settings, camera_in_map), world_to_map)

    @property
    def num_grid_blocks(self) -> int:
        return int(np.prod(self.grid_blocks))

    @property
    def layout(self) -> MapLayout:
        return MapLayout(self.origin, self.voxel_size, self.block_size, self.grid_blocks, self.world_to_map)

    # --- for integrators ------------------------------------------------------------------------
    def next_touch_stamp(self) -> int:
        """A stamp no block's ``touched_stamp`` holds yet, for the blocks one update touches."""
        self._stamp += 1
        return self._stamp

    def warn_out_of_extent(self, frame_index: int) -> None:
        """Warn (once per map) that a frame saw beyond the extent, which the map ignores."""
        if self._warned_out_of_extent:
            return
        self._warned_out_of_extent = True
        extent = " x ".join(f"{n * self.block_size * self.voxel_size:.1f}" for n in self.grid_blocks)
        warnings.warn(
            f"frame {frame_index}: the camera sees beyond the map extent ({extent} m, map.extent); "
            "that part is ignored (warned once per map)",
            OutOfExtentWarning,
            stacklevel=4,
        )

    # --- queries --------------------------------------------------------------------------------
    def active_blocks(self) -> np.ndarray:
        """(N, 3) int32 indices of the allocated blocks, in lexicographic order."""
        listed = np.zeros((self.num_grid_blocks, 3), dtype=np.int32)
        block_kernels.list_blocks(self.blocks, self.counters, listed)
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
            for name in FIELD_DTYPES:
                block_kernels.gather_field(getattr(self, name), self.block_size, data.blocks, data.fields[name])
        return data

    def write_blocks(self, data: BlockData) -> None:
        """Allocate the given blocks and overwrite all their voxels."""
        assert data.block_size == self.block_size, "block size differs from the map's"
        assert np.all((data.blocks >= 0) & (data.blocks < np.array(self.grid_blocks))), "blocks outside the grid"
        if len(data):
            for name in FIELD_DTYPES:
                block_kernels.scatter_field(getattr(self, name), self.block_size, data.blocks,
                                            np.ascontiguousarray(data.fields[name]))

    def read_colour(self) -> ColourBlocks:
        """The colour layer (mean RGB and weight per voxel) of every allocated colour block, in
        lexicographic block order; none in a map that never had colour integrated."""
        listed = np.zeros((self.num_grid_blocks, 3), dtype=np.int32)
        block_kernels.list_blocks(self.colour_blocks, self.counters, listed)
        blocks = listed[: int(self.counters[mapping.LISTED_BLOCKS])]
        data = ColourBlocks.empty(blocks[np.lexsort(blocks.T[::-1])], self.block_size)
        if len(data):
            block_kernels.gather_field(self.colour, self.block_size, data.blocks, data.colour)
            block_kernels.gather_field(self.colour_weight, self.block_size, data.blocks, data.weight)
        return data

    def write_colour(self, data: ColourBlocks) -> None:
        """Allocate the given colour blocks and overwrite their voxels."""
        assert np.all((data.blocks >= 0) & (data.blocks < np.array(self.grid_blocks))), "blocks outside the grid"
        if len(data):
            assert data.colour.shape[1] == self.block_size, "block size differs from the map's"
            block_kernels.scatter_field(self.colour, self.block_size, data.blocks, np.ascontiguousarray(data.colour))
            block_kernels.scatter_field(self.colour_weight, self.block_size, data.blocks,
                                        np.ascontiguousarray(data.weight))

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
            out: np.ndarray = np.full(len(indices), UNALLOCATED_VALUES[name], dtype=FIELD_DTYPES[name])
            hit = rows >= 0
            out[hit] = array[rows[hit], local[hit, 0], local[hit, 1], local[hit, 2]]
            values[name] = out
        return values

    def voxel_projection(self, intrinsics: np.ndarray, camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) with A (g + 0.5) + b = (u z, v z, z): a voxel centre of grid index g seen by a
        camera with 3x3 `intrinsics` at `camera_to_world` (the kernels' per-voxel projection)."""
        map_to_camera = affine_inverse(compose(self.world_to_map, camera_to_world))
        matrix = compose(intrinsics, map_to_camera[:3, :3]) * self.voxel_size
        offset = compose(intrinsics, compose(map_to_camera[:3, :3], self.origin) + map_to_camera[:3, 3])
        return matrix, offset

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
        near: float = 0.0,
        far: float | None = None,
        naive_label: bool = False,
        min_depth_weight: int = 1,
        max_height: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast (depth float32 metres, label int32) images of the first occupied voxel seen from a
        camera-to-world pose; no hit: depth 0, label -1. near, far: camera depths of the ray segment
        searched (far default: the extent's diagonal). naive_label: the naive baseline's labels.
        min_depth_weight: only voxels with at least this depth weight count as occupied (2,
        sensor_model.observed_weight: what depth observed, leaving out completion-only voxels);
        max_height: map-frame y above which voxels are ignored (e.g. below the ceiling)."""
        assert pose_problem(pose) is None and intrinsics_problem(intrinsics) is None, "pose/intrinsics unusable"
        far = float(np.linalg.norm(np.array(self.shape) * self.voxel_size)) if far is None else far
        camera_to_map = compose(self.world_to_map, pose)
        pixel_to_voxels = compose(camera_to_map[:3, :3], inverse3(intrinsics)) / self.voxel_size
        camera_in_voxels = (camera_to_map[:3, 3] - self.origin) / self.voxel_size
        depth = np.zeros((height, width), np.float32)
        labels = np.zeros((height, width), np.int32)
        y_limit = self.shape[1]
        if max_height is not None:
            y_limit = int(np.clip(np.floor((max_height - self.origin[1]) / self.voxel_size), 0, self.shape[1]))
        raycast.render_first_occupied(
            self, depth, labels, as_mat3(pixel_to_voxels), as_vec3(camera_in_voxels), near, far, int(naive_label),
            max(1, int(min_depth_weight)), y_limit,
        )
        return depth, labels

    # --- exports --------------------------------------------------------------------------------
    def export(self, observed_weight: float) -> dict[str, np.ndarray]:
        """The map.npz arrays (docs/FORMATS.md) over the dense crop of the allocated blocks; voxels
        with depth weight >= observed_weight (sensor_model.observed_weight) are `observed`; `colour`
        and `colour_weight` too where colour was integrated."""
        return map_npz_arrays(self.read_blocks(), self.layout, observed_weight, self.read_colour())

    def save(self, path: Path | str) -> None:
        """The whole map state (all fields of all blocks, colour layer, layout, frame count), exactly."""
        write_map_state(path, self.read_blocks(), self.layout, self.frame_count, self.read_colour())

    @classmethod
    def load(cls, path: Path | str, settings: MapConfig) -> "OccupancyMap":
        """A map saved by `save`; its layout must match the `map` config section's."""
        data, layout, frame_count, colour_layer = read_map_state(path)
        expected = (settings.voxel_size, settings.block_size, tuple(settings.grid_blocks))
        found = (layout.voxel_size, layout.block_size, layout.grid_blocks)
        if found != expected:
            raise UserError(
                f"{path}: map saved with voxel size {found[0]}, block size {found[1]}, grid {found[2]}; "
                f"the config asks for {expected[0]}, {expected[1]}, {expected[2]}"
            )
        loaded = cls(settings, layout.origin, layout.world_to_map)
        loaded.write_blocks(data)
        if colour_layer is not None:
            loaded.write_colour(colour_layer)
        loaded.frame_count = frame_count
        return loaded

    # --- lifetime -------------------------------------------------------------------------------
    def reset(self, origin: np.ndarray | None = None) -> None:
        """Free every block and zero the bookkeeping: the map is as new (its one out-of-extent warning
        stays spent), placed at `origin` if given. The same as `release` then a new map of this
        layout, which the pool turns into this object with its storage cleared (pool.py)."""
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
        self.reset(origin_around_camera(self.settings, camera_in_map))

    def release(self) -> None:
        """Give the map's storage back to the process's pool, for the next map of its layout; a second
        call does nothing. The map is unusable afterwards: drop it, since the next OccupancyMap of
        the same layout may be this very object, re-initialised."""
        POOL.give_back(self)


def check_map_fits(settings: MapConfig) -> None:
    """A UserError naming the numbers if a map of the `map` section cannot be made here
    (`memory.map_size_problem`); needs no Taichi, so callers can check before starting it."""
    layout = voxel_layout(settings)
    problem = memory.map_size_problem(settings.voxel_size, layout.block_size, layout.grid_blocks)
    if problem is not None:
        raise UserError(f"config: map: {problem}")


def expected_output_bytes(settings: MapConfig) -> int:
    """The disk space a run folder of a map of the `map` section is expected to take (memory.py)."""
    layout = voxel_layout(settings)
    return memory.estimated_output_bytes(settings.voxel_size, layout.block_size, layout.grid_blocks)


def voxel_layout(settings: MapConfig) -> VoxelLayout:
    """The layout of the SNode tree of a map made with the `map` config section `settings`."""
    gx, gy, gz = (int(n) for n in settings.grid_blocks)
    return VoxelLayout(int(settings.block_size), (gx, gy, gz))

