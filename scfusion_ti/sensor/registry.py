"""Which reader opens a source: an explicit registry of folder formats, detected from the folder's
layout, and of source schemes (`NAME:SPEC`) that higher layers register, e.g. the simulator's
`sim:SEED` (sim_sensor.source.register): the sensor layer never imports them."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Callable

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions, SequenceReader
from scfusion_ti.sensor.redwood import RedwoodReader
from scfusion_ti.sensor.replica import ReplicaReader
from scfusion_ti.sensor.rosbag import ROSBAG_SUFFIXES, RosbagReader
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.sens import SENS_SUFFIX, SensReader
from scfusion_ti.sensor.seven_scenes import SevenScenesReader
from scfusion_ti.sensor.tum import TumReader

# Detection order matters: a ScanNet export has depth/ and pose/, which a Redwood folder lacks; a
# folder holding a .sens is "sens" only when no folder layout claims it (e.g. a ScanNet scan folder
# exported in place stays "scannet"). 7-Scenes (frame-NNNNNN.depth.png) and Replica (traj.txt and
# results/depthNNNNNN.png) share no file with the others, and refuse folders with depth/ or depth.txt.
READERS: dict[str, type[SequenceReader]] = {
    "scannet": ScanNetReader,
    "tum": TumReader,
    "redwood": RedwoodReader,
    "7scenes": SevenScenesReader,
    "replica": ReplicaReader,
    "sens": SensReader,
    "rosbag": RosbagReader,  # a .bag, .db3 or .mcap file, or a ROS 2 bag folder (metadata.yaml): no other claims those
}

# scheme name -> opener(source, options, **scheme_options); filled by register_scheme.
SchemeOpener = Callable[..., SequenceReader]
SCHEMES: dict[str, SchemeOpener] = {}
_SCHEME_NAME = r"[a-z][a-z0-9_]*"
_SCHEME_PATTERN = re.compile(rf"^({_SCHEME_NAME}):")

log = logging.getLogger("scfusion")


def register_scheme(name: str, opener: SchemeOpener) -> None:
    """Let open_source hand `NAME:...` sources to `opener` (registering the same opener again is a no-op)."""
    if not re.fullmatch(_SCHEME_NAME, name):
        raise ValueError(f"a scheme name is lower-case letters, digits and _ (got {name!r})")
    if SCHEMES.get(name, opener) is not opener:
        raise ValueError(f"source scheme '{name}:' is already registered to another opener")
    SCHEMES[name] = opener


def source_scheme(source: str | Path) -> str | None:
    """The scheme of a `NAME:...` source string, None for a path."""
    match = _SCHEME_PATTERN.match(source) if isinstance(source, str) else None
    return match.group(1) if match else None


def detect_format(root: Path, options: ReaderOptions) -> str:
    """The registry key of the folder's format, or a UserError naming the folder."""
    if not root.exists():
        is_file = root.suffix.lower() in (SENS_SUFFIX, *ROSBAG_SUFFIXES)
        raise UserError(f"{root}: {'file' if is_file else 'folder'} not found")
    for name, reader in READERS.items():
        if not root.is_dir() and not reader.accepts_file:
            continue
        if reader.detect(root, options):
            return name
    if not root.is_dir():
        raise UserError(f"{root}: not a folder (a sequence is a folder, a ScanNet .sens file, a rosbag "
                        "(.bag, .db3, .mcap), or sim:SEED)")
    raise UserError(
        f"{root}: unknown sequence layout (expected a ScanNet export with depth/ and pose/, "
        "a TUM folder with depth.txt, a Redwood folder with depth/ and a .log, a 7-Scenes sequence with "
        "frame-NNNNNN.depth.png, a Replica scene with traj.txt and results/, a ROS 2 bag folder, or a folder holding a .sens)"
    )


def forced_format(root: Path, name: str) -> str:
    """--format NAME: the registry key itself, checked (a UserError names the known ones)."""
    if name not in READERS:
        raise UserError(f"--format: unknown format '{name}' (known: {', '.join(READERS)})")
    if not root.exists():
        raise UserError(f"{root}: not found")
    if not root.is_dir() and not READERS[name].accepts_file:
        raise UserError(f"{root}: not a folder (the {name} format is a folder)")
    return name


def open_source(
    source: str | Path,
    options: ReaderOptions = ReaderOptions(),
    **scheme_options: object,
) -> SequenceReader:
    """A reader for a recorded folder (format detected) or for a registered scheme's source, e.g.
    `sim:SEED` once sim_sensor.source.register() ran. scheme_options go to the scheme's opener
    (for sim: frames, noise; see sim_sensor.source.open_sim); a folder takes none."""
    scheme = source_scheme(source)
    if scheme in SCHEMES:
        return SCHEMES[scheme](source, options, **scheme_options)
    root = Path(source)
    if scheme is not None and not root.exists():
        known = ", ".join(f"{name}:" for name in SCHEMES) or "none registered"
        raise UserError(f"{source}: unknown source scheme '{scheme}:' and no such folder (schemes: {known})")
    name = forced_format(root, options.format) if options.format is not None else detect_format(root, options)
    if options.trajectory is not None and name != "redwood":
        log.warning("--trajectory applies to Redwood folders only; ignored for this %s folder", name)
    return READERS[name](root, options)
