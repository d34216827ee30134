"""Mapping accuracy under pose drift, behind `scfusion speed drift`: what a real tracker's drift
costs the map. For each drift level and each seed of the perturbation, the sequence is mapped at
rate 0 (every frame integrated) with its camera poses drifted by the config's `stream` section
(scfusion_ti/sensor/perturb.py, the same playback `scfusion run` uses), and the map is scored against
the room's ground truth (gt_voxels.npz, which simulated recordings have).

The numbers, per run (each level's row is their mean over the seeds):

- final translation / rotation error: the perturbation's own error of the last frame it let through
  (stream.csv's translation_error_m, rotation_error_deg): how far the drifted pose is from the
  recorded one at the end of the sequence;
- surface precision (`surface_precision`): the share of the map's occupied surface voxels (occupied,
  with a 6-neighbour that is not) whose centre lies in a ground-truth cell at most `tolerance_voxels`
  (1) voxel from a ground-truth occupied cell, centre to centre (a Euclidean distance transform of
  the ground truth's occupancy: independent of the map code). Surfaces pushed into solid ground truth
  count as within: this measures surfaces floating in the air, the recall and IoU measure the rest;
- geometric IoU, precision and recall: scene eval's class-agnostic scores on all voxels
  (scfusion_ti/evaluation/scene.py, exactly what `scfusion eval-scene` reports as geometric "all").

The maps are made with the lower layers a run is made of (`reconstruction`, `stream_playback`,
`run_frames`, `SCFusion.finish`/`export`) and scored in memory: no run folder is written.

Taichi and torch are imported inside the functions that need them: the CLI imports this module at
start-up for its defaults.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence

import numpy as np

from scfusion_ti.api import reconstruction
from scfusion_ti.config import Config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import (
    MapPrediction,
    VoxelGrid,
    load_ground_truth,
    map_prediction_from_arrays,
    scene_confusions,
    scene_scores,
    surface_shell,
)
from scfusion_ti.sensor.base import ReaderOptions, SequenceReader
from scfusion_ti.sensor.perturb import StreamPerturbation, stream_playback
from scfusion_ti.sensor.registry import open_source

if TYPE_CHECKING:
    from scfusion_ti.backend.worker import Completes

DEFAULT_DRIFT_M = (0.0, 0.002, 0.005, 0.01, 0.02)  # m per sqrt(s) per world axis
DEFAULT_DRIFT_DEG = 0.0  # deg per sqrt(s) per world axis, every level: translation drift only by default
DEFAULT_SEEDS = (0, 1)
DEFAULT_FRAMES = 300  # 10 s of a 30 Hz recording
TOLERANCE_VOXELS = 1.0
GROUND_TRUTH = "gt_voxels.npz"
_SLACK = 1e-6  # the distance transform's exact integer distances (1.0, 2.0) must not fall on the wrong side


@dataclass(frozen=True)
class DriftLevel:
    """One drift setting: stream.pose_drift_m and stream.pose_drift_deg."""

    drift_m: float
    drift_deg: float


def drift_levels(drift_m: Optional[Sequence[float]], drift_deg: Optional[Sequence[float]]) -> list[DriftLevel]:
    """The levels of --drift-m (default DEFAULT_DRIFT_M) and --drift-deg: none given, DEFAULT_DRIFT_DEG for
    every level; one value, that value for every level; as many as --drift-m, pairwise. A UserError for
    a negative or non-finite value or another count of --drift-deg."""
    translations = list(drift_m) if drift_m else list(DEFAULT_DRIFT_M)
    rotations = list(drift_deg) if drift_deg else [DEFAULT_DRIFT_DEG]
    for flag, values in (("--drift-m", translations), ("--drift-deg", rotations)):
        for value in values:
            if not (math.isfinite(value) and value >= 0):
                raise UserError(f"{flag}: drift must be a finite number >= 0 per sqrt(s) (got {value:g})")
    if len(rotations) == 1:
        rotations = rotations * len(translations)
    elif len(rotations) != len(translations):
        raise UserError(f"--drift-deg: give one value (every level) or one per --drift-m ({len(translations)}), "
                        f"not {len(rotations)}")
    return [DriftLevel(float(m), float(deg)) for m, deg in zip(translations, rotations)]


def check_seeds(seeds: Optional[Sequence[int]]) -> list[int]:
    """--seed values (default DEFAULT_SEEDS), each >= 0 (stream.seed), duplicates dropped in order."""
    chosen = list(dict.fromkeys(seeds)) if seeds else list(DEFAULT_SEEDS)
    negative = [seed for seed in chosen if seed < 0]
    if negative:
        raise UserError(f"--seed: perturbation seeds must be >= 0 (got {negative[0]})")
    return chosen


def ground_truth_of(reader: SequenceReader, source: str) -> Path:
    """The gt_voxels.npz beside the reader's recording, or a UserError: the benchmark needs one."""
    root = reader.root if reader.root.is_dir() else reader.root.parent  # a .sens file: its folder
    path = root / GROUND_TRUTH
    if not path.is_file():
        raise UserError(f"{source}: no ground truth ({path} not found); bench drift scores maps against a room's "
                        f"{GROUND_TRUTH}, which sim:SEED recordings have")
    return path


