"""`scfusion profile --find-max-rate --sweep AXIS=V1,V2,...`: the highest sustainable rates as one
setting varies while the others stay at their defaults, as a table and a plot (rate held vs setting).

Axes: sensor (sim: sources; the simulator's sensor models, at each one's own resolution unless --size
is given), size (WIDTHxHEIGHT), voxel (metres), speed (the camera k times faster: a sim: source renders
the same walk k times faster at 30 Hz, any k > 0; a recording plays every k-th frame at the same rate,
k whole), threads (the completion worker's torch threads)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import UserError
from scfusion_ti.limits import MAX_IMAGE_SIDE

SWEEP_AXES = ("sensor", "size", "voxel", "speed", "threads")


@dataclass(frozen=True)
class SweepAxis:
    name: str
    values: tuple[str, ...]


def parse_sweep(text: str) -> SweepAxis:
    """'AXIS=V1,V2,...' checked: a known axis, at least one value, each of the axis's kind."""
    name, equals, rest = text.partition("=")
    name = name.strip()
    if not equals or name not in SWEEP_AXES:
        raise UserError(f"--sweep: expected AXIS=V1,V2,... with AXIS one of {', '.join(SWEEP_AXES)} (got '{text}')")
    values = tuple(value.strip() for value in rest.split(",") if value.strip())
    if not values:
        raise UserError(f"--sweep {name}: no values given")
    for value in values:
        _check_value(name, value)
    return SweepAxis(name, values)


def _check_value(name: str, value: str) -> None:
    if name in ("voxel", "speed"):
        try:
            ok = math.isfinite(float(value)) and float(value) > 0
        except ValueError:
            ok = False
        if not ok:
            what = "a voxel size > 0 (metres)" if name == "voxel" else "a speed factor > 0"
            raise UserError(f"--sweep {name}: '{value}' is not {what}")
    elif name == "threads":
        if not value.isdigit() or int(value) < 1:
            raise UserError(f"--sweep {name}: '{value}' is not a whole number >= 1")
    elif name == "size":
        parse_size(value, "--sweep size")


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """WIDTHxHEIGHT as (width, height), both > 0; a UserError naming `option` otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(part.isdigit() and int(part) > 0 for part in parts):
        raise UserError(f"{option}: expected WIDTHxHEIGHT, e.g. 320x240 (got '{text}')")
    width, height = int(parts[0]), int(parts[1])
    if max(width, height) > MAX_IMAGE_SIDE:
        raise UserError(f"{option}: at most {MAX_IMAGE_SIDE} pixels a side (got '{text}')")
    return width, height


def write_sweep_plot(path: Path, entries: list[dict]) -> None:
    """One panel per swept axis: the front-end's and completion's highest sustainable rate (Hz) at
    each value; a rate not reached even at the search's lower limit is drawn at 0."""
    # matplotlib: slow to import, and its Agg backend is chosen only when a plot is drawn.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_names = list(dict.fromkeys(entry["axis"] for entry in entries))
    figure, panels = plt.subplots(1, len(axes_names), figsize=(4.2 * len(axes_names), 3.6), squeeze=False)
    for panel, axis in zip(panels[0], axes_names):
        rows = [entry for entry in entries if entry["axis"] == axis]
        positions = np.arange(len(rows))
        for offset, key, label, colour in ((-0.2, "front_end_max_hz", "front-end", "tab:blue"),
                                           (0.2, "completion_max_hz", "completion", "tab:green")):
            heights = [row[key] or 0.0 for row in rows]
            panel.bar(positions + offset, heights, width=0.38, label=label, color=colour)
        panel.set_xticks(positions, [str(row["value"]) for row in rows], rotation=20)
        panel.set_xlabel(axis)
        panel.set_ylabel("highest sustained rate (Hz)")
        panel.grid(axis="y", alpha=0.3)
    panels[0][0].legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
