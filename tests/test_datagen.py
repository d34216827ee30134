"""`scfusion gen-data` end to end on tiny rooms (two fused frames each, 32^3 sub-maps): the folder
reads back through completion/shards.py, splits are by seed, every kept sub-map passes the
filters, a room's inputs and targets match a map and a voxelization rebuilt here, and the data
does not depend on the worker count."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.datagen import passes_filters
from scfusion_ti.completion.shards import SPLITS, SubmapBatch, load_split, read_manifest, read_shard
from scfusion_ti.config import load_config
from scfusion_ti.errors import UserError
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.labels import FLOOR
from scfusion_ti.mapping import DepthIntegrator, OccupancyMap
from sim_sensor.camera import SCANNET_SIZE, DepthCamera, scannet_intrinsics
from sim_sensor.noise import KinectNoise
from sim_sensor.scene import build_scene, family_of
from sim_sensor.sequence import SimulatedSequence
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.voxelize import voxelize

SIZE = 32
FRAMES, EVERY = 400, 200  # two fused frames per room
FIRST_SEED, ROOMS = 1000, 3
# With these fractions, rooms 1000, 1001 and 1002 fall in val, train and test.
FRACTIONS = ["--val-fraction", "0.3", "--test-fraction", "0.3"]
EXPECTED_SPLITS = {"val": [1000], "train": [1001], "test": [1002]}
TINY = ["--frames", FRAMES, "--every", EVERY, "--submaps-per-room", 3, "--set", f"submap.size={SIZE}", "--no-progress"]
V1 = ["--generator", "v1"]  # the references below build v1 rooms


def _invoke(*args: object):
    return CliRunner().invoke(app, ["gen-data", *(str(a) for a in args)])


def _generate(out: Path, rooms: int, workers: int) -> Path:
    result = _invoke("--rooms", rooms, "--out", out, "--workers", workers, "--first-seed", FIRST_SEED,
                     *FRACTIONS, *TINY, *V1)
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    return out


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(tmp_path_factory.mktemp("gen2") / "data", ROOMS, workers=2)


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory: pytest.TempPathFactory) -> SubmapBatch:
    """Rooms 1000 and 1001 in one worker: room 1001 runs on the map that room 1000 used."""
    return _all_splits(_generate(tmp_path_factory.mktemp("gen1") / "data", 2, workers=1))


@pytest.fixture(scope="module")
def everything(two_workers: Path) -> SubmapBatch:
    return _all_splits(two_workers)


def _all_splits(folder: Path) -> SubmapBatch:
    manifest = read_manifest(folder)
    parts = [load_split(manifest, split) for split in SPLITS]
    return SubmapBatch(*(np.concatenate([getattr(p, key) for p in parts]) for key in
                         ("occupancy", "unknown", "target", "room_seed", "origin")))


def _by_room(batch: SubmapBatch, seed: int) -> SubmapBatch:
    return batch.take(np.flatnonzero(batch.room_seed == seed))


@pytest.mark.slow
def test_manifest_counts_and_splits_by_seed(two_workers: Path) -> None:
    manifest = read_manifest(two_workers)
    assert manifest.submap_size == SIZE and manifest.voxel_size == 0.05
    assert manifest.rooms == EXPECTED_SPLITS
    for split in SPLITS:
        batches = [read_shard(path, SIZE) for path in manifest.shard_paths(split)]
        seeds = np.concatenate([b.room_seed for b in batches]) if batches else np.zeros(0, np.int64)
        assert manifest.counts[split] == len(seeds) > 0
        assert set(seeds.tolist()) == set(manifest.rooms[split])  # each shard holds only its split's rooms
    assert "gen-data --rooms 3" in manifest.generator["command"]
    assert manifest.generator["config"]["submap"]["size"] == SIZE


@pytest.mark.slow
def test_every_submap_passes_the_filters_and_sits_on_the_floor(everything: SubmapBatch) -> None:
    assert len(everything) == ROOMS * 3
    for target in everything.target:
        counts = np.bincount(target.ravel(), minlength=12)
        assert counts[0] <= 0.95 * target.size
        assert np.count_nonzero(counts[1:]) >= 2
    # The simulator's floor is at world height 0, i.e. map y = 0; boxes start floor_margin voxels
    # below it, so their bottom layers hold floor voxels.
    margin = load_config().submap.floor_margin * load_config().map.voxel_size
    np.testing.assert_allclose(everything.origin[:, 1], -margin)
    assert np.any(everything.target == FLOOR)
    # Inputs are a partial view: some voxels unknown, some observed, unknown voxels carry 0.
    assert 0 < everything.unknown.mean() < 1
    assert np.all(everything.occupancy[everything.unknown == 1] == 0)


def test_filters_at_their_boundaries() -> None:
    target = np.zeros((20, 10, 10), np.uint8)  # 2000 voxels: 5% is 100
    target.flat[:99] = 3
    target.flat[99] = 5
    assert passes_filters(target)  # exactly 95% empty, two labels
    target.flat[99] = 0
    target.flat[:99] = 3
    target.flat[98] = 5
    assert not passes_filters(target)  # 95.05% empty
    target.flat[:200] = 3
    assert not passes_filters(target)  # one label only


@pytest.mark.slow
def test_a_room_matches_a_map_and_voxelization_rebuilt_here(taichi_cpu, one_worker: SubmapBatch) -> None:
    # Room 1001 of the one-worker run, made on a reused map, against a fresh map built here.
    seed = 1001
    config = load_config(overrides=[f"submap.size={SIZE}"])
    scene = build_scene(seed)
    trajectory = plan_trajectory(scene, FRAMES)
    width, height = SCANNET_SIZE
    with DepthCamera(scannet_intrinsics(width, height), width, height) as camera:
        sequence = SimulatedSequence(scene, trajectory, camera, every=EVERY, noise=KinectNoise())
        occupancy_map = OccupancyMap.around_camera(config.map, trajectory.poses[0], world_to_map_for_up("z"))
        integrator = DepthIntegrator(config.input, config.sensor_model)
        for frame in sequence:
            integrator.integrate(occupancy_map, frame.depth, frame.intrinsics, frame.pose)
    room = _by_room(one_worker, seed)
    assert len(room) == 3
    try:
        for n, origin in enumerate(room.origin):
            anchor = (origin - occupancy_map.origin) / occupancy_map.voxel_size
            np.testing.assert_allclose(anchor, np.round(anchor), atol=1e-9)  # on the map's voxel grid
            target = voxelize(scene, origin, (SIZE,) * 3, 0.05, occupancy_map.world_to_map)
            np.testing.assert_array_equal(target, room.target[n])
            observed, expected = _reference_input(occupancy_map, np.round(anchor).astype(int))
            np.testing.assert_array_equal(room.unknown[n], (~observed).astype(np.uint8))
            np.testing.assert_allclose(room.occupancy[n].astype(np.float64), expected, atol=1e-3)  # float16 storage
            assert observed.any() and (~observed).any()
    finally:
        occupancy_map.release()


def _reference_input(occupancy_map: OccupancyMap, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(observed: depth weight >= 2, occupancy channel clamp(2p - 1) there, else 0) of a box, from
    the map's raw voxels in numpy. Boxes may reach past the extent: outside it is unobserved."""
    axes = [np.arange(SIZE) + a for a in anchor]
    index = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = np.all((index >= 0) & (index < np.array(occupancy_map.shape)), axis=1)
    weight = np.zeros(len(index))
    log_odds = np.zeros(len(index))
    voxels = occupancy_map.read_voxels(index[inside])
    weight[inside], log_odds[inside] = voxels["depth_weight"], voxels["log_odds"]
    observed = (weight >= 2).reshape((SIZE,) * 3)
    p = 1.0 / (1.0 + 2.0 ** -log_odds.reshape((SIZE,) * 3))
    return observed, np.where(observed, np.clip(2 * p - 1, -1, 1), 0.0)