# --- scoring ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SurfacePrecision:
    """surface_voxels: the map's occupied surface voxels; within: those within tolerance_voxels of the
    ground truth's occupied cells."""

    surface_voxels: int
    within: int
    tolerance_voxels: float

    @property
    def precision(self) -> float | None:
        return self.within / self.surface_voxels if self.surface_voxels else None


def surface_precision(truth: VoxelGrid, prediction: MapPrediction,
                      tolerance_voxels: float = TOLERANCE_VOXELS) -> SurfacePrecision:
    """The share of the map's occupied surface voxels within `tolerance_voxels` of a ground-truth occupied
    voxel. Each surface voxel's centre (map frame) is brought into the world frame and looked up in the
    ground truth's grid (the cell containing it); that cell's Euclidean distance, centre to centre in
    ground-truth voxels, to the nearest occupied cell must be at most the tolerance. The grid is padded
    with empty cells so that surfaces just outside it are judged too; farther out nothing is within."""
    from scipy.ndimage import distance_transform_edt  # scipy: about a second to import, only here

    shell = surface_shell(prediction.occupied)
    index = np.argwhere(shell)
    if not len(index):
        return SurfacePrecision(0, 0, tolerance_voxels)
    centres_map = prediction.origin + (index + 0.5) * prediction.voxel_size
    map_to_world = np.linalg.inv(prediction.world_to_map)
    centres_world = centres_map @ map_to_world[:3, :3].T + map_to_world[:3, 3]
    occupied = truth.label != 0
    if not occupied.any():
        return SurfacePrecision(len(index), 0, tolerance_voxels)
    pad = int(math.ceil(tolerance_voxels)) + 1
    padded = np.pad(occupied, pad, constant_values=False)
    distance = distance_transform_edt(~padded)  # 0 on occupied cells, else to the nearest one, in voxels
    cells = np.floor((centres_world - (truth.origin - pad * truth.voxel_size)) / truth.voxel_size).astype(np.int64)
    inside = np.all((cells >= 0) & (cells < np.array(padded.shape)), axis=1)
    i, j, k = cells[inside].T
    within = int(np.count_nonzero(distance[i, j, k] <= tolerance_voxels + _SLACK))
    return SurfacePrecision(len(index), within, tolerance_voxels)


def geometric_all(truth: VoxelGrid, prediction: MapPrediction) -> dict[str, float | None]:
    """Scene eval's class-agnostic IoU, Precision and Recall on all voxels (eval-scene's geometric "all")."""
    return scene_scores(scene_confusions(truth, prediction))["geometric"]["all"]


