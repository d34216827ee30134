"""RGB images into a map's colour layer: the running mean of the colour seen at each voxel near
the measured surface. Like the depth integrator it holds only its parameters (the `colour` config
section); run it on a frame after the depth integrator, whose touched blocks and processed depth
it reuses. Only the map owner's thread may call it."""

from __future__ import annotations

import time

import numpy as np
import taichi as ti

from scfusion_ti import runtime
from scfusion_ti.config import ColourConfig
from scfusion_ti.geometry import affine_inverse, compose
from scfusion_ti.kernels import as_mat3, as_vec3, colour
from scfusion_ti.mapping.depth_integrator import DepthIntegrator
from scfusion_ti.mapping.occupancy_map import OccupancyMap


class ColourIntegrator:
    """Folds a frame's RGB image into the colour of the voxels of the blocks its depth touched."""

    def __init__(self, settings: ColourConfig) -> None:
        self.settings = settings

    def integrate(
        self,
        occupancy_map: OccupancyMap,
        depth_integrator: DepthIntegrator,
        intrinsics: np.ndarray,
        pose: np.ndarray,
        rgb: np.ndarray,
        colour_intrinsics: np.ndarray,
        depth_to_colour: np.ndarray,
    ) -> float:
        """Right after `DepthIntegrator.integrate` of the same frame (its touched list and processed
        depth, from `depth_integrator`): rgb (Hc, Wc, 3) uint8 seen by a colour camera with
        `colour_intrinsics` whose axes are `depth_to_colour` from the depth camera's. Returns its
        milliseconds, ti.sync included."""
        rgb = np.ascontiguousarray(rgb)
        assert rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8, "rgb must be (H, W, 3) uint8"
        start = time.perf_counter()
        to_depth_pixel, depth_offset = occupancy_map.voxel_projection(intrinsics, pose)
        colour_pose = compose(pose, affine_inverse(depth_to_colour))
        to_colour_pixel, colour_offset = occupancy_map.voxel_projection(colour_intrinsics, colour_pose)
        settings = self.settings
        colour.integrate_colour(
            occupancy_map, depth_integrator.processed_depth_field(), *depth_integrator.processed_depth_shape, rgb,
            as_mat3(to_depth_pixel), as_vec3(depth_offset), as_mat3(to_colour_pixel), as_vec3(colour_offset),
            settings.surface_band_voxels * occupancy_map.voxel_size, float(settings.max_weight), runtime.serial_loops(),
        )
        ti.sync()
        return (time.perf_counter() - start) * 1e3
