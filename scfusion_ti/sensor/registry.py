"""Which reader opens a source: an explicit registry of formats, detected from the folder's layout."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions, SequenceReader
from scfusion_ti.sensor.redwood import RedwoodReader
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.tum import TumReader

# Detection order matters: a ScanNet export has depth/ and pose/, which a Redwood folder lacks.
READERS: dict[str, type[SequenceReader]] = {
    "scannet": ScanNetReader,
    "tum": TumReader,
    "redwood": RedwoodReader,
}

log = logging.getLogger("scfusion")

SIM_PREFIX = "sim:"
SIM_DEFAULT_FRAMES = 900


def detect_format(root: Path, options: ReaderOptions) -> str:
    """The registry key of the folder's format, or a UserError naming the folder."""
    if not root.exists():
        raise UserError(f"{root}: folder not found")
    if not root.is_dir():
        raise UserError(f"{root}: not a folder (a sequence is a folder, or sim:SEED)")
    for name, reader in READERS.items():
        if reader.detect(root, options):
            return name
    raise UserError(
        f"{root}: unknown sequence layout (expected a ScanNet export with depth/ and pose/, "
        "a TUM folder with depth.txt, or a Redwood folder with depth/ and a .log)"
    )


def sim_seed(source: str) -> int | None:
    """The seed of a `sim:SEED` source, None for a path, a UserError for a malformed one."""
    if not source.startswith(SIM_PREFIX):
        return None
    text = source[len(SIM_PREFIX) :]
    if not text.isdigit():
        raise UserError(f"{source}: expected sim:SEED with a non-negative integer seed")
    return int(text)


def open_source(
    source: str | Path,
    options: ReaderOptions = ReaderOptions(),
    *,
    frames: int | None = SIM_DEFAULT_FRAMES,
    noise: bool = True,
) -> SequenceReader:
    """A reader for a recorded folder (format detected) or for `sim:SEED`, the simulator's recording
    of procedural room SEED (recorded once and cached; a ScanNet export).

    frames, noise: the trajectory length (None: a full scan) and depth noise of a sim recording (not
    --frames, which selects from it). A sim recording renders only the frames that --every selects.
    """
    seed = sim_seed(source) if isinstance(source, str) else None
    if seed is not None:
        from sim_sensor.cache import recording_for  # the simulator (pyrender) loads only when asked for

        folder = recording_for(seed, frames, noise, every=options.every)
        return ScanNetReader(Path(folder), dataclasses.replace(options, every=1))
    root = Path(source)
    name = detect_format(root, options)
    if options.trajectory is not None and name != "redwood":
        log.warning("--trajectory applies to Redwood folders only; ignored for this %s folder", name)
    return READERS[name](root, options)