# --- running ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriftRun:
    """One map: a level, a perturbation seed (None: the level perturbs nothing, so one run stands for
    every seed), the perturbation's errors and the scores."""

    level: DriftLevel
    seed: int | None
    frames_read: int
    frames_integrated: int
    final_translation_m: float
    final_rotation_deg: float
    mean_translation_m: float
    mean_rotation_deg: float
    surface: SurfacePrecision
    geometric: dict[str, float | None]
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "frames_read": self.frames_read,
            "frames_integrated": self.frames_integrated,
            "final_translation_error_m": self.final_translation_m,
            "final_rotation_error_deg": self.final_rotation_deg,
            "mean_translation_error_m": self.mean_translation_m,
            "mean_rotation_error_deg": self.mean_rotation_deg,
            "surface_voxels": self.surface.surface_voxels,
            "surface_within": self.surface.within,
            "surface_precision": self.surface.precision,
            "geometric": dict(self.geometric),
            "wall_s": self.wall_s,
        }


def _mean(values: Sequence[float | None]) -> float | None:
    present = [value for value in values if value is not None]
    return statistics.fmean(present) if present else None


@dataclass(frozen=True)
class LevelResult:
    """A level's runs and their means over the seeds."""

    level: DriftLevel
    runs: list[DriftRun] = field(default_factory=list)

    def mean(self) -> dict[str, float | None]:
        runs = self.runs
        return {
            "final_translation_error_m": _mean([run.final_translation_m for run in runs]),
            "final_rotation_error_deg": _mean([run.final_rotation_deg for run in runs]),
            "surface_precision": _mean([run.surface.precision for run in runs]),
            "geometric_iou": _mean([run.geometric["IoU"] for run in runs]),
            "geometric_precision": _mean([run.geometric["Precision"] for run in runs]),
            "geometric_recall": _mean([run.geometric["Recall"] for run in runs]),
            "surface_voxels": _mean([float(run.surface.surface_voxels) for run in runs]),
        }

    def as_dict(self) -> dict[str, Any]:
        return {"drift_m": self.level.drift_m, "drift_deg": self.level.drift_deg, "mean": self.mean(),
                "runs": [run.as_dict() for run in self.runs]}


def _errors(perturbation: StreamPerturbation | None) -> tuple[float, float, float, float]:
    """Final and mean translation (m) and rotation (deg) errors of the frames let through; zeros without
    a perturbation (the poses are the recorded ones)."""
    rows = [row for row in perturbation.rows if row.emitted] if perturbation is not None else []
    if not rows:
        return 0.0, 0.0, 0.0, 0.0
    translations = [float(row.translation_error_m or 0.0) for row in rows]
    rotations = [float(row.rotation_error_deg or 0.0) for row in rows]
    return translations[-1], rotations[-1], statistics.fmean(translations), statistics.fmean(rotations)


