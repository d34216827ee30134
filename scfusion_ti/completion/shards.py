"""The completion training-data format (docs/FORMATS.md): `manifest.json` plus compressed shards
`shard_NNNNN.npz`, each holding N sub-maps. This module is the one place that knows the format:
the data generator writes through `write_shard` / `write_manifest`, training and evaluation read
through `read_manifest` / `read_shard` / `iter_split` / `load_split`.

No torch here, so data-generation workers stay light.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.labels import NUM_CLASSES

FORMAT = "scfusion-submaps"
VERSION = 1
SPLITS: tuple[str, ...] = ("train", "val", "test")  # every manifest has them
HELDOUT_SPLIT = "heldout"  # optional: rooms of a generator family that training never sees
OPTIONAL_SPLITS: tuple[str, ...] = (HELDOUT_SPLIT,)
MANIFEST_NAME = "manifest.json"
_ARRAY_DTYPES = {
    "occupancy": np.float16,
    "unknown": np.uint8,
    "target": np.uint8,
    "room_seed": np.int64,
    "origin": np.float64,
}


@dataclass(frozen=True)
class SubmapBatch:
    """N sub-maps of shape (N, X, Y, Z), indexed [x, y, z] in the map frame (y up)."""

    occupancy: np.ndarray  # float16, clamp(2p - 1, -1, 1), 0 where unknown
    unknown: np.ndarray  # uint8, 1 where depth weight < 2
    target: np.ndarray  # uint8 labels
    room_seed: np.ndarray  # int64 (N,)
    origin: np.ndarray  # float64 (N, 3), map-frame min corner

    def __len__(self) -> int:
        return int(self.target.shape[0])

    def network_input(self, index: int) -> np.ndarray:
        """(2, X, Y, Z) float32: the occupancy channel and the unknown mask of one sub-map."""
        return np.stack((self.occupancy[index].astype(np.float32), self.unknown[index].astype(np.float32)))

    def take(self, indices: Sequence[int] | np.ndarray | slice) -> "SubmapBatch":
        return SubmapBatch(*(getattr(self, key)[indices] for key in _ARRAY_DTYPES))


def make_batch(occupancy: np.ndarray, unknown: np.ndarray, target: np.ndarray,
               room_seed: np.ndarray | Sequence[int], origin: np.ndarray) -> SubmapBatch:
    """Check the arrays against the format's contract and convert them to its dtypes."""
    occupancy = np.asarray(occupancy)
    unknown = np.asarray(unknown)
    target = np.asarray(target)
    room_seed = np.asarray(room_seed)
    origin = np.asarray(origin, dtype=np.float64)
    if occupancy.ndim != 4:
        raise ValueError(f"occupancy must be (N, X, Y, Z), got shape {occupancy.shape}")
    count = occupancy.shape[0]
    for name, array in (("unknown", unknown), ("target", target)):
        if array.shape != occupancy.shape:
            raise ValueError(f"{name} must have the occupancy's shape {occupancy.shape}, got {array.shape}")
    if room_seed.shape != (count,) or not np.issubdtype(room_seed.dtype, np.integer):
        raise ValueError(f"room_seed must be ({count},) integers, got {room_seed.shape} {room_seed.dtype}")
    if origin.shape != (count, 3):
        raise ValueError(f"origin must be ({count}, 3), got {origin.shape}")
    if not np.all(np.isfinite(occupancy)) or np.abs(occupancy).max(initial=0.0) > 1.0:
        raise ValueError("occupancy must be finite and within [-1, 1]")
    if not np.isin(unknown, (0, 1)).all():
        raise ValueError("unknown must hold only 0 and 1")
    if target.size and (target.min() < 0 or target.max() >= NUM_CLASSES):
        raise ValueError(f"target labels must be in [0, {NUM_CLASSES - 1}]")
    unknown_u8 = unknown.astype(np.uint8)
    occupancy_f16 = np.where(unknown_u8 == 1, 0.0, occupancy).astype(np.float16)
    return SubmapBatch(occupancy_f16, unknown_u8, target.astype(np.uint8), room_seed.astype(np.int64), origin)


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def write_shard(path: Path | str, batch: SubmapBatch) -> None:
    """Write one compressed shard (use `make_batch` to build the batch from raw arrays)."""
    arrays = {key: getattr(batch, key) for key in _ARRAY_DTYPES}
    for key, dtype in _ARRAY_DTYPES.items():
        if arrays[key].dtype != dtype:
            raise ValueError(f"{key} must be {np.dtype(dtype).name} (build the batch with make_batch)")
    np.savez_compressed(Path(path), **arrays)


