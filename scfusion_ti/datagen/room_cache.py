"""The finished rooms of a generation that has not written its shards yet (`scfusion gen-data`
resumes from them): one `room_<seed>.npz` per room, written by the driver as each room comes back,
beside `settings.json`, what the rooms were made with. Removed once the manifest is written.

Rooms are kept whole (arrays and their record), so a resumed generation writes the same shards and
manifest, byte for byte, as an uninterrupted one: shards are cut from the cache in seed order.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from scfusion_ti import __version__
from scfusion_ti.completion.shards import SubmapBatch
from scfusion_ti.config import Config, config_to_dict
from scfusion_ti.datagen.room import RoomSettings, RoomSubmaps
from scfusion_ti.errors import UserError
from scfusion_ti.mapping.export import write_npz
from scfusion_ti.text import printable
from sim_sensor.record import SIMULATOR_VERSION

ROOM_CACHE = "room_cache"
SETTINGS_NAME = "settings.json"
_BATCH_KEYS = ("occupancy", "unknown", "target", "room_seed", "origin")


def room_identity(config: Config, settings: RoomSettings) -> dict[str, Any]:
    """Everything a room's sub-maps depend on besides its seed (the split fractions do not: the
    driver applies them when it writes the shards)."""
    return {"scfusion_version": __version__, "simulator_version": SIMULATOR_VERSION,
            "room_settings": asdict(settings), "config": config_to_dict(config)}


class RoomCache:
    """The room cache of a data folder, for rooms made with `identity` (room_identity)."""

    def __init__(self, data_folder: Path, identity: dict[str, Any]) -> None:
        self.folder = Path(data_folder) / ROOM_CACHE
        self.identity = identity

    def check(self) -> None:
        """A UserError if the cache there holds rooms made another way."""
        settings = self.folder / SETTINGS_NAME
        if settings.is_file() and json.loads(settings.read_text()) != json.loads(json.dumps(self.identity)):
            raise UserError(f"{printable(self.folder.parent)}: holds the rooms of an unfinished generation with "
                            "other settings; rerun that command to finish it, or pass --overwrite to start again")

    def has(self, seed: int) -> bool:
        return self._path(seed).is_file()

    def save(self, room: RoomSubmaps) -> None:
        """Keep one finished room (renamed into place when complete: an interruption leaves none half
        written); the first one creates the cache, so a generation that failed before any room leaves none."""
        settings = self.folder / SETTINGS_NAME
        if not settings.is_file():
            self.folder.mkdir(parents=True, exist_ok=True)
            _write_atomically(settings, (json.dumps(self.identity, indent=2, sort_keys=True) + "\n").encode())
        record = {"fused_frames": room.fused_frames, "candidates": room.candidates, "examined": room.examined,
                  "seconds": room.seconds, "failure": room.failure}
        arrays = {key: getattr(room.batch, key) for key in _BATCH_KEYS}
        path = self._path(room.seed)
        partial = path.with_name(f".{path.name}.partial")
        write_npz(partial, {"anchors": room.anchors, "record": np.array(json.dumps(record)), **arrays})
        os.replace(partial, path)

    def load(self, seed: int) -> RoomSubmaps:
        path = self._path(seed)
        try:
            with np.load(path, allow_pickle=False) as data:
                batch = SubmapBatch(*(data[key] for key in _BATCH_KEYS))
                anchors, record = data["anchors"], json.loads(str(data["record"]))
        except (OSError, ValueError, KeyError) as error:
            raise UserError(f"{printable(path)}: unreadable cached room ({error}); "
                            "pass --overwrite to start again") from None
        return RoomSubmaps(seed, batch, anchors, record["fused_frames"], record["candidates"], record["examined"],
                           record["seconds"], record["failure"])

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)

    def _path(self, seed: int) -> Path:
        return self.folder / f"room_{int(seed)}.npz"


def cached_rooms(data_folder: Path) -> int:
    """How many finished rooms the data folder's room cache holds (0: none, or no cache)."""
    return len(list((Path(data_folder) / ROOM_CACHE).glob("room_*.npz")))


def _write_atomically(path: Path, data: bytes) -> None:
    partial = path.with_name(f".{path.name}.partial")
    partial.write_bytes(data)
    os.replace(partial, path)