class DriftBench:
    """Maps `source` (opened with `options`; scheme options such as a sim: recording's length in
    `scheme_options`) once per level and seed with `config` (completion as config.pipeline says, made
    synchronous) and scores each map against the recording's ground truth. `report(run)`: told of each
    run as it ends (progress)."""

    def __init__(self, source: str, options: ReaderOptions, config: Config,
                 report: Callable[[DriftRun], None] = lambda run: None, **scheme_options: object) -> None:
        self.source = source
        self.options = options
        self.scheme_options = scheme_options
        # Completion (when on) is synchronous so that a map does not depend on the machine's speed.
        self.config = replace(config, pipeline={"sync_completion": True}) if config.pipeline.completion else config
        self.report = report
        reader = self._open()  # a bad source or a missing ground truth fails here, before Taichi or torch
        self.truth: VoxelGrid = load_ground_truth(ground_truth_of(reader, source))
        self.completer: Completes | None = None
        self.network = ""

    def _open(self) -> SequenceReader:
        return open_source(self.source, self.options, **self.scheme_options)

    def run(self, levels: Sequence[DriftLevel], seeds: Sequence[int]) -> list[LevelResult]:
        """Every level with every seed; a level whose stream perturbs nothing runs once."""
        if self.config.pipeline.completion and self.completer is None:
            from scfusion_ti.run.session import load_network  # the run's session imports the core (Taichi)

            # Loaded once for every run: the runs differ in their poses only.
            self.completer, self.config, self.network = load_network(self.config)
        results = []
        for level in levels:
            result = LevelResult(level)
            for seed in seeds:
                config = self._level_config(level, seed)
                if not config.stream.enabled and result.runs:
                    break  # nothing random: another seed would map the same poses again
                run = self._map_and_score(level, seed if config.stream.enabled else None, config)
                result.runs.append(run)
                self.report(run)
            results.append(result)
        return results

    def _level_config(self, level: DriftLevel, seed: int) -> Config:
        return replace(self.config, stream={"pose_drift_m": level.drift_m, "pose_drift_deg": level.drift_deg,
                                            "seed": seed})

    def _map_and_score(self, level: DriftLevel, seed: int | None, config: Config) -> DriftRun:
        start = time.perf_counter()
        reader = self._open()  # a fresh reader per run: nothing a pass counts carries over
        replayed = replay(config, reader, self.completer)
        arrays, integrated, perturbation, loop = (replayed.arrays, replayed.frames_integrated,
                                                  replayed.perturbation, replayed.loop)
        prediction = map_prediction_from_arrays(arrays, config.fusion.mode)
        final_m, final_deg, mean_m, mean_deg = _errors(perturbation)
        return DriftRun(
            level=level, seed=seed, frames_read=len(perturbation.rows) if perturbation is not None else loop.delivered,
            frames_integrated=integrated, final_translation_m=final_m, final_rotation_deg=final_deg,
            mean_translation_m=mean_m, mean_rotation_deg=mean_deg,
            surface=surface_precision(self.truth, prediction), geometric=geometric_all(self.truth, prediction),
            wall_s=time.perf_counter() - start,
        )


def results_document(results: Sequence[LevelResult], facts: dict[str, Any]) -> dict[str, Any]:
    """--json: the facts of the benchmark (source, frames, every, completion, seeds, command, machine, date,
    wall_s, network), tolerance_voxels, and "levels": per level {drift_m, drift_deg, "mean": the seeds'
    means (final_translation_error_m, final_rotation_error_deg, surface_precision, geometric_iou,
    geometric_precision, geometric_recall, surface_voxels), "runs": per seed (null: a level without
    drift, run once) its frames read and integrated, final and mean pose errors, surface_voxels,
    surface_within, surface_precision, "geometric" {IoU, Precision, Recall} and wall_s}."""
    return {**facts, "tolerance_voxels": TOLERANCE_VOXELS, "levels": [result.as_dict() for result in results]}


@dataclass(frozen=True)
class Replay:
    """What one replay of a reader through a reconstruction leaves (`replay`)."""

    arrays: dict
    frames_integrated: int
    perturbation: Any  # sensor.perturb's record of the stream, None when the stream is unperturbed
    loop: Any  # run.loop's LoopResult


def replay(config: Config, reader: Any, completer: Any = None) -> Replay:
    """Every frame of `reader` through a reconstruction of `config` (the benchmarks' stream
    playback, no rate), finished; a KeyboardInterrupt if the loop was interrupted."""
    from scfusion_ti.run.loop import run_frames  # imports the core (Taichi)

    with reconstruction(config, reader, completer) as system:
        playback, perturbation = stream_playback(reader, 0.0, config.pipeline.input_queue_size, config.stream)
        loop = run_frames(system, playback, len(reader), progress=False)
        if loop.interrupted:
            raise KeyboardInterrupt
        system.finish()
        return Replay(system.export(), system.frames_integrated, perturbation, loop)
