"""The odometry stage (scfusion_ti/sensor/odometry.py): depth-only recordings get poses from KISS-ICP;
its world, its errors, the trajectory error it is measured with, and `scfusion run --odometry`."""

from __future__ import annotations

import builtins
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from scfusion_ti.config import OdometryConfig, load_config
from scfusion_ti.errors import ConfigError, UserError
from scfusion_ti.evaluation.trajectory import absolute_trajectory_error
from scfusion_ti.geometry import intrinsics_matrix
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.odometry import OdometryReader, depth_points, odometry_stage
from scfusion_ti.sensor.registry import open_source
from scfusion_ti.sensor.tum import pose_from_tum, tum_values

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAMES = 20
KISS = OdometryConfig(method="kiss-icp")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated walk's first frames as a ScanNet export with its true poses."""
    from scfusion_ti.api import open_sequence

    source = open_sequence("sim:0", sim_frames=FRAMES)
    root = tmp_path_factory.mktemp("recorded") / "scan"
    for name in ("depth", "pose", "intrinsic"):
        shutil.copytree(source.root / name, root / name)
    return root


@pytest.fixture(scope="module")
def depth_only(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same frames without poses: depth/ and intrinsic/ only."""
    root = tmp_path_factory.mktemp("depth_only") / "scan"
    for name in ("depth", "intrinsic"):
        shutil.copytree(recorded / name, root / name)
    return root


def test_depth_points_back_project_through_the_intrinsics() -> None:
    depth = np.zeros((4, 6), np.float32)
    depth[1, 2], depth[3, 4], depth[0, 0] = 2.0, 0.05, 9.0
    points = depth_points(depth, intrinsics_matrix(100.0, 50.0, 2.0, 1.0), min_depth=0.1, max_depth=5.0)
    assert points.dtype == np.float64 and np.array_equal(points, [[0.0, 0.0, 2.0]])  # the principal point's ray
    depth[2, 4] = 1.0
    assert np.allclose(depth_points(depth, intrinsics_matrix(100.0, 50.0, 2.0, 1.0), stride=2, max_depth=5.0),
                       [[0.02, 0.02, 1.0]])  # rows 0, 2 and columns 0, 2, 4 only: (u - cx) / fx * z, (v - cy) / fy * z


def test_absolute_trajectory_error_aligns_the_first_frame() -> None:
    reference = {i: np.eye(4) for i in range(4)}
    for i in range(4):
        reference[i][:3, 3] = (i, 0.0, 0.0)
    offset = np.eye(4)
    offset[:3, 3] = (5.0, 5.0, 5.0)  # the same trajectory elsewhere: no error after the alignment
    estimated = {i: offset @ pose for i, pose in reference.items()}
    estimated[3] = estimated[3].copy()
    estimated[3][1, 3] += 0.3
    error = absolute_trajectory_error(estimated, reference)
    assert error.frames == 4 and error.max_m == pytest.approx(0.3) and error.final_m == pytest.approx(0.3)
    assert error.rmse_m == pytest.approx(np.sqrt(0.09 / 4)) and error.path_m == pytest.approx(3.0)
    with pytest.raises(ValueError, match="share no frame"):
        absolute_trajectory_error({9: np.eye(4)}, reference)


def test_a_depth_only_folder_needs_odometry_and_runs_with_it(depth_only: Path, recorded: Path) -> None:
    with pytest.raises(UserError, match=r"no poses recorded \(no pose/ folder\); pass --odometry depth-icp"):
        open_source(depth_only, ReaderOptions())
    reader = odometry_stage(open_source(depth_only, ReaderOptions(poses=False)), KISS)
    assert isinstance(reader, OdometryReader) and len(reader) == FRAMES
    # No recorded pose: the world is the first camera's frame, up minus its y axis, floor from the map.
    assert np.array_equal(reader.first_valid_pose(), np.eye(4)) and reader.up_axis == "-y"
    assert reader.floor_height is None
    frames = list(reader)
    assert len(frames) == FRAMES and np.array_equal(frames[0].pose, np.eye(4))
    truth = open_source(recorded, ReaderOptions()).recorded_poses()
    error = absolute_trajectory_error({index: pose for index, _, pose in reader.trajectory}, truth)
    standing_still = absolute_trajectory_error({index: np.eye(4) for index in truth}, truth)
    # The camera walks ~0.2 m in these 20 frames; KISS-ICP follows it to a few centimetres.
    assert error.rmse_m < 0.05 and error.rmse_m < 0.5 * standing_still.rmse_m, (error, standing_still)


def test_a_recorded_first_pose_anchors_the_trajectory(recorded: Path) -> None:
    inner = open_source(recorded, ReaderOptions(poses=False, frames=3))
    reader = OdometryReader(inner, KISS)
    first = open_source(recorded, ReaderOptions()).first_valid_pose()
    assert np.array_equal(reader.first_valid_pose(), first)
    assert reader.up_axis == "z" and reader.floor_height == 0.0  # the recording's world
    assert np.array_equal(next(iter(reader)).pose, first)
    with pytest.raises(ValueError, match="poses=False"):
        OdometryReader(open_source(recorded, ReaderOptions()), KISS)


def test_without_kiss_icp_the_error_names_the_extra(depth_only: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_kiss_icp(name, *args, **kwargs):
        if name == "kiss_icp" or name.startswith("kiss_icp."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_kiss_icp)
    with pytest.raises(UserError, match=r"--odometry kiss-icp needs the kiss-icp package .*the odometry extra"):
        OdometryReader(open_source(depth_only, ReaderOptions(poses=False)), KISS)


@pytest.mark.parametrize(("override", "says"), [
    ("odometry.method=orb", "config: odometry.method: Input should be 'none', 'depth-icp' or 'kiss-icp' (got 'orb')"),
    ("odometry.voxel_size=0", "config: odometry.voxel_size: Input should be greater than 0.005 (got 0)"),
    ("odometry.min_depth=7", "config: odometry: min_depth (7) must be below max_depth (6)"),
    ("odometry.pixel_stride=0", "config: odometry.pixel_stride: Input should be greater than or equal to 1 (got 0)"),
    ("odometry.threads=100000", "config: odometry.threads: must be at most"),
])
def test_bad_settings_are_one_line_errors(override: str, says: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_config(overrides=[override])
    assert str(error.value).startswith(says) and "\n" not in str(error.value)


def _scfusion(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runners.cli", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=600)


def _run_with_odometry(method: str, depth_only: Path, out: Path) -> None:
    """`scfusion run` on the first 8 depth-only frames with `--odometry method`: it integrates them all
    and says and records the method."""
    done = _scfusion("run", str(depth_only), "--odometry", method, "--no-completion", "--frames", "8",
                     "--no-progress", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"poses estimated by {method}" in done.stdout
    assert json.loads((out / "timings.json").read_text())["frames"]["integrated"] == 8
    assert yaml.safe_load((out / "config.yaml").read_text())["odometry"]["method"] == method


def test_scfusion_run_with_odometry(depth_only: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    _run_with_odometry("kiss-icp", depth_only, out)
    # The estimated trajectory is in the run folder, in TUM's format: one rigid pose per frame read,
    # the first the identity (a depth-only folder: the world is the first camera's frame), read back
    # by our TUM pose parser.
    rows = [line.split() for line in (out / "trajectory.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(rows) == 8 and all(len(row) == 8 for row in rows)
    timestamps = [float(row[0]) for row in rows]
    assert timestamps == sorted(timestamps)
    poses = [pose_from_tum([float(value) for value in row[1:]]) for row in rows]
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    for pose in poses:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-5)
    for args, says in [
        (("run", str(depth_only), "--no-completion", "--out", str(tmp_path / "a")), "pass --odometry depth-icp"),
        (("run", str(depth_only), "--odometry", "orb", "--out", str(tmp_path / "b")), "--odometry: unknown method 'orb'"),
        (("run", str(depth_only), "--odometry", "kiss-icp", "--resume", str(out), "--out", str(tmp_path / "c")),
         "--resume cannot continue a run with odometry"),
    ]:
        refused = _scfusion(*args)
        lines = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and says in lines[-1], refused.stderr


def test_scfusion_run_with_depth_icp(depth_only: Path, recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    _run_with_odometry("depth-icp", depth_only, out)
    rows = [line.split() for line in (out / "trajectory.txt").read_text().splitlines() if not line.startswith("#")]
    estimated = {index: pose_from_tum([float(value) for value in row[1:]]) for index, row in enumerate(rows)}
    truth = open_source(recorded, ReaderOptions(frames=8)).recorded_poses()
    first = truth[min(truth)]
    # The world is the first camera's frame: the true poses brought there, the trajectories agree to millimetres.
    relative = {index: np.linalg.inv(first) @ pose for index, pose in enumerate(truth[key] for key in sorted(truth))}
    assert absolute_trajectory_error(estimated, relative).max_m < 0.01


@pytest.mark.parametrize("seed", range(6))
def test_tum_values_invert_pose_from_tum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    quaternion = rng.normal(size=4)
    quaternion /= np.linalg.norm(quaternion)
    if seed == 0:
        quaternion = np.array([1.0, 0.0, 0.0, 0.0])  # a half turn about x: qw = 0, the w-free branch
    pose = pose_from_tum([*rng.normal(size=3), *quaternion])
    values = tum_values(pose)
    assert values[6] >= 0
    np.testing.assert_allclose(pose_from_tum(values), pose, atol=1e-12)
    np.testing.assert_allclose(np.abs(values[3:]), np.abs(quaternion), atol=1e-12)  # q and -q: one rotation