@pytest.mark.slow
def test_same_seeds_same_data_whatever_the_worker_count(one_worker: SubmapBatch, everything: SubmapBatch) -> None:
    assert sorted(set(one_worker.room_seed.tolist())) == [1000, 1001]
    for seed in (1000, 1001):
        a, b = _by_room(one_worker, seed), _by_room(everything, seed)
        assert len(a) == len(b) == 3
        for key in ("occupancy", "unknown", "target", "origin"):
            assert getattr(a, key).tobytes() == getattr(b, key).tobytes(), f"room {seed}: {key} differs"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rooms", 0], "--rooms must be at least 1"),
        (["--rooms", 1, "--val-fraction", 0.6, "--test-fraction", 0.5], "sum below 1"),
        (["--rooms", 1, "--frames", 0], "--frames must be at least 1"),
        (["--rooms", 1, "--set", "submap.size=30"], "multiple of map.block_size"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path: Path, args: list, message: str) -> None:
    result = _invoke("--out", tmp_path / "data", *args)
    assert isinstance(result.exception, UserError) and message in str(result.exception), result.output
    assert not (tmp_path / "data").exists()


@pytest.mark.slow
def test_refuses_to_overwrite_data(two_workers: Path) -> None:
    result = _invoke("--rooms", 1, "--out", two_workers)
    assert isinstance(result.exception, UserError) and "--overwrite" in str(result.exception)
    assert read_manifest(two_workers).counts["train"] > 0


