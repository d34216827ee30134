"""Odometry against true poses, behind `scfusion speed odometry`: what mapping a depth-only
recording with `--odometry depth-icp` (or kiss-icp) costs, on simulated rooms whose true poses and
ground truth are known. Each room (`sim:SEED`, a walk of `sim_frames` frames) is mapped twice at
rate 0, mapping only: with its recorded (true) poses, and with poses estimated by the odometry stage
(scfusion_ti/sensor/odometry.py, the config's `odometry` section, the method asked for), whose
trajectory starts at the recording's first pose. Per room:

- absolute trajectory error (scfusion_ti/evaluation/trajectory.py): RMSE, largest and final
  position error of the estimated trajectory after the first-frame alignment, and its mean rotation
  error, against the recorded poses; the true path's length for scale;
- surface precision and eval-scene's geometric IoU of both maps (the scores of `bench drift`,
  scfusion_ti/bench/drift.py, against the room's gt_voxels.npz), and their difference;
- the odometry's milliseconds per frame (back-projection and registration, in the reading thread).

The maps are made in memory from the lower layers a run is made of, as in `bench drift`.

A recording of the user's with poses (`compare_on_recording`, `--source`) has no ground truth: its
recorded poses are the reference. The ATE is taken against them, and the odometry map is scored
against the recorded-pose map (`map_agreement`): the share of its surface voxels within one voxel
of the reference map's occupied voxels, and the occupied voxels' IoU.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from scfusion_ti.bench.drift import SurfacePrecision, geometric_all, ground_truth_of, replay, surface_precision
from scfusion_ti.config import Config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import MapPrediction, VoxelGrid, load_ground_truth, map_prediction_from_arrays
from scfusion_ti.evaluation.trajectory import TrajectoryError, absolute_trajectory_error
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.odometry import METHODS, OdometryReader, import_kiss_icp
from scfusion_ti.sensor.registry import open_source
from sim_sensor.source import register

DEFAULT_SEEDS = (0, 1, 2)
DEFAULT_SIM_FRAMES = 150  # 5 s of a 30 Hz walk
TARGET_PRECISION_GAP = 0.03  # issue 30: surface precision within this of the true-pose run
DEFAULT_METHOD = "depth-icp"


def _odometry_config(config: Config, method: str) -> Config:
    """`config` mapping only, with odometry `method` (a UserError for an unknown one or a missing package)."""
    if method not in METHODS:
        raise UserError(f"--method: unknown odometry method {method!r} (known: {', '.join(METHODS)})")
    if method == "kiss-icp":
        import_kiss_icp()
    return replace(config, pipeline={"completion": False}, odometry={"method": method})


@dataclass(frozen=True)
class MapScores:
    frames_integrated: int
    surface: SurfacePrecision
    geometric: dict[str, float | None]
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        return {"frames_integrated": self.frames_integrated, "surface_voxels": self.surface.surface_voxels,
                "surface_precision": self.surface.precision, "geometric": dict(self.geometric),
                "wall_s": self.wall_s}


@dataclass(frozen=True)
class RoomResult:
    seed: int
    true_poses: MapScores
    odometry: MapScores
    trajectory: TrajectoryError
    odometry_ms: float  # per frame registered

    @property
    def precision_gap(self) -> float | None:
        """The true-pose map's surface precision minus the odometry map's."""
        true, estimated = self.true_poses.surface.precision, self.odometry.surface.precision
        return None if true is None or estimated is None else true - estimated

    def as_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "trajectory": self.trajectory.as_dict(), "odometry_ms_per_frame": self.odometry_ms,
                "true_poses": self.true_poses.as_dict(), "odometry": self.odometry.as_dict(),
                "surface_precision_gap": self.precision_gap}


def mean_of(values: Sequence[float | None]) -> float | None:
    present = [value for value in values if value is not None]
    return statistics.fmean(present) if present else None


class OdometryBench:
    """Maps each `sim:SEED` room twice (true poses, odometry) with `config` made mapping-only and
    its odometry `method` (its other odometry settings kept), and scores both.
    scheme_options: the sim: recording (path, sensor, ...); `report(result)` is told of each room."""

    def __init__(self, seeds: Sequence[int], sim_frames: int, config: Config, every: int = 1,
                 report: Callable[[RoomResult], None] = lambda result: None, method: str = DEFAULT_METHOD,
                 **scheme_options: object) -> None:
        if not seeds:
            raise UserError("speed odometry: no rooms (give at least one --seed)")
        self.seeds = list(dict.fromkeys(seeds))
        self.sim_frames = sim_frames
        self.every = every
        self.config = _odometry_config(config, method)  # a missing package fails before any room is rendered
        self.report = report
        self.scheme_options = scheme_options

    def run(self) -> list[RoomResult]:
        results = []
        for seed in self.seeds:
            result = self._room(seed)
            results.append(result)
            self.report(result)
        return results

    def _open(self, seed: int, poses: bool):
        register()
        return open_source(f"sim:{seed}", ReaderOptions(every=self.every, poses=poses), frames=self.sim_frames,
                           **self.scheme_options)

    def _room(self, seed: int) -> RoomResult:
        recorded = self._open(seed, poses=True)
        truth = load_ground_truth(ground_truth_of(recorded, f"sim:{seed}"))
        reference = recorded.recorded_poses()
        true_scores = self._map(recorded, truth)
        estimated = OdometryReader(self._open(seed, poses=False), self.config.odometry)
        odometry_scores = self._map(estimated, truth)
        trajectory = absolute_trajectory_error({index: pose for index, _, pose in estimated.trajectory}, reference)
        odometry = estimated.odometry
        assert odometry is not None
        return RoomResult(seed=seed, true_poses=true_scores, odometry=odometry_scores, trajectory=trajectory,
                          odometry_ms=1000.0 * odometry.seconds / max(odometry.registered, 1))

    def _map(self, reader, truth) -> MapScores:
        config = self.config
        start = time.perf_counter()
        replayed = replay(config, reader)
        prediction = map_prediction_from_arrays(replayed.arrays, config.fusion.mode)
        return MapScores(replayed.frames_integrated, surface_precision(truth, prediction),
                         geometric_all(truth, prediction), time.perf_counter() - start)


def summary(results: Sequence[RoomResult]) -> dict[str, float | None]:
    """Means over the rooms, and the largest precision gap (the target's measure)."""
    gaps = [result.precision_gap for result in results]
    return {
        "ate_rmse_m": mean_of([result.trajectory.rmse_m for result in results]),
        "ate_max_m": mean_of([result.trajectory.max_m for result in results]),
        "rotation_mean_deg": mean_of([result.trajectory.mean_deg for result in results]),
        "surface_precision_true": mean_of([result.true_poses.surface.precision for result in results]),
        "surface_precision_odometry": mean_of([result.odometry.surface.precision for result in results]),
        "surface_precision_gap_max": max((gap for gap in gaps if gap is not None), default=None),
        "geometric_iou_true": mean_of([result.true_poses.geometric["IoU"] for result in results]),
        "geometric_iou_odometry": mean_of([result.odometry.geometric["IoU"] for result in results]),
        "odometry_ms_per_frame": mean_of([result.odometry_ms for result in results]),
    }


def results_document(results: Sequence[RoomResult], facts: dict[str, Any]) -> dict[str, Any]:
    """--json: the facts (command, machine, date, sim_frames, settings), the target, the rooms and the means."""
    return {**facts, "target_precision_gap": TARGET_PRECISION_GAP, "mean": summary(results),
            "rooms": [result.as_dict() for result in results]}


# --- a recording with poses of its own ----------------------------------------------------------


@dataclass(frozen=True)
class MapAgreement:
    """How closely one map (odometry poses) follows a reference map of the same grid (recorded poses)."""

    surface_precision: SurfacePrecision  # of the map's surface voxels against the reference's occupied ones
    occupied_iou: float | None


def map_agreement(reference: MapPrediction, other: MapPrediction) -> MapAgreement:
    """`other` scored against `reference`'s occupied voxels as if they were ground truth (both maps in
    the same map frame: the same recording, the odometry's trajectory starting at its first pose)."""
    if not np.allclose(reference.world_to_map, other.world_to_map) or reference.voxel_size != other.voxel_size:
        raise ValueError("map_agreement needs two maps of one grid (world_to_map and voxel size differ)")
    # Map frame for both: the reference's occupancy as a ground-truth grid, the other's frame the same.
    truth = VoxelGrid(reference.occupied.astype(np.uint8), reference.origin.astype(np.float64), reference.voxel_size)
    in_map_frame = dataclasses.replace(other, world_to_map=np.eye(4))
    return MapAgreement(surface_precision(truth, in_map_frame), geometric_all(truth, in_map_frame)["IoU"])


@dataclass(frozen=True)
class RecordingResult:
    source: str
    trajectory: TrajectoryError
    frames_recorded_poses: int  # frames integrated with the recorded poses
    frames_odometry: int  # and with the odometry's
    agreement: MapAgreement
    odometry_ms: float  # per frame registered

    def as_dict(self) -> dict[str, Any]:
        return {"source": self.source, "trajectory": self.trajectory.as_dict(),
                "frames_recorded_poses": self.frames_recorded_poses, "frames_odometry": self.frames_odometry,
                "surface_voxels": self.agreement.surface_precision.surface_voxels,
                "surface_precision_vs_recorded_poses": self.agreement.surface_precision.precision,
                "occupied_iou_vs_recorded_poses": self.agreement.occupied_iou, "odometry_ms_per_frame": self.odometry_ms}


def compare_on_recording(source: str, config: Config, options: ReaderOptions,
                         method: str = DEFAULT_METHOD) -> RecordingResult:
    """Map `source` (any recording `scfusion run` reads, with poses) with its recorded poses and with
    the odometry `method`'s, mapping only (`config` made so, its other odometry settings kept), and compare."""
    config = _odometry_config(config, method)
    recorded = open_source(source, dataclasses.replace(options, poses=True))
    reference_poses = recorded.recorded_poses()
    if not reference_poses:
        raise UserError(f"{source}: no usable recorded pose; the comparison needs a recording with poses")
    reference = replay(config, recorded)
    estimated = OdometryReader(open_source(source, dataclasses.replace(options, poses=False)), config.odometry)
    odometry_map = replay(config, estimated)
    odometry = estimated.odometry
    assert odometry is not None
    agreement = map_agreement(map_prediction_from_arrays(reference.arrays, config.fusion.mode),
                              map_prediction_from_arrays(odometry_map.arrays, config.fusion.mode))
    trajectory = absolute_trajectory_error({index: pose for index, _, pose in estimated.trajectory}, reference_poses)
    return RecordingResult(source, trajectory, reference.frames_integrated, odometry_map.frames_integrated, agreement,
                           1000.0 * odometry.seconds / max(odometry.registered, 1))
