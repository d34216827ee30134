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
from sim_sensor.preview import top_view
from sim_sensor.recording_spec import RecordingSpec
from sim_sensor.scene import Scene, scene_mesh
from sim_sensor.sequence import SimulatedSequence, simulated_sequence
from sim_sensor.trajectory_base import FPS, yaw_of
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
    spec: RecordingSpec,
    out_dir: Path | str,
    progress: bool = True,
    voxel_size: float | None = None,
) -> RecordingSummary:
    """Render the recording `spec` into `out_dir`: room `spec.seed` of its generator along a
    trajectory of `spec.frames` frames (None: a full scan) on its scan path, seen by its sensor
    (sim_sensor.sensors.SENSORS) at its width x height (each not given: the sensor's default
    resolution), with the sensor's noise unless `spec.noise` is False; with `spec.every` > 1 only
    one frame in `every` is rendered (a skip-frame recording; files keep the trajectory's frame
    numbers). The ground truth's voxels are `voxel_size` (default: the map's)."""
    out_dir = Path(out_dir)
    voxel_size = voxel_size or MapConfig().voxel_size
    sequence = simulated_sequence(spec.seed, spec.frames, every=spec.every, noise=spec.noise, width=spec.width,
                                  height=spec.height, generator=spec.generator, sensor=spec.sensor, speed=spec.speed,
                                  path=spec.path)
    try:
        seconds = _write_frames(sequence, out_dir, progress)
    finally:
        sequence.camera.close()
    write_ground_truth(sequence.scene, out_dir, voxel_size, sequence)
    _write_room_json(sequence, out_dir, spec, voxel_size)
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


def _write_room_json(sequence: SimulatedSequence, out_dir: Path, spec: RecordingSpec, voxel_size: float) -> None:
    trajectory = sequence.trajectory
    steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
    info = {
        "simulator_version": SIMULATOR_VERSION,
        "seed": sequence.scene.seed,
        "frames": len(sequence),
        "fps": FPS,
        "noise": spec.noise,
        "sensor": spec.sensor,
        "camera_speed": spec.speed,
        "scan_path": spec.path,
        "width": sequence.camera.width,
        "height": sequence.camera.height,
        "intrinsics": sequence.intrinsics.tolist(),
        "world_up": "z",
        "voxel_size": voxel_size,
        "trajectory": {"length_m": float(steps.sum()), "loop_xy": np.round(trajectory.loop_xy, 4).tolist()},
        **sequence.scene.to_json(),
    }
    (out_dir / "room.json").write_text(json.dumps(info, indent=1))
