"""A training data set from many rooms (`scfusion gen-data`): rooms in worker processes, splits by
seed (and a held-out family), shards and the manifest through completion.shards, statistics."""

from __future__ import annotations

import json
import logging
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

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

