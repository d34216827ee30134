"""Options shared by several subcommands."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from scfusion_ti.config import Config, load_config
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions

ConfigFile = typer.Option(None, "--config", help="YAML config file (see `scfusion config dump`).")
SetOverrides = typer.Option(
    None, "--set", help="Override one value, e.g. --set submap.tau_t=60 (repeatable)."
)


def resolve_config(config_file: Optional[Path], overrides: Optional[list[str]], *more: str) -> Config:
    """The defaults, then the file, then each --set, then the subcommand's own flags (`more`)."""
    return load_config(config_file, [*(overrides or []), *more])


# --- reading a recorded sequence (inspect, run) -----------------------------------------------
UpAxis = typer.Option(
    None,
    "--up",
    help="World up axis: x, y, z, -x, -y, -z or auto (minus the first camera's y axis, snapped). "
    "Default: z for ScanNet and sim:, auto for TUM and Redwood.",
)
Every = typer.Option(1, "--every", help="Use every K-th frame.")
Frames = typer.Option(None, "--frames", help="Use at most N frames (after --every).")
Intrinsics = typer.Option(
    None, "--intrinsics", help="Depth intrinsics 'fx,fy,cx,cy', overriding the format's (e.g. 525,525,319.5,239.5)."
)
Trajectory = typer.Option(
    None, "--trajectory", help="Redwood: the .log to use (default trajectory.log, else the only .log)."
)


def parse_intrinsics(text: Optional[str]) -> Optional[tuple[float, float, float, float]]:
    """'fx,fy,cx,cy' as four floats; None stays None."""
    if text is None:
        return None
    fields = [field.strip() for field in text.split(",")]
    try:
        values = tuple(float(field) for field in fields)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise UserError(f"--intrinsics: expected four numbers fx,fy,cx,cy (got '{text}')")
    return values  # type: ignore[return-value]


def reader_options(
    up: Optional[str],
    every: int,
    frames: Optional[int],
    intrinsics: Optional[str],
    trajectory: Optional[Path],
) -> ReaderOptions:
    """The ReaderOptions of the --up, --every, --frames, --intrinsics and --trajectory flags."""
    return ReaderOptions(
        up=up, every=every, frames=frames, intrinsics=parse_intrinsics(intrinsics), trajectory=trajectory
    )
