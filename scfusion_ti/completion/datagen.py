"""Skip-frame training data for the completion network (DESIGN.md section 6; `scfusion gen-data`).

Per room seed: the procedural room, a full-length scanning trajectory of which one frame in
`every` (200) is rendered with Kinect noise and fused through the real front-end
(`OccupancyMap.around_camera`, `integrate`), so inputs are exactly what the network sees at run
time. Candidate boxes are the run-time covering of each fused view (`cover_frustum`) plus a few
random boxes inside the room's footprint, all with their bottom at the floor. A box's input is
`extract_submap(...).network_input`; its target is the simulator's voxelization on the box's own
grid, so input and target coincide voxel for voxel.

Filter (the paper keeps sub-maps with "at most 95% empty voxels and at least 2 labels"; we read the
"and" as both must hold): at most MAX_EMPTY_FRACTION of the target's voxels empty AND at least
MIN_NONEMPTY_LABELS distinct non-empty labels in it.

`room_submaps` is the core, one room in, numpy arrays out, no file I/O. `generate_dataset` runs
rooms in worker processes (spawn; Taichi with one thread and one DepthCamera per worker, for all
of its rooms) and writes shards and the manifest through `completion.shards`. Rooms come back in
the order of their seeds whatever the worker count, and every random choice is drawn from the
room's seed, so the same seeds give the same sub-maps, byte for byte.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before sim_sensor.camera imports pyrender

import numpy as np
from tqdm import tqdm

from scfusion_ti import __version__
from scfusion_ti.completion.shards import (
    HELDOUT_SPLIT,
    MANIFEST_NAME,
    SPLITS,
    SubmapBatch,
    make_batch,
    shard_name,
    write_manifest,
    write_shard,
)
from scfusion_ti.config import Config, config_from_dict, config_to_dict
from scfusion_ti.geometry import transform_points, world_to_map_for_up
from scfusion_ti.labels import NUM_CLASSES
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.runtime import init_taichi
from scfusion_ti.submap import cover_frustum, extract_submap, resolve_floor_height, submap_bottom_index
from sim_sensor.camera import SCANNET_SIZE, DepthCamera, scannet_intrinsics
from sim_sensor.noise import KinectNoise
from sim_sensor.record import SIMULATOR_VERSION
from sim_sensor.rooms import Room
from sim_sensor.families import FAMILY_NAMES
from sim_sensor.scene import GENERATORS, Scene, build_scene, family_of
from sim_sensor.sequence import SimulatedSequence
from sim_sensor.trajectory import plan_trajectory
from sim_sensor.voxelize import voxelize

log = logging.getLogger("scfusion")

MAX_EMPTY_FRACTION = 0.95
MIN_NONEMPTY_LABELS = 2
RANDOM_BOXES = 4  # per room, besides the covering boxes
SHARD_SUBMAPS = 64  # sub-maps per shard (about 64 MB in memory at 64^3 before compression)
SIMULATOR_UP = "z"  # the simulator's world: z up, floor surface at height 0
SIMULATOR_FLOOR_HEIGHT = 0.0
STATS_NAME = "gen_stats.json"

# Random streams of our own, beside sim_sensor.scene's (1-4), so that sampling and the split
# change nothing in the room, its trajectory or its noise.
SAMPLING_STREAM, SPLIT_STREAM = 11, 12


@dataclass(frozen=True)
class RoomSettings:
    """What one room contributes. trajectory_frames None: a full-length scan. generator: the room
    generator of sim_sensor (v1, the benchmark's rooms, or v2, five families of varied rooms)."""

    every: int = 200
    trajectory_frames: int | None = None
    submaps_per_room: int = 12
    random_boxes: int = RANDOM_BOXES
    generator: str = "v1"

    def __post_init__(self) -> None:
        assert self.every >= 1 and self.submaps_per_room >= 1 and self.random_boxes >= 0, "bad room settings"
        assert self.generator in GENERATORS, f"generator must be one of {GENERATORS}"
        assert self.trajectory_frames is None or self.trajectory_frames >= 1, "trajectory_frames must be >= 1"


@dataclass(frozen=True)
class RoomSubmaps:
    """One room's kept sub-maps (batch, in the shard format's dtypes) and what it took.
    anchors: (N, 3) int32 min-corner voxel indices in the room's map; failure: why the room gave
    nothing (trajectory planning failed), else None."""

    seed: int
    batch: SubmapBatch
    anchors: np.ndarray
    fused_frames: int
    candidates: int
    examined: int
    seconds: dict[str, float]
    failure: str | None = None


class _StageClock:
    """Seconds spent per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start


# --- one room -----------------------------------------------------------------------------------


class RoomMaps:
    """One OccupancyMap for a sequence of rooms, placed anew around each room's first camera.

    Why not a new map per room: see `OccupancyMap.reset`. tests/test_datagen.py checks that a
    reused map gives the same sub-maps as a fresh one.
    """

    def __init__(self, config: Config) -> None:
        self.config = config
        self.world_to_map = world_to_map_for_up(SIMULATOR_UP)
        self._map: OccupancyMap | None = None

    def around(self, first_pose: np.ndarray) -> OccupancyMap:
        if self._map is None:
            self._map = OccupancyMap.around_camera(self.config, first_pose, self.world_to_map)
            return self._map
        self._map.reset_around_camera(first_pose)
        return self._map

    def close(self) -> None:
        if self._map is not None:
            self._map.release()
            self._map = None


def room_submaps(seed: int, config: Config, settings: RoomSettings, camera: DepthCamera,
                 maps: RoomMaps | None = None) -> RoomSubmaps:
    """Room `seed`'s training sub-maps. Needs Taichi initialised. `camera` and `maps` (default: a
    fresh map, released afterwards) are for reuse across rooms: the renderer and the map's
    kernels are slow to create. seconds: build (room and trajectory), render, fuse, cover,
    voxelize, extract, total."""
    started = time.perf_counter()
    clock = _StageClock()
    with clock("build"):
        scene = build_scene(seed, settings.generator)
        try:
            trajectory = plan_trajectory(scene, settings.trajectory_frames)
        except RuntimeError as error:  # the planner's documented failure: no loop through this room
            clock.seconds["total"] = time.perf_counter() - started
            return _failed_room(seed, config.submap.size, str(error), clock.seconds)
    sequence = SimulatedSequence(scene, trajectory, camera, every=settings.every, noise=KinectNoise())
    own_maps = maps is None
    maps = RoomMaps(config) if maps is None else maps
    assert maps.config == config, "the maps were made for another config"
    try:
        occupancy_map = maps.around(trajectory.poses[sequence.indices[0]])
        poses = _fuse(occupancy_map, sequence, clock)
        rng = np.random.default_rng((seed, SAMPLING_STREAM))
        with clock("cover"):
            anchors = candidate_anchors(occupancy_map, poses, sequence.intrinsics, camera.width, camera.height,
                                        scene.room, settings.random_boxes, rng)
        kept, inputs, targets, examined = _sample(occupancy_map, scene, anchors, settings.submaps_per_room, rng, clock)
        origins = submap_origins(occupancy_map, kept)
    finally:
        if own_maps:
            maps.close()
    batch = _as_batch(inputs, targets, seed, origins, config.submap.size)
    clock.seconds["total"] = time.perf_counter() - started
    return RoomSubmaps(seed, batch, kept, len(poses), len(anchors), examined, clock.seconds)


def _fuse(occupancy_map: OccupancyMap, sequence: SimulatedSequence, clock: _StageClock) -> list[np.ndarray]:
    """Render and integrate every chosen frame; returns the poses of the integrated ones."""
    poses = []
    for index in sequence.indices:
        with clock("render"):
            frame, _ = sequence.render(index)
        with clock("fuse"):
            stats = occupancy_map.integrate(frame.depth, frame.intrinsics, frame.pose)
        if stats.integrated:
            poses.append(frame.pose)
    return poses


def floor_bottom(occupancy_map: OccupancyMap) -> tuple[float, int]:
    """The floor height that run time uses for simulator input (config.map.floor_height if set,
    else 0) and the map-y voxel index of the sub-maps' bottom layer."""
    floor_height = resolve_floor_height(occupancy_map, SIMULATOR_FLOOR_HEIGHT, camera_height=0.0)
    assert floor_height is not None, "the reader's floor height is given, so it always resolves"
    return floor_height, submap_bottom_index(occupancy_map, floor_height)


