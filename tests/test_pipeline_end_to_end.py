"""The real-time system end to end, `--sync-completion`, on a small simulated room with the shipped
weights: completion fills space depth never observed and agrees with the room's ground truth there
(mapping alone scores zero), depth observations are never altered by completion, and the same frames
always give the same map.

Room 7 (a test seed, never a training seed >= 1000), 60 frames of 160x120 noisy depth (one in five
of a 10 s walk). One map serves every run (placed anew in between).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.completion.predictor import Completer, load_completer
from scfusion_ti.config import Config, load_config, replace
from scfusion_ti.evaluation.scene import MapPrediction, load_ground_truth, scene_confusions, scene_scores
from scfusion_ti.mapping import STATE_OCCUPIED, OccupancyMap
from scfusion_ti.pipeline import COMPLETION, CRF, SUBMAP_EXTRACTION, SUBMAP_FUSION, SCFusion
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.scannet import ScanNetReader

pytestmark = pytest.mark.slow  # every case here is a long end-to-end run (make test-fast skips them)

SEED, TRAJECTORY_FRAMES, EVERY = 7, 300, 5
COMPLETION_LOG_ODDS = math.log2(0.51 / 0.49)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim_sensor.record import record
    from sim_sensor.recording_spec import RecordingSpec

    out = tmp_path_factory.mktemp("room") / f"room{SEED}"
    record(RecordingSpec(SEED, TRAJECTORY_FRAMES, noise=True, width=160, height=120, every=EVERY), out, progress=False)
    return out


@pytest.fixture(scope="module")
def config() -> Config:
    # The whole system, the CRF included (off by default).
    return load_config(overrides=["pipeline.sync_completion=true", "crf.enabled=true",
                                  "map.extent=[12.8, 6.4, 12.8]"])


@pytest.fixture(scope="module")
def reader(recording: Path) -> ScanNetReader:
    return ScanNetReader(recording)


@pytest.fixture(scope="module")
def frames(reader: ScanNetReader) -> list[Frame]:
    return list(reader)


@pytest.fixture(scope="module")
def completer(config: Config) -> Completer:
    return load_completer(config.network)


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config: Config, reader: ScanNetReader) -> Iterator[OccupancyMap]:
    occupancy_map = OccupancyMap.around_camera(config.map, reader.first_valid_pose(), reader.world_to_map)
    yield occupancy_map
    occupancy_map.release()


def run(config: Config, occupancy_map: OccupancyMap, reader: ScanNetReader, frames: list[Frame],
        completer: Completer) -> tuple[dict[str, np.ndarray], SCFusion]:
    occupancy_map.reset_around_camera(reader.first_valid_pose())
    system = SCFusion(config, occupancy_map, reader.floor_height, completer if config.pipeline.completion else None)
    try:
        for frame in frames:
            assert system.integrate(frame).integrated
        system.finish()
    finally:
        system.stop_worker()
    return system.export(), system


@pytest.fixture(scope="module")
def completed(config, occupancy_map, reader, frames, completer) -> tuple[dict[str, np.ndarray], SCFusion]:
    return run(config, occupancy_map, reader, frames, completer)


@pytest.fixture(scope="module")
def mapping_only(config, occupancy_map, reader, frames, completer) -> dict[str, np.ndarray]:
    return run(replace(config, pipeline={"completion": False}), occupancy_map, reader, frames, completer)[0]


def geometric_iou_unobserved(exported: dict[str, np.ndarray], ground_truth: Path) -> float:
    occupied = exported["state"] == STATE_OCCUPIED
    prediction = MapPrediction(
        label=np.where(occupied, exported["label"], 0).astype(np.uint8), occupied=occupied,
        observed=exported["observed"], origin=exported["origin"], voxel_size=float(exported["voxel_size"]),
        world_to_map=exported["world_to_map"],
    )
    scores = scene_scores(scene_confusions(load_ground_truth(ground_truth), prediction))
    return scores["geometric"]["unobserved"]["IoU"] or 0.0


def test_every_stage_ran_in_order_and_was_timed(completed, frames) -> None:
    _, system = completed
    stats = system.backend_stats
    assert system.frames_integrated == len(frames) and stats.worker_errors == 0
    assert stats.submaps >= 3 and stats.regularized == stats.submaps  # each fused box went through the CRF
    samples = system.timer.samples
    for stage in (SUBMAP_EXTRACTION, COMPLETION, SUBMAP_FUSION, CRF):
        assert len(samples[stage]) == stats.submaps and min(samples[stage]) > 0
    kinds = [event.kind for event in stats.trace.events]
    assert kinds == ["fused", "crf"] * stats.submaps  # sync: fuse, CRF, then the next box
    counts = system.completion_counts()
    assert counts.submaps == stats.submaps and counts.lag_frames_p95 == 0  # completed in the frame queued


def test_completion_fills_space_depth_never_observed_and_matches_the_room_there(
    completed, mapping_only, recording: Path
) -> None:
    ours, _ = completed
    unobserved_occupied = (ours["state"] == STATE_OCCUPIED) & ~ours["observed"]
    assert unobserved_occupied.sum() > 10_000
    assert ((mapping_only["state"] == STATE_OCCUPIED) & ~mapping_only["observed"]).sum() == 0
    assert geometric_iou_unobserved(mapping_only, recording / "gt_voxels.npz") == 0.0
    assert geometric_iou_unobserved(ours, recording / "gt_voxels.npz") > 0.1
    assert (ours["label"][ours["state"] == STATE_OCCUPIED] > 0).mean() > 0.3  # labelled by completion


def test_depth_observations_are_never_altered_by_completion(completed, mapping_only) -> None:
    """Every voxel depth observed in the mapping-only run has the same log-odds and depth weight
    after the whole completed run, except voxels completion reached first, while still unknown:
    they carry exactly one completion observation (w + 1, L + log2(0.51 / 0.49), less what the
    log-odds clamp absorbed) on top of the same depth evidence (DESIGN.md section 5)."""
    ours, _ = completed
    reference = mapping_only
    # Completion allocates blocks beyond mapping's: compare on the mapping-only run's crop.
    offset = np.round((reference["origin"] - ours["origin"]) / float(ours["voxel_size"])).astype(int)
    assert np.all(offset >= 0)
    crop = tuple(slice(o, o + n) for o, n in zip(offset, reference["state"].shape))
    observed = reference["observed"]
    weight, log_odds = ours["depth_weight"][crop][observed], ours["log_odds"][crop][observed]
    weight_ref, log_odds_ref = reference["depth_weight"][observed], reference["log_odds"][observed]
    same = (weight == weight_ref) & (log_odds == log_odds_ref)
    # The log-odds clamp (+-100) may absorb part or all of the completion's step.
    excess = log_odds - log_odds_ref
    once_completed = (weight == np.minimum(weight_ref + 1, 100)) & (excess >= -1e-4) & (
        excess <= COMPLETION_LOG_ODDS + 1e-4
    )
    assert observed.sum() > 10_000
    assert np.all(same | once_completed)
    assert same.mean() > 0.7 and once_completed.any()


def test_sync_completion_is_deterministic(completed, config, occupancy_map, reader, frames, completer) -> None:
    first, _ = completed
    second, _ = run(config, occupancy_map, reader, frames, completer)
    assert first.keys() == second.keys()
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
