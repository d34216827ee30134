"""`sim:SEED` as a source scheme of scfusion_ti.sensor.registry: the simulator's recording of
procedural room SEED (recorded once and cached as a ScanNet export, read by the ScanNet reader).

The sensor layer knows nothing of the simulator; the simulator registers itself with `register()`,
which the command line (runners/cli.py) and anyone using `sim:` from Python call once.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions, SequenceReader
from scfusion_ti.sensor.registry import register_scheme
from scfusion_ti.sensor.scannet import ScanNetReader
from sim_sensor.recording_spec import RecordingSpec, check_scan_path
from sim_sensor.sensors import DEFAULT_SENSOR, sensor_model

SIM_SCHEME = "sim"
SIM_PREFIX = SIM_SCHEME + ":"
SIM_DEFAULT_FRAMES = 900  # 30 s at 30 Hz


def sim_seed(source: str | Path) -> int | None:
    """The seed of a `sim:SEED` source, None for anything else, a UserError for a malformed one."""
    if not isinstance(source, str) or not source.startswith(SIM_PREFIX):
        return None
    text = source[len(SIM_PREFIX):]
    if not text.isdigit():
        raise UserError(f"{source}: expected sim:SEED with a non-negative integer seed")
    return int(text)


def open_sim(source: str, options: ReaderOptions, *, frames: int | None = SIM_DEFAULT_FRAMES,
             noise: bool = True, sensor: str = DEFAULT_SENSOR, speed: float = 1.0,
             path: str = "walk") -> SequenceReader:
    """The reader of `sim:SEED`. frames, noise: the trajectory length (None: a full scan) and the
    depth noise of the recording (not --frames, which selects from it); sensor: the depth sensor
    model (sim_sensor.sensors.SENSORS) at its default resolution; speed: the camera that many times
    faster along the same path (trajectory.sped_up); path: the scan path (recording_spec.SCAN_PATHS).
    Only the frames that options.every selects are rendered."""
    seed = sim_seed(source)
    assert seed is not None, "open_sim is called for sim: sources only"
    try:
        sensor_model(sensor)  # an unknown name fails here, before the renderer loads
        check_scan_path(path)
    except UserError as error:
        raise UserError(f"{source}: {error}") from None
    from sim_sensor.cache import recording_for  # deferred: it loads the renderer (pyrender), only when asked for

    spec = RecordingSpec(seed, frames, noise, every=options.every, sensor=sensor, speed=speed, path=path)
    folder = recording_for(spec)
    return ScanNetReader(Path(folder), dataclasses.replace(options, every=1))


def register() -> None:
    """Make `sim:SEED` a source of scfusion_ti.sensor.registry.open_source (idempotent)."""
    register_scheme(SIM_SCHEME, open_sim)