def candidate_anchors(
    occupancy_map: OccupancyMap,
    poses: Sequence[np.ndarray],
    intrinsics: np.ndarray,
    width: int,
    height: int,
    room: Room,
    random_boxes: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N, 3) int32 distinct anchors in lexicographic order: the run-time covering of each pose
    (config.submap.covering) and `random_boxes` boxes centred on random points of the room's
    footprint, all bottom-aligned to the floor."""
    floor_height, bottom = floor_bottom(occupancy_map)
    covering = [cover_frustum(occupancy_map, pose, intrinsics, width, height, floor_height) for pose in poses]
    inside = random_anchors(occupancy_map, room, bottom, random_boxes, rng)
    return np.unique(np.concatenate([*covering, inside]).astype(np.int32).reshape(-1, 3), axis=0)


def random_anchors(occupancy_map: OccupancyMap, room: Room, bottom: int, count: int,
                   rng: np.random.Generator) -> np.ndarray:
    """(count, 3) int32 anchors of boxes centred (in x and z) on uniform random points of the
    room's interior footprint (world x-y), with bottom layer `bottom`."""
    size = occupancy_map.config.submap.size
    low, high = room.extent_xy
    centres = np.zeros((0, 2))
    while len(centres) < count:  # rejection sampling: an L-shaped room fills most of its bounding box
        draws = rng.uniform(low, high, size=(4 * count, 2))
        centres = np.concatenate([centres, draws[room.contains_xy(draws)]])
    world = np.c_[centres[:count], np.full(count, SIMULATOR_FLOOR_HEIGHT)]
    voxel = occupancy_map.voxel_index(transform_points(occupancy_map.world_to_map, world))
    anchors = np.c_[voxel[:, 0] - size // 2, np.full(count, bottom), voxel[:, 2] - size // 2]
    return anchors.astype(np.int32).reshape(-1, 3)


def submap_origins(occupancy_map: OccupancyMap, anchors: np.ndarray) -> np.ndarray:
    """(N, 3) map-frame min corners of the boxes at `anchors`."""
    return occupancy_map.origin + np.asarray(anchors, np.float64).reshape(-1, 3) * occupancy_map.voxel_size


def passes_filters(target: np.ndarray) -> bool:
    """At most MAX_EMPTY_FRACTION empty voxels and at least MIN_NONEMPTY_LABELS non-empty labels."""
    counts = np.bincount(target.ravel(), minlength=NUM_CLASSES)
    empty_fraction = counts[0] / target.size
    return bool(empty_fraction <= MAX_EMPTY_FRACTION and np.count_nonzero(counts[1:]) >= MIN_NONEMPTY_LABELS)


def _sample(occupancy_map: OccupancyMap, scene: Scene, anchors: np.ndarray, limit: int, rng: np.random.Generator,
            clock: _StageClock) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray], int]:
    """Up to `limit` boxes that pass the filters, chosen at random: the candidates in a random
    order, the first `limit` that pass (a uniform choice among the passing ones that needs no
    voxelization of the rest). Returns kept anchors, inputs, targets and how many were examined."""
    size = occupancy_map.config.submap.size
    kept, inputs, targets = [], [], []
    examined = 0
    for row in rng.permutation(len(anchors)):
        if len(kept) == limit:
            break
        examined += 1
        origin = submap_origins(occupancy_map, anchors[row])[0]
        with clock("voxelize"):
            target = voxelize(scene, origin, (size, size, size), occupancy_map.voxel_size, occupancy_map.world_to_map)
        if not passes_filters(target):
            continue
        with clock("extract"):
            inputs.append(extract_submap(occupancy_map, anchors[row]).network_input)
        targets.append(target)
        kept.append(anchors[row])
    return np.array(kept, np.int32).reshape(-1, 3), inputs, targets, examined


