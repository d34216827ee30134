"""`scfusion speed odometry --source`: an odometry against a recording's own poses (issue 30, item 4).
The map comparison (`map_agreement`) against hand-made grids; the whole comparison on a simulated
walk exported with its true poses (where kiss-icp is known to hold to centimetres, depth-icp to
millimetres) and on the shared Redwood sample."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.bench.odometry import compare_on_recording, map_agreement
from scfusion_ti.config import load_config
from scfusion_ti.evaluation.scene import MapPrediction
from scfusion_ti.sensor.base import ReaderOptions
from test_odometry import FRAMES, recorded  # noqa: F401 - the walk exported with its true poses (a fixture)

REPO_ROOT = Path(__file__).resolve().parents[1]
VOXEL = 0.05


def wall_map(x_index: int, world_to_map: np.ndarray | None = None) -> MapPrediction:
    """A 20 x 20 x 20 grid whose only occupied voxels are the plane x = x_index."""
    occupied = np.zeros((20, 20, 20), bool)
    occupied[x_index] = True
    return MapPrediction(label=np.zeros(occupied.shape, np.uint8), occupied=occupied, observed=occupied.copy(),
                         origin=np.array([1.0, -0.5, 2.0]), voxel_size=VOXEL,
                         world_to_map=np.eye(4) if world_to_map is None else world_to_map)


@pytest.mark.parametrize(("shift", "precision", "iou"), [(0, 1.0, 1.0), (1, 1.0, 0.0), (3, 0.0, 0.0)])
def test_map_agreement_counts_surface_voxels_within_one_voxel(shift: int, precision: float, iou: float) -> None:
    agreement = map_agreement(wall_map(5), wall_map(5 + shift))
    assert agreement.surface_precision.surface_voxels == 400
    assert agreement.surface_precision.precision == pytest.approx(precision)
    assert agreement.occupied_iou == pytest.approx(iou)


def test_map_agreement_refuses_maps_of_different_grids() -> None:
    turned = np.eye(4)
    turned[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    with pytest.raises(ValueError, match="one grid"):
        map_agreement(wall_map(5), wall_map(5, turned))


@pytest.mark.parametrize(("method", "ate_m"), [("depth-icp", 0.01), ("kiss-icp", 0.05)])
def test_a_walk_against_its_own_poses(taichi_cpu, recorded: Path, method: str, ate_m: float) -> None:  # noqa: F811
    result = compare_on_recording(str(recorded), load_config(None, []), ReaderOptions(), method)
    assert result.frames_recorded_poses == result.frames_odometry == FRAMES
    assert result.trajectory.frames == FRAMES and result.trajectory.rmse_m < ate_m
    assert result.agreement.surface_precision.surface_voxels > 1000
    assert result.agreement.surface_precision.precision > 0.9 and result.agreement.occupied_iou > 0.5


def test_the_command_on_the_redwood_sample(taichi_cpu, redwood_sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "odometry.json"
    done = CliRunner().invoke(app, ["speed", "odometry", "--source", str(redwood_sample), "--json", str(out)])
    assert done.exit_code == 0, done.output
    recording = json.loads(out.read_text())["recording"]
    assert recording["frames_recorded_poses"] == recording["frames_odometry"] == 5
    assert recording["trajectory"]["ate_rmse_m"] < 0.05
    assert recording["surface_precision_vs_recorded_poses"] > 0.9


@pytest.mark.parametrize(("args", "says"), [
    (["--source", "x", "--seed", "1"], "--source and --seed: give one"),
    (["--frames", "3"], "--frames is for --source"),
    (["--source", "nowhere/scan"], "nowhere/scan"),
    (["--method", "orb"], "--method: unknown odometry method 'orb' (known: depth-icp, kiss-icp)"),
])
def test_bad_recording_options_are_one_line_errors(args: list[str], says: str) -> None:
    done = subprocess.run([sys.executable, "-m", "runners.cli", "speed", "odometry", *args], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().count("\n") == 0 and says in done.stderr, done.stderr
