"""The files of a run folder (docs/FORMATS.md): map.npz, map_state.npz, mesh.ply, points.ply,
config.yaml, timings.json, summary.md, the recording's gt_voxels.npz when it has one, stream.csv
when the stream was perturbed, and trajectory.txt when the poses were estimated (--odometry)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from scfusion_ti.config import Config, config_to_yaml
from scfusion_ti.mapping import STATE_EMPTY, STATE_OCCUPIED, STATE_UNKNOWN, OccupancyMap
from scfusion_ti.mapping.export import write_map_npz
from scfusion_ti.mapping.mesh import write_map_mesh, write_map_points
from scfusion_ti.sensor.perturb import STREAM_CSV, StreamPerturbation
from scfusion_ti.sensor.tum import tum_values

GROUND_TRUTH = "gt_voxels.npz"
TRAJECTORY = "trajectory.txt"


def write_map_files(folder: Path, occupancy_map: OccupancyMap, exported: dict[str, np.ndarray],
                    frame: str = "world", colour: str = "class") -> list[str]:
    """map.npz (the exported arrays, map frame), map_state.npz (exact), and mesh.ply and points.ply in
    `frame` (output.frame: "world", the recording's, or "map") coloured as `colour` (output.colour)."""
    write_map_npz(folder / "map.npz", exported)
    occupancy_map.save(folder / "map_state.npz")
    write_map_mesh(folder / "mesh.ply", exported, frame, colour)
    write_map_points(folder / "points.ply", exported, frame, colour)
    return ["map.npz", "map_state.npz", "mesh.ply", "points.ply"]


def write_config(folder: Path, config: Config) -> str:
    (folder / "config.yaml").write_text(config_to_yaml(config))
    return "config.yaml"


def write_timings(folder: Path, timings: dict[str, Any]) -> str:
    (folder / "timings.json").write_text(json.dumps(timings, indent=2) + "\n")
    return "timings.json"


def write_stream(folder: Path, perturbation: StreamPerturbation) -> str:
    """stream.csv: what the stream perturbation did to each frame read."""
    perturbation.write_csv(folder / STREAM_CSV)
    return STREAM_CSV


def write_trajectory(folder: Path, trajectory: list[tuple[int, float, np.ndarray]], described: str) -> str:
    """The estimated camera-to-world of every frame read, in TUM's format (timestamp tx ty tz qx qy
    qz qw, in the run's world frame; evo and TUM's tools read it), two comment lines first."""
    lines = [f"# {described}", "# timestamp tx ty tz qx qy qz qw"]
    for _, timestamp, pose in trajectory:
        lines.append(f"{timestamp:.6f} " + " ".join(f"{value:.7f}" for value in tum_values(pose)))
    (folder / TRAJECTORY).write_text("\n".join(lines) + "\n")
    return TRAJECTORY


def write_summary(folder: Path, text: str) -> str:
    (folder / "summary.md").write_text(text)
    return "summary.md"


def copy_ground_truth(folder: Path, recording: Path) -> list[str]:
    """The recording's gt_voxels.npz (simulated rooms have one), for comparing the map with it."""
    source = recording / GROUND_TRUTH
    if not source.is_file():
        return []
    shutil.copyfile(source, folder / GROUND_TRUTH)
    return [GROUND_TRUTH]


def map_counts(occupancy_map: OccupancyMap, exported: dict[str, np.ndarray]) -> dict[str, int]:
    """Active blocks and voxels by state, for the summary."""
    state = exported["state"]
    return {
        "active blocks": occupancy_map.num_active_blocks(),
        "occupied voxels": int(np.count_nonzero(state == STATE_OCCUPIED)),
        "empty voxels": int(np.count_nonzero(state == STATE_EMPTY)),
        "unknown voxels in the crop": int(np.count_nonzero(state == STATE_UNKNOWN)),
    }