def _as_batch(inputs: list[np.ndarray], targets: list[np.ndarray], seed: int, origins: np.ndarray,
              size: int) -> SubmapBatch:
    if not inputs:
        empty = np.zeros((0, size, size, size), np.float32)
        return make_batch(empty, empty, empty.astype(np.uint8), np.zeros(0, np.int64), np.zeros((0, 3)))
    stacked = np.stack(inputs)
    return make_batch(stacked[:, 0], stacked[:, 1], np.stack(targets), np.full(len(inputs), seed, np.int64), origins)


def _failed_room(seed: int, size: int, reason: str, seconds: dict[str, float]) -> RoomSubmaps:
    batch = _as_batch([], [], seed, np.zeros((0, 3)), size)
    return RoomSubmaps(seed, batch, np.zeros((0, 3), np.int32), 0, 0, 0, dict(seconds), failure=reason)


# --- splits -------------------------------------------------------------------------------------


def split_of(seed: int, val_fraction: float, test_fraction: float) -> str:
    """The split of room `seed`, from the seed alone (so a room keeps its split when the data set
    grows): u uniform from the seed's own stream; test if u < test_fraction, val if u <
    test_fraction + val_fraction, else train."""
    assert 0 <= val_fraction and 0 <= test_fraction and val_fraction + test_fraction < 1, "bad split fractions"
    draw = float(np.random.default_rng((int(seed), SPLIT_STREAM)).random())
    if draw < test_fraction:
        return "test"
    return "val" if draw < test_fraction + val_fraction else "train"


