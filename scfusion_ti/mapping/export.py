"""The map as files: `map.npz` (docs/FORMATS.md) and the exact map state for save and load."""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.map_states import STATE_EMPTY, STATE_OCCUPIED, STATE_UNKNOWN
from scfusion_ti.mapping.block_data import FIELD_DTYPES, BlockData, ColourBlocks

MAP_NPZ_KEYS = (
    "state", "occupancy", "log_odds", "depth_weight", "observed", "label", "label_weight",
    "completion_stamp", "origin", "voxel_size", "world_to_map",
)
STATE_FORMAT = "scfusion-map-state"
STATE_VERSION = 1


@dataclass(frozen=True)
class MapLayout:
    """What places the voxels in the map frame; saved with the state."""

    origin: np.ndarray  # float64[3]
    voxel_size: float
    block_size: int
    grid_blocks: tuple[int, int, int]
    world_to_map: np.ndarray  # float64[4, 4]


def voxel_states(log_odds: np.ndarray, depth_weight: np.ndarray) -> np.ndarray:
    """uint8: 0 unknown (w == 0), 1 empty (L <= 0), 2 occupied (L > 0)."""
    state = np.where(log_odds > 0, STATE_OCCUPIED, STATE_EMPTY).astype(np.uint8)
    state[depth_weight == 0] = STATE_UNKNOWN
    return state


def occupancy_probability(log_odds: np.ndarray, depth_weight: np.ndarray) -> np.ndarray:
    """float32 p = 1 / (1 + 2^-L) (L in base 2), 0.5 where unknown."""
    probability = (1.0 / (1.0 + np.exp2(-log_odds.astype(np.float64)))).astype(np.float32)
    probability[depth_weight == 0] = 0.5
    return probability


def map_npz_arrays(
    data: BlockData, layout: MapLayout, observed_weight: float, colour: ColourBlocks | None = None
) -> dict[str, np.ndarray]:
    """The map.npz keys over the dense crop of the allocated blocks (plus `naive_label`), and
    `colour` (X, Y, Z, 3) uint8 with `colour_weight` where the map has a colour layer."""
    low_block, dense = data.dense()
    log_odds, depth_weight = dense["log_odds"], dense["depth_weight"]
    crop_origin = layout.origin + (low_block * layout.block_size) * layout.voxel_size
    arrays: dict[str, Any] = {  # arrays, and numpy scalars (voxel_size)
        "state": voxel_states(log_odds, depth_weight),
        "occupancy": occupancy_probability(log_odds, depth_weight),
        "log_odds": log_odds,
        "depth_weight": depth_weight.astype(np.float32),
        "observed": depth_weight >= observed_weight,
        "label": dense["label"],
        "label_weight": dense["label_weight"].astype(np.float32),
        "completion_stamp": dense["completion_stamp"],
        "naive_label": dense["naive_label"],
        "origin": np.asarray(crop_origin, dtype=np.float64),
        "voxel_size": np.float64(layout.voxel_size),
        "world_to_map": np.asarray(layout.world_to_map, dtype=np.float64),
    }
    if colour is not None and len(colour) and len(data):
        counts = np.array(log_odds.shape) // layout.block_size
        arrays["colour"], arrays["colour_weight"] = colour.dense(low_block, counts, layout.block_size)
    return arrays


def write_map_npz(path: Path | str, arrays: dict[str, np.ndarray]) -> None:
    write_npz(path, arrays, compress=True)


def write_npz(path: Path | str, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """What np.savez_compressed (or np.savez) writes, under exactly `path` (numpy would append ".npz"
    to a name without it), with the archive closed on every way out: numpy leaves it open when a
    write fails (a full disk), and its ZipFile.__del__ then prints "Exception ignored in ... seek of
    closed file" after the error has been reported."""
    with open(path, "wb") as stream:
        archive = zipfile.ZipFile(stream, mode="w", compression=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED,
                                  allowZip64=True)
        try:
            for key, value in arrays.items():
                with archive.open(f"{key}.npy", "w", force_zip64=True) as member:  # zip64 always, as numpy does
                    np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
        except BaseException:
            try:
                archive.close()  # its end record may fail to write as well: the first error is the one to report
            except Exception:  # noqa: BLE001
                pass
            archive.fp = None  # closed or not, nothing is left for __del__ to write
            raise
        archive.close()


def write_map_state(
    path: Path | str, data: BlockData, layout: MapLayout, frame_count: int, colour: ColourBlocks | None = None
) -> None:
    """Every field of every allocated block, bit for bit, with the layout, and the colour layer's
    blocks where there are any (keys `colour_blocks`, `colour_mean`, `colour_weight`; a file
    without them is a map without colour)."""
    arrays: dict[str, Any] = dict(
        format=np.array(STATE_FORMAT),
        version=np.int64(STATE_VERSION),
        origin=np.asarray(layout.origin, np.float64),
        voxel_size=np.float64(layout.voxel_size),
        block_size=np.int64(layout.block_size),
        grid_blocks=np.asarray(layout.grid_blocks, np.int64),
        world_to_map=np.asarray(layout.world_to_map, np.float64),
        frame_count=np.int64(frame_count),
        blocks=data.blocks,
        **{f"field_{name}": array for name, array in data.fields.items()},
    )
    if colour is not None and len(colour):
        arrays.update(colour_blocks=colour.blocks, colour_mean=colour.colour, colour_weight=colour.weight)
    write_map_npz(path, arrays)


def read_map_state(path: Path | str) -> tuple[BlockData, MapLayout, int, ColourBlocks | None]:
    """(blocks, layout, frame_count, colour layer or None) of a file written by write_map_state;
    UserError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: map state file not found")
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as error:
        raise UserError(f"{path}: not a readable map state ({error})") from None
    if str(arrays.get("format", "")) != STATE_FORMAT:
        raise UserError(f"{path}: not a scfusion map state (no '{STATE_FORMAT}' format key)")
    if int(arrays["version"]) != STATE_VERSION:
        raise UserError(f"{path}: map state version {int(arrays['version'])}, this program reads {STATE_VERSION}")
    missing = [f"field_{name}" for name in FIELD_DTYPES if f"field_{name}" not in arrays]
    if missing:
        raise UserError(f"{path}: map state lacks {', '.join(missing)}")
    colour = None
    try:
        data = BlockData(arrays["blocks"], {name: arrays[f"field_{name}"] for name in FIELD_DTYPES})
        if "colour_blocks" in arrays:
            colour = ColourBlocks(arrays["colour_blocks"], arrays["colour_mean"], arrays["colour_weight"])
    except (AssertionError, KeyError) as error:
        raise UserError(f"{path}: inconsistent map state ({error})") from None
    layout = MapLayout(
        origin=arrays["origin"],
        voxel_size=float(arrays["voxel_size"]),
        block_size=int(arrays["block_size"]),
        grid_blocks=tuple(int(n) for n in arrays["grid_blocks"]),  # type: ignore[arg-type]
        world_to_map=arrays["world_to_map"],
    )
    return data, layout, int(arrays["frame_count"]), colour
