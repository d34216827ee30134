"""`scfusion inspect SOURCE`: what a recorded sequence holds, read the way `scfusion run` reads it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from runners.options import ReaderFlags, with_reader_options
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.odometry import odometry_stage
from scfusion_ti.sensor.registry import open_source
from scfusion_ti.text import printable


@dataclass
class DepthStats:
    """Valid-depth range and hole fraction over the frames read."""

    frames: int = 0
    pixels: int = 0
    holes: int = 0
    depth_min: float = float("inf")
    depth_max: float = float("-inf")

    def add(self, frame: Frame) -> None:
        valid = np.isfinite(frame.depth) & (frame.depth > 0)
        self.frames += 1
        self.pixels += frame.depth.size
        self.holes += int(frame.depth.size - np.count_nonzero(valid))
        if valid.any():
            self.depth_min = min(self.depth_min, float(frame.depth[valid].min()))
            self.depth_max = max(self.depth_max, float(frame.depth[valid].max()))

    @property
    def hole_fraction(self) -> float:
        return self.holes / self.pixels if self.pixels else 0.0


def depth_stats(frames: Iterable[Frame]) -> DepthStats:
    stats = DepthStats()
    for frame in frames:
        stats.add(frame)
    return stats


def _up_axis_note(reader: SequenceReader) -> str:
    if reader.options.up not in (None, "auto"):
        return "--up"
    if (reader.options.up or reader.default_up) == "auto":
        return "auto: minus the first valid camera's y axis, snapped to a world axis"
    return f"{reader.format_name} default"


def _matrix_text(matrix: np.ndarray) -> str:
    return "\n".join("[" + " ".join(f"{value + 0.0:5.1f}" for value in row) + "]" for row in matrix)  # no -0.0


def colour_text(reader: SequenceReader) -> str:
    """Whether the sequence has colour a run could use, cheaply: the format's layout, and the size of
    the first readable colour image (one image decoded)."""
    if reader.colour_registered is None:
        return "none (the format has no colour images)"
    if not reader.colour_registered:
        return f"not registered to depth ({reader.format_name}: {reader.colour_source}): not used"
    problem = reader.colour_unavailable()
    if problem is not None:
        return f"none ({printable(problem.path)}: {problem.detail})"
    size = reader.colour_image_size()
    shown = f"{size[0]}x{size[1]}" if size else "no readable image among the first frames"
    return f"registered RGB ({reader.colour_source}, {shown}, {reader.colour_camera_source})"


def summary_table(source: str, reader: SequenceReader, stats: DepthStats) -> Table:
    (fx, _, cx), (_, fy, cy) = reader.intrinsics[:2]
    size = reader.image_size()
    floor = reader.floor_height
    table = Table(title=f"scfusion inspect {source}", show_header=False, title_justify="left")
    table.add_column("what", style="bold")
    table.add_column("value")
    table.add_row("source", printable(reader.root))
    table.add_row("format", f"{reader.format_name} ({'--format' if reader.options.format else 'detected'})")
    table.add_row(
        "frames",
        f"{reader.total_entries} listed, {len(reader)} selected, {stats.frames} usable, {reader.skipped.total} skipped",
    )
    table.add_row("poses", str(reader.pose_source))
    topic_types = getattr(reader, "topic_types", None)  # a rosbag: its topics, the ones read marked
    if topic_types is not None:
        chosen = reader.topics()
        read = {chosen.depth: "depth", chosen.camera_info: "intrinsics", chosen.pose: "poses"}
        if chosen.pose == "tf":
            read.update({"/tf": "poses", "/tf_static": "poses"})
        table.add_row("topics", "\n".join(f"{name}  {kind}" + (f"  <- {read[name]}" if name in read else "")
                                          for name, kind in topic_types().items()))
    table.add_row("intrinsics", f"fx {fx:g}  fy {fy:g}  cx {cx:g}  cy {cy:g}  ({reader.intrinsics_source})")
    table.add_row("image size", f"{size[0]} x {size[1]}" if size else "unknown")
    table.add_row("colour", colour_text(reader))
    table.add_row("depth scale", f"{reader.depth_scale:g} units per metre ({reader.depth_scale_source})")
    if stats.depth_max > 0:
        table.add_row("depth range", f"{stats.depth_min:.3f} to {stats.depth_max:.3f} m (valid pixels)")
    else:
        table.add_row("depth range", "no valid depth")
    table.add_row("holes", f"{100 * stats.hole_fraction:.1f} % of the pixels read")
    if reader.depth_warning is not None:
        table.add_row("depth warning", reader.depth_warning)
    for reason, count in sorted(reader.skipped.reasons.items()):
        table.add_row("skipped", f"{count} {reason}")
    if not reader.skipped.reasons:
        table.add_row("skipped", "none")
    table.add_row("up axis", f"{reader.up_axis}  ({_up_axis_note(reader)})")
    table.add_row("world_to_map", _matrix_text(reader.world_to_map))
    table.add_row("floor height", f"{floor:g} m (map frame)" if floor is not None else "not given by the format (map.floor_height, else estimated)")
    return table


@with_reader_options
def inspect(
    source: str = typer.Argument(..., help="A recorded sequence (ScanNet export or .sens, TUM, Redwood, 7-Scenes, Replica), or sim:SEED."),
    reading: ReaderFlags = ReaderFlags(),  # --up ... --pose-topic (runners/options.py)
) -> None:
    """Summarise a recorded sequence: format, frames, intrinsics, depth, invalid frames, up axis.

    Reads every selected frame, as `scfusion run` would, and lists what it would skip and why.

    Examples:

      scfusion inspect ../shared/data/redwood_livingroom_5frames

      scfusion inspect ../shared/data/redwood_livingroom_5frames --trajectory odometry.log

      scfusion inspect scans/scene0000_00 --every 10 --frames 50

      scfusion inspect rgbd_dataset_freiburg1_xyz --up -y

      scfusion inspect recording.bag  (lists the bag's topics and the ones read)
    """
    settings = resolve_config(None, reading.odometry_overrides()).odometry
    reader = odometry_stage(open_source(source, reading.reader_options(poses=settings.method == "none")), settings)
    stats = depth_stats(reader)  # a UserError if no frame is usable
    Console(highlight=False, soft_wrap=True).print(summary_table(source, reader, stats))


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect)