def read_shard(path: Path | str, submap_size: int | None = None) -> SubmapBatch:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: shard not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [key for key in _ARRAY_DTYPES if key not in data.files]
            if missing:
                raise UserError(f"{path}: not a sub-map shard (missing {', '.join(missing)})")
            arrays = {key: data[key] for key in _ARRAY_DTYPES}
    except UserError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise UserError(f"{path}: unreadable shard ({type(error).__name__}: {error})") from None
    for key, dtype in _ARRAY_DTYPES.items():
        if arrays[key].dtype != dtype:
            raise UserError(f"{path}: '{key}' is {arrays[key].dtype}, expected {np.dtype(dtype).name}")
    shape = arrays["target"].shape
    count = shape[0] if shape else 0
    expected = {
        "occupancy": shape, "unknown": shape, "room_seed": (count,), "origin": (count, 3),
    }
    if len(shape) != 4 or any(arrays[key].shape != want for key, want in expected.items()):
        raise UserError(f"{path}: inconsistent array shapes ({', '.join(f'{k} {arrays[k].shape}' for k in arrays)})")
    if submap_size is not None and shape[1:] != (submap_size,) * 3:
        raise UserError(f"{path}: sub-maps are {shape[1:]}, the manifest says {submap_size}^3")
    return SubmapBatch(**arrays)


@dataclass(frozen=True)
class Manifest:
    folder: Path
    submap_size: int
    voxel_size: float
    splits: dict[str, list[str]]
    rooms: dict[str, list[int]]
    counts: dict[str, int]
    generator: dict[str, Any]
    sha256: str

    def shard_paths(self, split: str) -> list[Path]:
        if split not in self.splits:
            raise UserError(f"{self.folder / MANIFEST_NAME}: no split '{split}' (has {', '.join(self.splits)})")
        return [self.folder / name for name in self.splits[split]]


def manifest_bytes(submap_size: int, voxel_size: float, splits: Mapping[str, Sequence[str]],
                   rooms: Mapping[str, Sequence[int]], counts: Mapping[str, int],
                   generator: Mapping[str, Any]) -> bytes:
    """The manifest's exact bytes (their SHA-256 is the data's identity): fixed key order, indented.
    An optional split appears only where given, so manifests without one keep their bytes."""
    for split in SPLITS:
        if split not in splits or split not in rooms or split not in counts:
            raise ValueError(f"the manifest needs the '{split}' split in splits, rooms and counts")
    unknown = set(splits) - set(SPLITS) - set(OPTIONAL_SPLITS)
    if unknown:
        raise ValueError(f"unknown splits {sorted(unknown)} (expected {SPLITS + OPTIONAL_SPLITS})")
    names = SPLITS + tuple(split for split in OPTIONAL_SPLITS if split in splits)
    document = {
        "format": FORMAT,
        "version": VERSION,
        "submap_size": int(submap_size),
        "voxel_size": float(voxel_size),
        "splits": {split: [str(name) for name in splits[split]] for split in names},
        "rooms": {split: [int(seed) for seed in rooms[split]] for split in names},
        "counts": {split: int(counts[split]) for split in names},
        "generator": dict(generator),
    }
    return (json.dumps(document, indent=2) + "\n").encode()


