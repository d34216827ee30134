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
from sim_sensor.recording_spec import RecordingSpec, check_scan_path
from sim_sensor.scene import GENERATORS
from sim_sensor.sensors import DEFAULT_SENSOR

log = logging.getLogger("scfusion")


def cache_root() -> Path:
    """`$SCFUSION_CACHE/sim`, or `~/.cache/scfusion_ti/sim`."""
    base = os.environ.get("SCFUSION_CACHE")
    return Path(base) / "sim" if base else Path.home() / ".cache" / "scfusion_ti" / "sim"


def recording_key(spec: RecordingSpec) -> str:
    """The cache folder's name of a recording (its image size the sensor's default where not
    given); v1 rooms walked and seen by the default sensor keep the names they had before v2 rooms,
    sensors, speeds and scan paths existed, so that caches stay valid."""
    if spec.width is None or spec.height is None:  # a size given is keyed as given
        spec = spec.resolved()
    length = "full" if spec.frames is None else f"{spec.frames}f"
    skip = "" if spec.every == 1 else f"_every{spec.every}"
    rooms = "" if spec.generator == "v1" else f"_{spec.generator}rooms"
    seen_by = "" if spec.sensor == DEFAULT_SENSOR else f"_{spec.sensor}"
    faster = "" if spec.speed == 1.0 else f"_speed{spec.speed:g}x"
    along = "" if spec.path == "walk" else f"_{spec.path}"
    return (f"v{SIMULATOR_VERSION}{rooms}{seen_by}_room{spec.seed}_{length}{skip}{faster}{along}"
            f"_{'noisy' if spec.noise else 'clean'}_{spec.width}x{spec.height}")


def recording_for(spec: RecordingSpec) -> Path:
    """The folder of the recording `spec` (a ScanNet export with ground truth), rendered on first
    use; a one-line UserError for a spec that cannot be recorded, before anything renders."""
    seed = spec.seed
    if spec.generator not in GENERATORS:
        raise UserError(f"sim:{seed}: unknown room generator {spec.generator!r} (choose from {', '.join(GENERATORS)})")
    try:
        check_scan_path(spec.path)
        spec = spec.resolved()
    except UserError as error:
        raise UserError(f"sim:{seed}: {error}") from None
    if spec.every < 1:
        raise UserError(f"sim:{seed}: --every must be at least 1 (got {spec.every})")
    if not (math.isfinite(spec.speed) and spec.speed > 0):
        raise UserError(f"sim:{seed}: the camera speed must be a factor > 0 (got {spec.speed:g})")
    if seed < 0:
        raise UserError(f"sim:{seed}: the room seed must be >= 0")
    if spec.frames is not None and spec.frames < 1:
        raise UserError(f"sim:{seed}: a recording needs at least one frame (got {spec.frames})")
    if spec.frames is not None and spec.frames > MAX_TRAJECTORY_FRAMES:
        raise UserError(f"sim:{seed}: a recording holds at most {MAX_TRAJECTORY_FRAMES:,} frames (got {spec.frames:,}; "
                        "--sim-frames or --frames sets it)")
    root = cache_root()
    final = root / recording_key(spec)
    if _complete(final):
        return final
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{root}: cannot create the simulator cache ({error.strerror}); set SCFUSION_CACHE") from None
    log.info("rendering sim:%d (%s rooms, %s) once into %s", seed, spec.generator, spec.sensor, final)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    try:
        record(spec, staging)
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