def room_split(seed: int, val_fraction: float, test_fraction: float, heldout_family: str | None = None) -> str:
    """split_of, but a v2 room of `heldout_family` goes to HELDOUT_SPLIT."""
    if heldout_family is not None and family_of(seed) == heldout_family:
        return HELDOUT_SPLIT
    return split_of(seed, val_fraction, test_fraction)


# --- the data set -------------------------------------------------------------------------------


@dataclass
class SplitTally:
    """What one split holds so far."""

    rooms: list[int] = field(default_factory=list)
    shards: list[str] = field(default_factory=list)
    submaps: int = 0
    class_counts: np.ndarray = field(default_factory=lambda: np.zeros(NUM_CLASSES, np.int64))
    unknown_voxels: int = 0
    voxels: int = 0

    def add(self, batch: SubmapBatch) -> None:
        self.submaps += len(batch)
        self.class_counts += np.bincount(batch.target.ravel(), minlength=NUM_CLASSES).astype(np.int64)
        self.unknown_voxels += int(np.count_nonzero(batch.unknown))
        self.voxels += int(batch.unknown.size)

    @property
    def unknown_fraction(self) -> float:
        return self.unknown_voxels / self.voxels if self.voxels else float("nan")


@dataclass(frozen=True)
class DatasetSummary:
    folder: Path
    manifest_sha256: str
    splits: dict[str, SplitTally]
    failed_rooms: dict[int, str]
    rooms: dict[int, dict[str, Any]]  # per room: fused frames, candidates, examined, kept, seconds
    wall_seconds: float

    @property
    def seconds_per_room(self) -> np.ndarray:
        return np.array([room["seconds"]["total"] for room in self.rooms.values()])