def write_manifest(folder: Path | str, submap_size: int, voxel_size: float,
                   splits: Mapping[str, Sequence[str]], rooms: Mapping[str, Sequence[int]],
                   counts: Mapping[str, int], generator: Mapping[str, Any]) -> str:
    """Write `manifest.json`; returns its SHA-256. Splits are disjoint by room seed."""
    seen: dict[int, str] = {}
    for split in rooms:
        for seed in rooms[split]:
            if int(seed) in seen and seen[int(seed)] != split:
                raise ValueError(f"room {seed} is in both '{seen[int(seed)]}' and '{split}'")
            seen[int(seed)] = split
    data = manifest_bytes(submap_size, voxel_size, splits, rooms, counts, generator)
    (Path(folder) / MANIFEST_NAME).write_bytes(data)
    return hashlib.sha256(data).hexdigest()


def read_manifest(folder: Path | str) -> Manifest:
    folder = Path(folder)
    path = folder / MANIFEST_NAME
    if not folder.is_dir():
        raise UserError(f"{folder}: data folder not found")
    if not path.is_file():
        raise UserError(f"{path}: manifest not found (is this a `scfusion gen-data` folder?)")
    raw = path.read_bytes()
    try:
        document = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UserError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise UserError(f"{path}: not a '{FORMAT}' manifest")
    if document.get("version") != VERSION:
        raise UserError(f"{path}: format version {document.get('version')}, this code reads {VERSION}")
    try:
        splits = {str(k): [str(n) for n in v] for k, v in document["splits"].items()}
        rooms = {str(k): [int(s) for s in v] for k, v in document.get("rooms", {}).items()}
        counts = {str(k): int(v) for k, v in document.get("counts", {}).items()}
        submap_size = int(document["submap_size"])
        voxel_size = float(document["voxel_size"])
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise UserError(f"{path}: malformed manifest ({type(error).__name__}: {error})") from None
    if submap_size <= 0 or submap_size % 2:
        raise UserError(f"{path}: submap_size must be a positive even number (got {submap_size})")
    return Manifest(folder, submap_size, voxel_size, splits, rooms, counts,
                    dict(document.get("generator", {})), hashlib.sha256(raw).hexdigest())


def iter_split(manifest: Manifest, split: str) -> Iterator[SubmapBatch]:
    """The split's shards one at a time, so evaluation holds one shard in memory."""
    for path in manifest.shard_paths(split):
        yield read_shard(path, manifest.submap_size)


def load_split(manifest: Manifest, split: str, limit: int | None = None) -> SubmapBatch:
    """The whole split (or its first `limit` sub-maps) in memory: about 1 MB per 64^3 sub-map.

    Arrays are allocated once at the manifest's count and filled shard by shard, so the peak is the
    split plus one shard, not twice the split."""
    size = manifest.submap_size
    wanted = manifest.counts.get(split, 0) if limit is None else min(limit, manifest.counts.get(split, 0))
    arrays = {key: np.empty((wanted,) + _TRAILING_SHAPES[key](size), dtype) for key, dtype in _ARRAY_DTYPES.items()}
    filled = 0
    for batch in iter_split(manifest, split):
        if filled >= wanted:
            break
        take = min(len(batch), wanted - filled)
        for key in _ARRAY_DTYPES:
            arrays[key][filled:filled + take] = getattr(batch, key)[:take]
        filled += take
    if filled < wanted:
        raise UserError(f"{manifest.folder}: the {split} shards hold {filled} sub-maps, the manifest says {wanted}")
    return SubmapBatch(*(arrays[key] for key in _ARRAY_DTYPES))


_TRAILING_SHAPES = {
    "occupancy": lambda size: (size, size, size),
    "unknown": lambda size: (size, size, size),
    "target": lambda size: (size, size, size),
    "room_seed": lambda size: (),
    "origin": lambda size: (3,),
}
