"""A training data set from many rooms (`scfusion gen-data`): rooms in worker processes or Ray tasks
(scfusion_ti.executors), kept as they finish (datagen.room_cache, so an interrupted generation
resumes), splits by seed (and a held-out family), shards and the manifest through
completion.shards, statistics."""

from __future__ import annotations

import json
import logging
import time
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from scfusion_ti import __version__
from scfusion_ti.completion.shards import (
    HELDOUT_SPLIT,
    MANIFEST_NAME,
    SPLITS,
    SubmapBatch,
    shard_name,
    write_manifest,
    write_shard,
)
from scfusion_ti.config import Config, config_from_dict, config_to_dict
from scfusion_ti.datagen.boxes import MAX_EMPTY_FRACTION, MIN_NONEMPTY_LABELS
from scfusion_ti.datagen.room import RoomMaps, RoomSettings, RoomSubmaps, room_submaps
from scfusion_ti.datagen.room_cache import ROOM_CACHE, RoomCache, cached_rooms, room_identity
from scfusion_ti.executors import Executor, WorkerSetup, map_unordered
from scfusion_ti.labels import NUM_CLASSES
from scfusion_ti.runtime import init_taichi
from sim_sensor.camera import SCANNET_SIZE, DepthCamera, scannet_intrinsics
from sim_sensor.families import FAMILY_NAMES
from sim_sensor.record import SIMULATOR_VERSION
from sim_sensor.scene import family_of

log = logging.getLogger("scfusion")

SHARD_SUBMAPS = 64  # sub-maps per shard (about 64 MB in memory at 64^3 before compression)
STATS_NAME = "gen_stats.json"
SPLIT_STREAM = 12  # the split's own random stream (beside datagen.room's sampling stream)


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
    executor: Executor | None = None,
) -> DatasetSummary:
    """Generate rooms `seeds` in `workers` processes (or on `executor`) into the folder `out`, which
    holds no finished data (a manifest); the rooms an interrupted generation left there (made with
    the same settings) are kept and not made again. Shards and the manifest are written last, from
    every room in seed order, so neither the executor nor the order rooms finish in, nor an
    interruption, changes a byte. Rooms whose trajectory cannot be planned are skipped, with a
    warning, and listed in the manifest's generator. heldout_family (v2 rooms only): the rooms of
    that family go to the split HELDOUT_SPLIT instead of train / val / test, so training never
    sees the family and its split measures generalisation."""
    assert workers >= 1 and shard_submaps >= 1 and len(seeds) >= 1, "need rooms, workers and a shard size"
    assert len(set(seeds)) == len(seeds), "room seeds must be distinct"
    assert heldout_family is None or (settings.generator == "v2" and heldout_family in FAMILY_NAMES), \
        f"a held-out family needs v2 rooms and one of {FAMILY_NAMES}"
    out = Path(out)
    executor = executor or Executor("local", workers)
    start = time.perf_counter()
    cache = RoomCache(out, room_identity(config, settings))
    cache.check()
    _make_rooms(cache, seeds, config, settings, executor, progress)
    summary = _write_dataset(out, cache, seeds, config, settings, val_fraction, test_fraction, command,
                             shard_submaps, heldout_family, start)
    _write_stats(out / STATS_NAME, summary, executor)
    cache.remove()
    return summary


def _make_rooms(cache: RoomCache, seeds: Sequence[int], config: Config, settings: RoomSettings,
                executor: Executor, progress: bool) -> None:
    """Every room not in the cache yet, kept there as it finishes (in whatever order). The driver
    (this process) never touches Taichi or the renderer, and writes every file itself."""
    pending = [int(seed) for seed in seeds if not cache.has(seed)]
    if len(pending) < len(seeds):
        log.info("%d of %d rooms were generated already; making the other %d", len(seeds) - len(pending),
                 len(seeds), len(pending))
    jobs = [(seed, settings) for seed in pending]
    setup = WorkerSetup(_start_worker, (config_to_dict(config),))
    # closing: on an error here the pool or the Ray tasks stop now, not when the traceback is freed.
    with closing(map_unordered(_run_room, jobs, executor, setup=setup)) as results:
        for _, room in tqdm(results, total=len(seeds), initial=len(seeds) - len(pending), desc="rooms", unit="room",
                            disable=not progress):
            cache.save(room)


def _write_dataset(out: Path, cache: RoomCache, seeds: Sequence[int], config: Config, settings: RoomSettings,
                   val_fraction: float, test_fraction: float, command: str, shard_submaps: int,
                   heldout_family: str | None, start: float) -> DatasetSummary:
    """Shards, then the manifest, from the cached rooms in the order of `seeds`."""
    for stale in out.glob("shard_*.npz"):  # from an interrupted writing of these same rooms
        stale.unlink()
    split_names = SPLITS + ((HELDOUT_SPLIT,) if heldout_family is not None else ())
    tallies = {split: SplitTally() for split in split_names}
    writer = _ShardWriter(out, shard_submaps, tallies)
    failed: dict[int, str] = {}
    rooms: dict[int, dict[str, Any]] = {}
    for seed in seeds:
        room = cache.load(seed)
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
    return DatasetSummary(out, sha, tallies, failed, rooms, time.perf_counter() - start)


# Per worker process: the config, the camera and the map, made once by `_start_worker`.
_worker_state: dict[str, Any] = {}


def _start_worker(config_data: dict[str, Any]) -> None:
    """Once per worker process (a local pool's or a Ray worker's), before its first room."""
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


def _write_stats(path: Path, summary: DatasetSummary, executor: Executor) -> None:
    """Timings and class statistics beside the manifest (not in it: timings differ from run to
    run, and the manifest's bytes are the data's identity). wall_seconds: this invocation's (a
    resumed generation's rooms made before it are not in it)."""
    totals = summary.seconds_per_room
    document = {
        "executor": executor.kind,
        "workers": executor.workers,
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
    """What in `folder` a generation would overwrite: the manifest, shards, stats and room cache."""
    if not folder.is_dir():
        return []
    named = [folder / MANIFEST_NAME, folder / STATS_NAME, folder / ROOM_CACHE]
    return [path for path in named if path.exists()] + sorted(folder.glob("shard_*.npz"))


def resumable_rooms(folder: Path) -> int | None:
    """How many rooms an interrupted generation left in `folder` to resume from; None where there is
    none to resume (no room cache, or finished data: a manifest)."""
    if not folder.is_dir() or (folder / MANIFEST_NAME).exists() or not (folder / ROOM_CACHE).is_dir():
        return None
    return cached_rooms(folder)

