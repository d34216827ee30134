"""Small blocky sub-maps with a known answer, for tests and smoke runs of training (not training data).

Each sub-map has a floor slab, a wall along x = 0 and one box of a random furniture class standing
on the floor. The "camera" saw the part with z below a random cut: there the occupancy channel is
+-0.8, beyond it everything is unknown; box and wall voxels more than one voxel deep are unknown too,
as behind a real observed surface.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scfusion_ti.completion.shards import SPLITS, SubmapBatch, make_batch, shard_name, write_manifest, write_shard
from scfusion_ti.labels import BED, CHAIR, FLOOR, FURNITURE, SOFA, TABLE, WALL

BOX_CLASSES = (CHAIR, BED, SOFA, TABLE, FURNITURE)
_OBSERVED_OCCUPANCY = 0.8


def _one_submap(size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    thickness = max(1, size // 16)
    target = np.zeros((size, size, size), np.uint8)
    target[:, :thickness, :] = FLOOR
    target[:thickness, thickness:, :] = WALL
    low, high = size // 5, size // 2
    extent = rng.integers(low, high + 1, size=3)
    corner_x = rng.integers(thickness + 1, size - extent[0])
    corner_z = rng.integers(0, size - extent[2])
    target[corner_x:corner_x + extent[0], thickness:thickness + extent[1],
           corner_z:corner_z + extent[2]] = rng.choice(BOX_CLASSES)
    cut = int(rng.integers(size // 3, 2 * size // 3))
    unknown = np.zeros_like(target)
    unknown[:, :, cut:] = 1
    solid = target != 0
    inner = solid.copy()
    for axis in range(3):  # voxels whose 6 neighbours are all solid lie behind the surface
        inner[...] &= np.roll(solid, 1, axis) & np.roll(solid, -1, axis)
    unknown[inner] = 1
    occupancy = np.where(solid, _OBSERVED_OCCUPANCY, -_OBSERVED_OCCUPANCY).astype(np.float32)
    occupancy[unknown == 1] = 0.0
    return occupancy, unknown, target


def blocky_submaps(count: int, size: int = 32, seed: int = 0) -> SubmapBatch:
    """`count` sub-maps of side `size` (even, >= 16), deterministic for a seed."""
    if size < 16 or size % 2:
        raise ValueError(f"size must be even and >= 16 (got {size})")
    rng = np.random.default_rng(seed)
    parts = [_one_submap(size, rng) for _ in range(count)]
    occupancy, unknown, target = (np.stack(arrays) for arrays in zip(*parts))
    origins = np.zeros((count, 3))
    origins[:, 0] = np.arange(count) * size * 0.05
    return make_batch(occupancy, unknown, target, np.arange(count, dtype=np.int64) + seed * 1000, origins)


def write_synthetic_dataset(folder: Path | str, counts: dict[str, int], size: int = 32, seed: int = 0,
                            per_shard: int = 4) -> str:
    """A tiny training-data folder in the real format (one room per sub-map); returns the manifest's SHA-256."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    splits: dict[str, list[str]] = {}
    rooms: dict[str, list[int]] = {}
    shard_index = 0
    for split_index, split in enumerate(SPLITS):
        count = counts.get(split, 0)
        batch = blocky_submaps(count, size, seed=seed * 10 + split_index) if count else None
        splits[split], rooms[split] = [], []
        for start in range(0, count, per_shard):
            part = batch.take(slice(start, start + per_shard))
            name = shard_name(shard_index)
            write_shard(folder / name, part)
            splits[split].append(name)
            rooms[split] += [int(s) for s in part.room_seed]
            shard_index += 1
    return write_manifest(folder, size, 0.05, splits, rooms, {s: counts.get(s, 0) for s in SPLITS},
                          {"command": "synthetic.write_synthetic_dataset", "seed": seed})
