"""`scfusion speed blocks`: CPU time of candidate network blocks (forward at the inference batch,
forward + backward at the training batch) against the dense 3^3 convolution of the same size, measured
in the same run, as a markdown table (the timing itself: scfusion_ti/bench/blocks.py)."""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from scfusion_ti.bench.blocks import (
    BLOCKS,
    DEFAULT_CHANNELS,
    REFERENCE,
    blocks_to_time,
    check_settings,
    cpu_count,
    onednn_available,
    set_torch_threads,
    table_header,
    table_row,
    time_blocks,
)
from scfusion_ti.bench.scene import machine_description
from scfusion_ti.errors import UserError
from scfusion_ti.limits import MAX_SUBMAP_SIZE, check_threads
from scfusion_ti.text import printable

_SIZES = ", ".join(f"{size} ({channels} channels)" for size, channels in DEFAULT_CHANNELS.items())


def blocks(
    size: Optional[list[int]] = typer.Option(
        None, "--size", help=f"Output side S of every block (repeatable; even, >= 4). Default: {_SIZES}."
    ),
    channels: Optional[int] = typer.Option(
        None, "--channels", help="Channels C at every size (default: the network's count per size, as --size lists)."
    ),
    block: Optional[list[str]] = typer.Option(
        None, "--block", help=f"Block to time besides the reference {REFERENCE} (repeatable; default: all of "
        f"{', '.join(name for name in BLOCKS if name != REFERENCE)})."
    ),
    threads: int = typer.Option(2, "--threads", help="torch intra-op threads."),
    batch: int = typer.Option(1, "--batch", help="Inference batch of the forward timing (the product runs 1)."),
    train_batch: int = typer.Option(
        2, "--train-batch", help="Training batch of the forward + backward timing (2: a small CPU training batch)."
    ),
    repeats: int = typer.Option(5, "--repeats", help="Timed round-robin rounds (the median is reported)."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed rounds first."),
    channels_last: bool = typer.Option(
        False, "--channels-last", help="Inference inputs of the 3-D blocks in channels-last memory (the product's "
        "layout); default: contiguous."
    ),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the rows as JSON here."),
) -> None:
    """CPU ms per block (fp32): forward under inference_mode and forward + backward, against dense3.

    Prints a markdown table, one row per block and size, to paste into docs/RESULTS.md.

    Examples: scfusion speed blocks --threads 2;
    scfusion speed blocks --size 32 --block ddr-1d --block dw3-pw1 --repeats 9;
    scfusion speed blocks --size 16 --channels 32 --batch 4 --json runs/blocks.json
    """
    sizes = check_settings(size, channels, batch, train_batch, threads, repeats, warmup, block)
    check_threads(threads, "--threads", zero_means=None)
    largest = max(side for side, _ in sizes)
    if largest > MAX_SUBMAP_SIZE:
        raise UserError(f"--size must be at most {MAX_SUBMAP_SIZE} voxels (got {largest})")
    if json_path is not None and not json_path.parent.is_dir():
        raise UserError(f"{printable(json_path)}: --json folder {printable(json_path.parent)} not found")
    names = blocks_to_time(block)
    torch_version, threads_in_effect = set_torch_threads(threads)
    onednn = onednn_available()
    typer.echo(f"speed blocks: fp32, torch {torch_version}, {threads_in_effect} thread(s) of {cpu_count()} CPUs, "
               f"oneDNN {'available' if onednn else 'not available'}; forward at batch {batch} under "
               f"inference_mode{' (channels-last inputs)' if channels_last else ''}, forward + backward at batch "
               f"{train_batch}; median of {repeats} round-robin rounds after {warmup} warm-up; MFLOP: one batch-1 "
               f"forward, convolutions only (2 per multiply-add); ratios against {REFERENCE} of the same size")
    for line in table_header(batch):
        typer.echo(line)
    rows = []
    start = time.perf_counter()
    for row in time_blocks(names, sizes, batch, train_batch, repeats, warmup, channels_last):
        rows.append(row)
        typer.echo(table_row(row, batch))
    wall_s = time.perf_counter() - start
    if json_path is not None:
        document = {
            "command": shlex.join(["scfusion", *sys.argv[1:]]) if sys.argv else "",
            "machine": machine_description(), "date": time.strftime("%Y-%m-%d %H:%M %Z"),
            "torch": torch_version, "threads": threads_in_effect, "onednn": onednn, "cpus": cpu_count(),
            "load_average": list(os.getloadavg()), "batch": batch, "train_batch": train_batch,
            "repeats": repeats, "warmup": warmup, "channels_last": channels_last, "reference": REFERENCE,
            "wall_s": wall_s, "rows": [row.as_dict() for row in rows],
        }
        json_path.write_text(json.dumps(document, indent=2) + "\n")
        typer.echo(f"wrote {printable(json_path)}")


def register(speed_app: typer.Typer) -> None:
    speed_app.command("blocks")(blocks)
