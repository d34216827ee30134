"""Simulated recordings rendered once and kept: `sim:SEED` sources read from here.

A recording is rendered into a temporary folder beside its final place and renamed into
place only when complete, so an interrupted render never leaves a half recording behind.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import tempfile
from pathlib import Path

from scfusion_ti.errors import UserError
from scfusion_ti.limits import MAX_TRAJECTORY_FRAMES
from sim_sensor.record import SIMULATOR_VERSION, record
from sim_sensor.scene import GENERATORS
from sim_sensor.sensors import DEFAULT_SENSOR, sensor_model
from sim_sensor.source import check_scan_path

log = logging.getLogger("scfusion")


def cache_root() -> Path:
    """`$SCFUSION_CACHE/sim`, or `~/.cache/scfusion_ti/sim`."""
    base = os.environ.get("SCFUSION_CACHE")
    return Path(base) / "sim" if base else Path.home() / ".cache" / "scfusion_ti" / "sim"


def recording_key(
    seed: int,
    frames: int | None,
    noise: bool,
    width: int,
    height: int,
    every: int = 1,
    generator: str = "v1",
    sensor: str = DEFAULT_SENSOR,
    speed: float = 1.0,
    path: str = "walk",
) -> str:
    """The cache folder's name; v1 rooms walked and seen by the default sensor keep the names they
    had before v2 rooms, sensors, speeds and scan paths existed, so that caches stay valid."""
    length = "full" if frames is None else f"{frames}f"
    skip = "" if every == 1 else f"_every{every}"
    rooms = "" if generator == "v1" else f"_{generator}rooms"
    seen_by = "" if sensor == DEFAULT_SENSOR else f"_{sensor}"
    faster = "" if speed == 1.0 else f"_speed{speed:g}x"
    along = "" if path == "walk" else f"_{path}"
    return (f"v{SIMULATOR_VERSION}{rooms}{seen_by}_room{seed}_{length}{skip}{faster}{along}"
            f"_{'noisy' if noise else 'clean'}_{width}x{height}")


def recording_for(
    seed: int,
    frames: int | None = 900,
    noise: bool = True,
    width: int | None = None,
    height: int | None = None,
    every: int = 1,
    generator: str = "v1",
    sensor: str = DEFAULT_SENSOR,
    speed: float = 1.0,
    path: str = "walk",
) -> Path:
    """The folder of room `seed`'s recording (a ScanNet export with ground truth), rendered on first use.

    frames: trajectory length at 30 Hz (None: a full scan of about two rounds of the room).
    width, height: the depth image (each not given: the sensor's default resolution).
    every: render only one frame in `every` (the skip-frame protocol renders 1 in 200, not all).
    generator: the room generator, v1 (the benchmark's rooms) or v2.
    sensor: the depth sensor model (sim_sensor.sensors.SENSORS; kinect_v1 by default).
    speed: the camera that many times faster along the same path (still 30 Hz; > 0).
    path: the scan path, walk (the hand-held walk) or spin (a standing spin); source.SCAN_PATHS.
    """
    if generator not in GENERATORS:
        raise UserError(f"sim:{seed}: unknown room generator {generator!r} (choose from {', '.join(GENERATORS)})")
    try:
        check_scan_path(path)
        width, height = sensor_model(sensor).resolution(width, height)
    except UserError as error:
        raise UserError(f"sim:{seed}: {error}") from None
    if every < 1:
        raise UserError(f"sim:{seed}: --every must be at least 1 (got {every})")
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"sim:{seed}: the camera speed must be a factor > 0 (got {speed:g})")
    if seed < 0:
        raise UserError(f"sim:{seed}: the room seed must be >= 0")
    if frames is not None and frames < 1:
        raise UserError(f"sim:{seed}: a recording needs at least one frame (got {frames})")
    if frames is not None and frames > MAX_TRAJECTORY_FRAMES:
        raise UserError(f"sim:{seed}: a recording holds at most {MAX_TRAJECTORY_FRAMES:,} frames (got {frames:,}; "
                        "--sim-frames or --frames sets it)")
    root = cache_root()
    final = root / recording_key(seed, frames, noise, width, height, every, generator, sensor, speed, path)
    if _complete(final):
        return final
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{root}: cannot create the simulator cache ({error.strerror}); set SCFUSION_CACHE") from None
    log.info("rendering sim:%d (%s rooms, %s) once into %s", seed, generator, sensor, final)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    along = {} if path == "walk" else {"path": path}  # a walk is recorded exactly as before paths existed
    try:
        record(seed, staging, frames=frames, noise=noise, width=width, height=height, every=every, generator=generator,
               sensor=sensor, speed=speed, **along)
        _move_into_place(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def _complete(folder: Path) -> bool:
    # room.json is written last.
    return (folder / "room.json").is_file()


def _move_into_place(staging: Path, final: Path) -> None:
    if final.exists() and not _complete(final):  # left by hand, or by an older layout
        shutil.rmtree(final, ignore_errors=True)
    try:
        os.rename(staging, final)
    except OSError:
        if not _complete(final):  # not another process finishing first: a real failure
            raise