@pytest.mark.slow
def test_v2_rooms_of_the_heldout_family_form_their_own_split(tmp_path: Path) -> None:
    # Rooms 1003..1005 are classic, loft and compact (sim_sensor.scene.family_of).
    seeds = [1003, 1004, 1005]
    assert [family_of(seed) for seed in seeds] == ["classic", "loft", "compact"]
    out = tmp_path / "v2"
    result = _invoke("--rooms", 3, "--out", out, "--first-seed", seeds[0], "--generator", "v2",
                     "--heldout-family", "compact", *FRACTIONS, *TINY)
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    manifest = read_manifest(out)
    assert manifest.rooms["heldout"] == [1005]
    assert sorted(manifest.rooms["train"] + manifest.rooms["val"] + manifest.rooms["test"]) == [1003, 1004]
    assert manifest.generator["room_generator"] == "v2" and manifest.generator["heldout_family"] == "compact"
    assert "--generator v2 --heldout-family compact" in manifest.generator["command"]
    heldout = load_split(manifest, "heldout")
    assert manifest.counts["heldout"] == len(heldout) > 0 and set(heldout.room_seed) == {1005}
    # The targets are v2 room 1005's voxelized ground truth (and not v1 room 1005's).
    to_map = world_to_map_for_up("z")
    v2, v1 = build_scene(1005, "v2"), build_scene(1005)
    for origin, target in zip(heldout.origin, heldout.target):
        np.testing.assert_array_equal(voxelize(v2, origin, (SIZE,) * 3, 0.05, to_map), target)
    assert any(not np.array_equal(voxelize(v1, o, (SIZE,) * 3, 0.05, to_map), t)
               for o, t in zip(heldout.origin, heldout.target))


def test_heldout_family_needs_v2_and_a_known_family(tmp_path: Path) -> None:
    for args, message in ((["--generator", "v1", "--heldout-family", "compact"], "needs --generator v2"),
                          (["--heldout-family", "attic"], "unknown 'attic'"),
                          (["--generator", "v3"], "unknown 'v3'")):
        result = _invoke("--rooms", 1, "--out", tmp_path / "data", *args)
        assert isinstance(result.exception, UserError) and message in str(result.exception), result.output
        assert not (tmp_path / "data").exists()