class _ShardWriter:
    """Buffers each split's sub-maps and writes a shard every `shard_submaps` (and at the end)."""

    def __init__(self, folder: Path, shard_submaps: int, tallies: dict[str, SplitTally]) -> None:
        self.folder, self.shard_submaps, self.tallies = folder, shard_submaps, tallies
        self.pending: dict[str, list[SubmapBatch]] = {split: [] for split in tallies}
        self.next_index = 0

    def add(self, split: str, batch: SubmapBatch) -> None:
        if len(batch):
            self.pending[split].append(batch)
        while sum(len(part) for part in self.pending[split]) >= self.shard_submaps:
            merged = _concatenate(self.pending[split])
            self.pending[split] = [merged.take(slice(self.shard_submaps, None))]
            self._write(split, merged.take(slice(0, self.shard_submaps)))

    def flush(self) -> None:
        for split in self.pending:
            parts = [part for part in self.pending[split] if len(part)]
            if parts:
                self._write(split, _concatenate(parts))
            self.pending[split] = []

    def _write(self, split: str, batch: SubmapBatch) -> None:
        name = shard_name(self.next_index)
        write_shard(self.folder / name, batch)
        self.tallies[split].shards.append(name)
        self.next_index += 1


def _concatenate(parts: list[SubmapBatch]) -> SubmapBatch:
    keys = ("occupancy", "unknown", "target", "room_seed", "origin")
    return SubmapBatch(*(np.concatenate([getattr(part, key) for part in parts]) for key in keys))


def generate_dataset(
    out: Path,
    seeds: Sequence[int],
    config: Config,
    settings: RoomSettings,
    workers: int,
    val_fraction: float,
    test_fraction: float,
    command: str,
    shard_submaps: int = SHARD_SUBMAPS,
    progress: bool = True,
    heldout_family: str | None = None,
) -> DatasetSummary:
    """Generate rooms `seeds` in `workers` processes into the folder `out` (which must hold no
    data yet) and write the manifest last; rooms whose trajectory cannot be planned are skipped,
    with a warning, and listed in the manifest's generator. heldout_family (v2 rooms only): the
    rooms of that family go to the split HELDOUT_SPLIT instead of train / val / test, so training
    never sees the family and its split measures generalisation."""
    assert workers >= 1 and shard_submaps >= 1 and len(seeds) >= 1, "need rooms, workers and a shard size"
    assert len(set(seeds)) == len(seeds), "room seeds must be distinct"
    assert heldout_family is None or (settings.generator == "v2" and heldout_family in FAMILY_NAMES), \
        f"a held-out family needs v2 rooms and one of {FAMILY_NAMES}"
    out = Path(out)
    start = time.perf_counter()
    split_names = SPLITS + ((HELDOUT_SPLIT,) if heldout_family is not None else ())
    tallies = {split: SplitTally() for split in split_names}
    writer = _ShardWriter(out, shard_submaps, tallies)
    failed: dict[int, str] = {}
    rooms: dict[int, dict[str, Any]] = {}
    for room in _rooms_in_workers(seeds, config, settings, workers, progress):
        rooms[room.seed] = _room_record(room)
        if room.failure is not None:
            log.warning("room %d skipped: %s", room.seed, room.failure)
            failed[room.seed] = room.failure
            continue
        split = room_split(room.seed, val_fraction, test_fraction, heldout_family)
        tallies[split].rooms.append(room.seed)
        tallies[split].add(room.batch)
        writer.add(split, room.batch)
    writer.flush()
    generator = _generator_record(command, config, settings, seeds, val_fraction, test_fraction, failed,
                                  heldout_family)
    sha = write_manifest(
        out, config.submap.size, config.map.voxel_size,
        splits={split: tally.shards for split, tally in tallies.items()},
        rooms={split: tally.rooms for split, tally in tallies.items()},
        counts={split: tally.submaps for split, tally in tallies.items()},
        generator=generator,
    )
    summary = DatasetSummary(out, sha, tallies, failed, rooms, time.perf_counter() - start)
    _write_stats(out / STATS_NAME, summary, workers)
    return summary


