"""Command-line text turned into library objects: the layered config of --config, --set and a
command's own flags, and the reader options of --up, --every, --frames, --intrinsics,
--trajectory and --depth-scale. No typer here: the command line defines the options and calls these, and so can
anything else that takes the same text."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from scfusion_ti.config import Config, load_config
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions


def resolve_config(config_file: Optional[Path], overrides: Optional[list[str]], *more: str) -> Config:
    """The defaults, then the file, then each --set, then the subcommand's own flags (`more`)."""
    return load_config(config_file, [*(overrides or []), *more])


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
        raise UserError(f"--intrinsics: expected four numbers fx,fy,cx,cy (got {text!r})")  # repr: one line
    return values  # type: ignore[return-value]


def reader_options(
    up: Optional[str],
    every: int,
    frames: Optional[int],
    intrinsics: Optional[str],
    trajectory: Optional[Path],
    depth_scale: Optional[float] = None,
    start_after: Optional[int] = None,
    format_name: Optional[str] = None,
    colour: bool = False,
    poses: bool = True,
    topics: Optional[dict[str, Optional[str]]] = None,
) -> ReaderOptions:
    """The ReaderOptions of the --up, --every, --frames, --intrinsics, --trajectory, --depth-scale and
    --format flags; start_after: the last frame of the run --resume continues (only later frames are read);
    colour: read the RGB images too (output.colour = rgb); poses: False for the odometry stage (frames
    without recorded poses are read too); topics: a rosbag's --depth-topic, --camera-info-topic and
    --pose-topic as ReaderOptions' depth_topic, camera_info_topic, pose_topic (None: detected)."""
    return ReaderOptions(
        up=up, every=every, frames=frames, intrinsics=parse_intrinsics(intrinsics), trajectory=trajectory,
        depth_scale=depth_scale, start_after=start_after, format=format_name, colour=colour, poses=poses,
        **{name: value for name, value in (topics or {}).items() if value is not None},
    )


ODOMETRY_CHOICES = ("none", "depth-icp", "kiss-icp")


def odometry_overrides(name: Optional[str]) -> list[str]:
    """--odometry NAME as the config assignment it stands for (none given: none), or a one-line
    UserError for an unknown name."""
    if name is None:
        return []
    if name not in ODOMETRY_CHOICES:
        raise UserError(f"--odometry: unknown method {name!r} (known: {', '.join(ODOMETRY_CHOICES)})")
    return [f"odometry.method={name}"]
