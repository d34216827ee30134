"""The training-shard format: write/read round trip, the manifest's hash, and one-line errors."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.completion.shards import (
    MANIFEST_NAME,
    iter_split,
    load_split,
    make_batch,
    read_manifest,
    read_shard,
    shard_name,
    write_manifest,
    write_shard,
)
from scfusion_ti.completion.synthetic import blocky_submaps, write_synthetic_dataset
from scfusion_ti.errors import UserError


def _raw(rng: np.random.Generator, count: int = 3, size: int = 8):
    unknown = rng.integers(0, 2, size=(count, size, size, size))
    occupancy = np.where(unknown == 1, 0.0, rng.uniform(-1, 1, size=unknown.shape)).astype(np.float32)
    target = rng.integers(0, 12, size=unknown.shape)
    return occupancy, unknown, target, np.array([5, 5, 9])[:count], rng.normal(size=(count, 3))


def test_shard_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    occupancy, unknown, target, seeds, origin = _raw(rng)
    path = tmp_path / shard_name(0)
    write_shard(path, make_batch(occupancy, unknown, target, seeds, origin))
    back = read_shard(path, submap_size=8)
    assert back.occupancy.dtype == np.float16 and back.unknown.dtype == np.uint8 and back.target.dtype == np.uint8
    np.testing.assert_allclose(back.occupancy, occupancy, atol=1e-3)  # float16 storage
    np.testing.assert_array_equal(back.unknown, unknown)
    np.testing.assert_array_equal(back.target, target)
    np.testing.assert_array_equal(back.room_seed, seeds)
    np.testing.assert_array_equal(back.origin, origin)
    net_input = back.network_input(1)
    assert net_input.shape == (2, 8, 8, 8) and net_input.dtype == np.float32
    np.testing.assert_array_equal(net_input[1], unknown[1])


def test_make_batch_enforces_the_contract(rng: np.random.Generator) -> None:
    occupancy, unknown, target, seeds, origin = _raw(rng)
    with pytest.raises(ValueError, match="within"):
        make_batch(occupancy * 3 + 0.5, unknown, target, seeds, origin)
    with pytest.raises(ValueError, match="labels"):
        make_batch(occupancy, unknown, target + 12, seeds, origin)
    with pytest.raises(ValueError, match="shape"):
        make_batch(occupancy, unknown[:, :4], target, seeds, origin)
    with pytest.raises(ValueError, match="0 and 1"):
        make_batch(occupancy, unknown * 2, target, seeds, origin)
    # occupancy is 0 where unknown, whatever the caller passed
    batch = make_batch(np.full_like(occupancy, 0.5), unknown, target, seeds, origin)
    assert np.all(batch.occupancy[unknown == 1] == 0) and np.all(batch.occupancy[unknown == 0] == 0.5)


def test_manifest_round_trip_and_identity(tmp_path: Path) -> None:
    sha = write_synthetic_dataset(tmp_path, {"train": 5, "val": 1, "test": 2}, size=16, per_shard=2)
    assert sha == hashlib.sha256((tmp_path / MANIFEST_NAME).read_bytes()).hexdigest()
    manifest = read_manifest(tmp_path)
    assert manifest.sha256 == sha and manifest.submap_size == 16
    assert manifest.counts == {"train": 5, "val": 1, "test": 2}
    assert len(manifest.splits["train"]) == 3  # 2 + 2 + 1
    train = load_split(manifest, "train")
    assert len(train) == 5 and train.target.shape == (5, 16, 16, 16)
    assert sum(len(b) for b in iter_split(manifest, "test")) == 2
    assert len(load_split(manifest, "train", limit=3)) == 3
    expected = blocky_submaps(5, 16, seed=0)  # the generator's first split, seed 0 * 10 + 0
    np.testing.assert_array_equal(train.target, expected.target)
    assert not set(manifest.rooms["train"]) & set(manifest.rooms["test"])


def test_a_room_in_two_splits_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="room 3"):
        write_manifest(tmp_path, 64, 0.05, {"train": [], "val": [], "test": []},
                       {"train": [1, 3], "val": [], "test": [3]}, {"train": 0, "val": 0, "test": 0}, {})


def test_bad_folders_and_shards_are_one_line_user_errors(tmp_path: Path) -> None:
    def message(call) -> str:
        with pytest.raises(UserError) as caught:
            call()
        assert "\n" not in str(caught.value)
        return str(caught.value)

    assert "data folder not found" in message(lambda: read_manifest(tmp_path / "absent"))
    assert "manifest not found" in message(lambda: read_manifest(tmp_path))
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    assert "not valid JSON" in message(lambda: read_manifest(tmp_path))
    (tmp_path / MANIFEST_NAME).write_text(json.dumps({"format": "something-else"}))
    assert "not a 'scfusion-submaps' manifest" in message(lambda: read_manifest(tmp_path))

    write_synthetic_dataset(tmp_path / "data", {"train": 2, "val": 0, "test": 0}, size=16)
    shard = tmp_path / "data" / shard_name(0)
    good = read_shard(shard)
    np.savez_compressed(shard, occupancy=good.occupancy, unknown=good.unknown, target=good.target)
    text = message(lambda: read_shard(shard))
    assert str(shard) in text and "missing room_seed, origin" in text
    shard.write_bytes(b"garbage")
    assert "unreadable shard" in message(lambda: read_shard(shard))
    np.savez_compressed(shard, occupancy=good.occupancy.astype(np.float32), unknown=good.unknown,
                        target=good.target, room_seed=good.room_seed, origin=good.origin)
    assert "'occupancy' is float32" in message(lambda: read_shard(shard))
    write_shard(shard, good)
    assert "the manifest says 32^3" in message(lambda: read_shard(shard, submap_size=32))
    (tmp_path / "data" / shard_name(0)).unlink()
    assert "shard not found" in message(lambda: load_split(read_manifest(tmp_path / "data"), "train"))
