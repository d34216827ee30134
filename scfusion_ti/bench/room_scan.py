"""The map the back-end benchmark times on: the furnished analytic room (4.2 x 3.6 m box room, 2.6 m
high, 0.2 m shell, four pieces of furniture, z up, floor at z = 0) integrated from a short sweep of
ScanNet-sized frames, its depth rendered exactly; the camera circles looking outward and slightly
down, like a hand-held scan. Importing this module imports Taichi (through the map): import it where
it is used."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scfusion_ti.config import Config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.submap import cover_frustum, measure_staleness
from scfusion_ti.testing.analytic_room import furnished_room, orbit_trajectory

WIDTH, HEIGHT = 640, 480
INTRINSICS = intrinsics_matrix(577.87, 577.87, 319.5, 239.5)


@dataclass
class RoomScan:
    """The map after the sweep, the benchmark's box in it and a prediction for that box: the room's
    true labels on the box's grid with confidences drawn in [0.4, 1]."""

    occupancy_map: OccupancyMap
    anchor: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray
    last_pose: np.ndarray
    frames: int
    intrinsics: np.ndarray
    width: int
    height: int


def scan_room(config: Config, rng: np.random.Generator, frames: int = 10) -> RoomScan:
    """Integrate the sweep (Taichi must be initialised) and pick, among the boxes covering the last
    view, the one with the most allocated voxels."""
    room = furnished_room()
    poses = orbit_trajectory(frames)
    occupancy_map = OccupancyMap.around_camera(config.map, poses[0], world_to_map_for_up("z"))
    integrator = DepthIntegrator(config.input, config.sensor_model)
    for pose in poses:
        integrator.integrate(occupancy_map, room.render_depth(pose, INTRINSICS, WIDTH, HEIGHT), INTRINSICS, pose)
    size = config.submap.size
    anchors = cover_frustum(occupancy_map, poses[-1], INTRINSICS, WIDTH, HEIGHT, 0.0, config.submap)
    anchor = anchors[int(np.argmax(measure_staleness(occupancy_map, anchors, size, config.submap.tau_t).allocated))]
    grid = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1) + anchor
    centres_world = occupancy_map.voxel_centers(grid.reshape(-1, 3)) @ occupancy_map.world_to_map[:3, :3]
    labels = room.label_at(centres_world).reshape((size,) * 3)
    confidence = rng.uniform(0.4, 1.0, size=labels.shape).astype(np.float32)
    return RoomScan(occupancy_map, anchor, labels, confidence, poses[-1], frames, INTRINSICS, WIDTH, HEIGHT)
