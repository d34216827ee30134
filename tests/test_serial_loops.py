"""On one CPU thread the front-end's loops run on the calling thread (runtime.serial_loops), and
the map they make (occupancy and colour) is the map the thread pool makes, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti import runtime
from scfusion_ti.config import load_config
from scfusion_ti.geometry import intrinsics_matrix, world_to_map_for_up
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from scfusion_ti.mapping.colour_integrator import ColourIntegrator
from scfusion_ti.testing.analytic_room import box_room, orbit_trajectory


@pytest.mark.parametrize(("current", "serial"), [(("cpu", 1, False), True), (("cpu", 0, False), False),
                                                 (("cpu", 2, False), False), (("cuda", 1, False), False),
                                                 (None, False)])
def test_loops_run_on_the_calling_thread_only_on_one_cpu_thread(monkeypatch, current, serial) -> None:
    monkeypatch.setattr(runtime, "_current", current)
    assert runtime.serial_loops() is serial


def test_the_serial_and_the_pooled_loops_make_the_same_map(taichi_cpu, monkeypatch) -> None:
    config = load_config(overrides=["map.extent=[6.4, 3.2, 6.4]", "map.below_camera=1.6", "output.colour=rgb"])
    room, poses = box_room(), orbit_trajectory(12)
    intrinsics = intrinsics_matrix(80.0, 80.0, 79.5, 59.5)
    depths = [room.render_depth(pose, intrinsics, 160, 120).astype(np.float32) for pose in poses]
    # A colour image that differs from view to view and pixel to pixel (the colour layer's kernel too).
    rows, columns = np.mgrid[0:120, 0:160]
    images = [np.stack([(rows + 7 * n) % 256, (columns * 3) % 256, (rows + columns + 31 * n) % 256], -1).astype(np.uint8)
              for n in range(len(poses))]
    maps = {}
    for serial in (False, True):
        monkeypatch.setattr(runtime, "serial_loops", lambda serial=serial: serial)
        occupancy_map = OccupancyMap.around_camera(config.map, poses[0], world_to_map_for_up("z"))
        integrator, colouring = DepthIntegrator(config.input, config.sensor_model), ColourIntegrator(config.colour)
        stats = []
        for depth, image, pose in zip(depths, images, poses):
            stats.append(integrator.integrate(occupancy_map, depth, intrinsics, pose))
            colouring.integrate(occupancy_map, integrator, intrinsics, pose, image, intrinsics, np.eye(4))
        assert all(s.integrated and s.touched_blocks > 0 for s in stats)
        maps[serial] = (occupancy_map.read_blocks(), [(s.valid_pixels, s.touched_blocks, s.new_blocks) for s in stats],
                        occupancy_map.read_colour())
        occupancy_map.release()
    (pooled, pooled_stats, pooled_colour), (serial_data, serial_stats, serial_colour) = maps[False], maps[True]
    assert pooled_stats == serial_stats
    assert np.array_equal(pooled.blocks, serial_data.blocks) and len(pooled.blocks) > 50
    for name, values in pooled.fields.items():
        assert np.array_equal(values, serial_data.fields[name]), name
    assert len(pooled_colour) > 50 and np.array_equal(pooled_colour.blocks, serial_colour.blocks)
    assert np.array_equal(pooled_colour.colour, serial_colour.colour)
    assert np.array_equal(pooled_colour.weight, serial_colour.weight) and pooled_colour.weight.max() > 0
