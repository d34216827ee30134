"""Record a simulated room as a ScanNet export plus its complete ground truth.

Writes into a folder: `depth/`, `pose/`, `intrinsic/` (ScanNet export, world z up, floor at
z = 0), `label/<i>.png` (per-frame class images, uint8 ids), `gt_voxels.npz`, `gt_mesh.ply`,
`preview.png` and `room.json` (docs/FORMATS.md).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from scfusion_ti.config import MapConfig
from scfusion_ti.sensor.scannet_writer import ScanNetWriter, write_png
from sim_sensor.sequence import SimulatedSequence, simulated_sequence
from sim_sensor.preview import top_view
from sim_sensor.scene import Scene, scene_mesh
from sim_sensor.sensors import DEFAULT_SENSOR
from sim_sensor.trajectory import FPS, yaw_of
from sim_sensor.voxelize import voxelize_room

SIMULATOR_VERSION = 1  # bump when rooms, trajectories or rendering change; it keys the cache


@dataclass(frozen=True)
class RecordingSummary:
    out_dir: Path
    frames: int
    render_seconds: float

    @property
    def fps(self) -> float:
        return self.frames / self.render_seconds if self.render_seconds > 0 else float("inf")


def record(
    seed: int,
    out_dir: Path | str,
    frames: int | None = 900,
    noise: bool = True,
    width: int | None = None,
    height: int | None = None,
    progress: bool = True,
    voxel_size: float | None = None,
    every: int = 1,
    generator: str = "v1",
    sensor: str = DEFAULT_SENSOR,
    speed: float = 1.0,
    path: str = "walk",
) -> RecordingSummary:
    """Render room `seed` of `generator` (v1, v2) along a trajectory of `frames` frames (None: a
    full scan) into `out_dir`, seen by `sensor` (sim_sensor.sensors.SENSORS) at width x height
    (each not given: the sensor's default resolution), with its noise unless noise is False;
    with `every` > 1 only one frame in `every` is rendered (a skip-frame recording; files keep the
    trajectory's frame numbers); speed: the camera that many times faster along the same path;
    path: the hand-held walk or a standing spin (sim_sensor.source.SCAN_PATHS)."""
    out_dir = Path(out_dir)
    voxel_size = voxel_size or MapConfig().voxel_size
    sequence = simulated_sequence(seed, frames, every=every, noise=noise, width=width, height=height,
                                  generator=generator, sensor=sensor, speed=speed, path=path)
    try:
        seconds = _write_frames(sequence, out_dir, progress)
    finally:
        sequence.camera.close()
    write_ground_truth(sequence.scene, out_dir, voxel_size, sequence)
    _write_room_json(sequence, out_dir, noise, voxel_size, sensor, speed, path)
    return RecordingSummary(out_dir=out_dir, frames=len(sequence), render_seconds=seconds)


def _write_frames(sequence: SimulatedSequence, out_dir: Path, progress: bool) -> float:
    writer = ScanNetWriter(out_dir, sequence.intrinsics)
    start = time.perf_counter()
    frames = tqdm(
        sequence.with_labels(), total=len(sequence), desc=f"rendering room {sequence.scene.seed}",
        unit="frame", disable=not progress, file=sys.stderr,
    )
    for frame, classes in frames:
        writer.write(frame, extra_images={"label": classes})
    return time.perf_counter() - start


def write_ground_truth(scene: Scene, out_dir: Path, voxel_size: float, sequence: SimulatedSequence | None = None) -> None:
    """`gt_voxels.npz`, `gt_mesh.ply` and `preview.png` (with the camera path if a sequence is given)."""
    grid, origin = voxelize_room(scene, voxel_size)
    np.savez_compressed(out_dir / "gt_voxels.npz", label=grid, origin=origin, voxel_size=np.float64(voxel_size))
    scene_mesh(scene).coloured().export(out_dir / "gt_mesh.ply")
    path_xy = path_yaw = None
    if sequence is not None:
        path_xy = sequence.trajectory.positions[:, :2]
        path_yaw = yaw_of(sequence.trajectory.poses)
    image = top_view(grid, origin, voxel_size, path_xy, view_every=int(FPS), path_yaw=path_yaw)
    write_png(out_dir / "preview.png", np.ascontiguousarray(image[..., ::-1]))


def _write_room_json(sequence: SimulatedSequence, out_dir: Path, noise: bool, voxel_size: float, sensor: str,
                     speed: float = 1.0, path: str = "walk") -> None:
    trajectory = sequence.trajectory
    steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
    info = {
        "simulator_version": SIMULATOR_VERSION,
        "seed": sequence.scene.seed,
        "frames": len(sequence),
        "fps": FPS,
        "noise": noise,
        "sensor": sensor,
        "camera_speed": speed,
        "scan_path": path,
        "width": sequence.camera.width,
        "height": sequence.camera.height,
        "intrinsics": sequence.intrinsics.tolist(),
        "world_up": "z",
        "voxel_size": voxel_size,
        "trajectory": {"length_m": float(steps.sum()), "loop_xy": np.round(trajectory.loop_xy, 4).tolist()},
        **sequence.scene.to_json(),
    }
    (out_dir / "room.json").write_text(json.dumps(info, indent=1))
