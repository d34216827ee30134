"""What the label-trust metrics (scfusion_ti/evaluation/trust.py) need to know of a simulated room:
its furniture as object instances on the grid of its `gt_voxels.npz`, and where its shell ends.

The room is rebuilt from its seed and generator (the same seed and generator always give the same
room), named by a run's source: `sim:SEED` (the v1 rooms the `sim:` scheme records) or a recording
folder that holds the simulator's `room.json` (`scfusion sim SEED --out DIR`, v1 or v2).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from sim_sensor.rooms import Room
from sim_sensor.scene import GENERATORS, Scene, build_scene
from sim_sensor.source import sim_seed
from sim_sensor.voxelize import ObjectVoxels, room_grid, voxelize_objects


@dataclass(frozen=True)
class RoomTruth:
    """A simulated room's objects on its ground-truth grid (world frame, that of `voxelize_room` and
    so of the recording's gt_voxels.npz) and its shell as world boxes."""

    name: str  # how the room was named: sim:SEED, or v1:SEED / v2:SEED from a room.json
    objects: ObjectVoxels
    origin: np.ndarray  # float64[3], min corner of voxel [0, 0, 0] of `objects`' grids
    voxel_size: float
    shell: np.ndarray  # float64 (B, 2, 3): world AABBs whose union is the interior grown by the shell


def shell_boxes(room: Room) -> np.ndarray:
    """(B, 2, 3) world-frame boxes [[min], [max]], one per rectangle of the footprint: the interior
    (z from the floor surface 0 to the ceiling) grown by the wall thickness sideways, the floor slab's
    thickness down and the ceiling slab's up. Their union is what the shell encloses, walls included
    (the footprint's L- or U-notch is outside it, as it is outside the room)."""
    t = room.wall_thickness
    return np.array([
        [[x0 - t, y0 - t, -room.floor_thickness], [x1 + t, y1 + t, room.height + room.ceiling_thickness]]
        for x0, y0, x1, y1 in room.rects
    ], dtype=np.float64)


def room_truth(scene: Scene, voxel_size: float, name: str | None = None) -> RoomTruth:
    """The scene's objects on its whole-room grid (`voxelize.room_grid`) and its shell."""
    origin, shape = room_grid(scene, voxel_size)
    objects = voxelize_objects(scene, origin, shape, voxel_size)
    label = name or (f"sim:{scene.seed}" if scene.generator == "v1" else f"{scene.generator}:{scene.seed}")
    return RoomTruth(label, objects, np.asarray(origin, dtype=np.float64), float(voxel_size), shell_boxes(scene.room))


def scene_of_source(source: str | Path) -> tuple[Scene, str] | None:
    """The simulated room a run's source names, with a name for it: `sim:SEED` (v1), or a folder with
    the simulator's room.json (its seed and generator); None for any other source (ScanNet, TUM, ...).
    A room.json that cannot be read is a UserError."""
    seed = sim_seed(str(source))
    if seed is not None:
        return build_scene(seed), f"sim:{seed}"
    path = Path(source) / "room.json"
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
        seed, generator = int(info["seed"]), str(info.get("generator", "v1"))
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise UserError(f"{path}: not a simulator room.json ({error})") from None
    if generator not in GENERATORS or seed < 0:
        raise UserError(f"{path}: unknown room {generator}:{seed}")
    return build_scene(seed, generator), f"{generator}:{seed}"