def _rooms_in_workers(seeds: Sequence[int], config: Config, settings: RoomSettings, workers: int,
                      progress: bool) -> Iterator[RoomSubmaps]:
    """Each room's result, in the order of `seeds` (imap keeps it, so the shards do not depend on
    which worker finishes first). The main process never touches Taichi or the renderer."""
    context = multiprocessing.get_context("spawn")
    jobs = [(int(seed), settings) for seed in seeds]
    with context.Pool(min(workers, len(jobs)), initializer=_start_worker, initargs=(config_to_dict(config),)) as pool:
        results = pool.imap(_run_room, jobs, chunksize=1)
        yield from tqdm(results, total=len(jobs), desc="rooms", unit="room", disable=not progress)


# Per worker process: the config, the camera and the map, made once by `_start_worker`.
_worker_state: dict[str, Any] = {}


def _start_worker(config_data: dict[str, Any]) -> None:
    # One Taichi thread per worker: the workers are the parallelism.
    init_taichi("cpu", threads=1)
    width, height = SCANNET_SIZE
    config = config_from_dict(config_data)
    _worker_state["config"] = config
    _worker_state["camera"] = DepthCamera(scannet_intrinsics(width, height), width, height)
    _worker_state["maps"] = RoomMaps(config)


def _run_room(job: tuple[int, RoomSettings]) -> RoomSubmaps:
    seed, settings = job
    state = _worker_state
    return room_submaps(seed, state["config"], settings, state["camera"], state["maps"])


def _generator_record(command: str, config: Config, settings: RoomSettings, seeds: Sequence[int],
                      val_fraction: float, test_fraction: float, failed: dict[int, str],
                      heldout_family: str | None) -> dict[str, Any]:
    return {
        "command": command,
        "scfusion_version": __version__,
        "simulator_version": SIMULATOR_VERSION,
        "room_generator": settings.generator,
        "heldout_family": heldout_family,
        "seeds": [int(seed) for seed in seeds],
        "every": settings.every,
        "trajectory_frames": settings.trajectory_frames,
        "submaps_per_room": settings.submaps_per_room,
        "random_boxes_per_room": settings.random_boxes,
        "filters": {"max_empty_fraction": MAX_EMPTY_FRACTION, "min_nonempty_labels": MIN_NONEMPTY_LABELS},
        "split": {"val_fraction": val_fraction, "test_fraction": test_fraction,
                  "rule": f"u = numpy default_rng((seed, {SPLIT_STREAM})).random(): test if u < test_fraction, "
                          "val if u < test_fraction + val_fraction, else train"},
        "failed_rooms": {str(seed): reason for seed, reason in sorted(failed.items())},
        "config": config_to_dict(config),
    }


def _room_record(room: RoomSubmaps) -> dict[str, Any]:
    return {
        "fused_frames": room.fused_frames, "candidates": room.candidates, "examined": room.examined,
        "kept": len(room.batch), "seconds": {stage: round(value, 4) for stage, value in room.seconds.items()},
    }


def _write_stats(path: Path, summary: DatasetSummary, workers: int) -> None:
    """Timings and class statistics beside the manifest (not in it: timings differ from run to
    run, and the manifest's bytes are the data's identity)."""
    totals = summary.seconds_per_room
    document = {
        "workers": workers,
        "wall_seconds": round(summary.wall_seconds, 3),
        "seconds_per_room": {
            "mean": float(totals.mean()), "median": float(np.median(totals)), "max": float(totals.max()),
        },
        "splits": {
            split: {"rooms": len(tally.rooms), "submaps": tally.submaps, "shards": len(tally.shards),
                    "class_counts": tally.class_counts.tolist(),
                    "unknown_fraction": tally.unknown_fraction if tally.voxels else None}
            for split, tally in summary.splits.items()
        },
        "rooms": {str(seed): record for seed, record in summary.rooms.items()},
    }
    path.write_text(json.dumps(document, indent=2) + "\n")


def existing_data(folder: Path) -> list[Path]:
    """What in `folder` a generation would overwrite: the manifest, shards and stats."""
    if not folder.is_dir():
        return []
    named = [folder / MANIFEST_NAME, folder / STATS_NAME]
    return [path for path in named if path.exists()] + sorted(folder.glob("shard_*.npz"))
