"""`scfusion train DATA --out DIR`: train the completion network on a `scfusion gen-data` folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from runners.options import ConfigFile, SetOverrides
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.config import config_to_dict
from scfusion_ti.limits import check_threads


def train(
    data: Path = typer.Argument(..., help="Training data folder (manifest.json + shards)."),
    out: Path = typer.Option(..., "--out", help="Run folder: last.pt, best.pt, train_log.csv, training_curve.png."),
    arch: Optional[str] = typer.Option(
        None, "--arch", help="scfusion (the paper's encoder) | unet3d | plan2d (default: network.arch, else plan2d, the shipped network's)."
    ),
    variant: Optional[str] = typer.Option(None, "--variant", help="base | gated | full (default: network.variant, else gated)."),
    width: Optional[float] = typer.Option(
        None, "--width", help="Channel multiplier (default: network.width, else 0.375 for scfusion, 1 for the others)."
    ),
    steps: Optional[int] = typer.Option(None, "--steps", help="Total optimiser steps of the run (across sittings)."),
    minutes: Optional[float] = typer.Option(None, "--minutes", help="Wall-clock budget of this sitting."),
    crop: Optional[int] = typer.Option(None, "--crop", help="Training crop side in x and z, voxels (default: 32)."),
    crop_height: Optional[int] = typer.Option(
        None, "--crop-height", help="Training crop height (y) in voxels (default: the sub-maps' full height)."
    ),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of weights and sampling (default: 0)."),
    optimiser: Optional[str] = typer.Option(
        None, "--optimiser", help="Adam preset: paper (lr 1e-3) or authors (lr 1e-4, betas 0.5/0.9) (default: paper)."
    ),
    lr: Optional[float] = typer.Option(None, "--lr", help="Learning rate (default: the preset's)."),
    cosine_steps: Optional[int] = typer.Option(
        None, "--cosine-steps", help="Let the learning rate fall along a half cosine to 0 at this step (default: constant)."
    ),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Sub-map crops per micro-batch (default: 4)."),
    accumulation: Optional[int] = typer.Option(None, "--accumulation", help="Micro-batches per step (default: 4)."),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="Steps between validations (default: 50)."),
    val_limit: Optional[int] = typer.Option(None, "--val-limit", help="Validation sub-maps (default: 32)."),
    augment: Optional[bool] = typer.Option(
        None, "--augment/--no-augment", help="Horizontal flips and x/z swap (default: on)."
    ),
    init: Optional[Path] = typer.Option(
        None, "--init", help="Start the generator from this checkpoint's weights, e.g. the shipped "
        "scfusion_ti/weights/completion.pt; a narrower unet3d / plan2d checkpoint is widened to --width "
        "(the same function, more channels); a resumed run keeps its own weights.",
    ),
    balance: Optional[float] = typer.Option(
        None, "--balance",
        help="Share of crops centred on a voxel of a rare class: window, chair, table, tv, objects (default: 0.5).",
    ),
    unknown_weight: Optional[float] = typer.Option(
        None, "--unknown-weight",
        help="Loss weight of the voxels the input has as unknown, observed ones 1 (default: 1).",
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out (its step, optimiser, RNG)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: cpu); may change on --resume."),
    threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's default)."),
    precision: Optional[str] = typer.Option(
        None, "--precision", help="auto (default: bf16 where the CPU has AMX/AVX512-BF16 or on CUDA, else fp32), bf16 (autocast) or fp32."
    ),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Train the semantic completion network; resume across sittings with --resume.

    Example: scfusion train data/submaps --out runs/train_full --variant full --width 0.5 --minutes 45

    On several processes: torchrun --nproc-per-node 2 -m runners.cli train ... (docs/TRAINING.md).
    """
    check_threads(threads, "--threads", zero_means="torch's default")  # before torch loads (seconds)
    # torch loads only for this command, not for `scfusion --help`
    import torch

    from scfusion_ti.completion.distributed import group_from_env
    from scfusion_ti.completion.train import Budget, train_model

    if threads:
        torch.set_num_threads(threads)
    budget = Budget(steps=steps, minutes=minutes)
    more = [f"network.arch={arch}"] if arch is not None else []
    more += [f"network.variant={variant}"] if variant is not None else []
    more += [f"network.width={width}"] if width is not None else []
    config = resolve_config(config_file, overrides, *more)
    given: dict[str, Any] = {
        key: value
        for key, value in dict(
            arch=arch, variant=variant, width=width, crop=crop, crop_height=crop_height, seed=seed, optimiser=optimiser, lr=lr, cosine_steps=cosine_steps,
            batch_size=batch_size, accumulation=accumulation, val_every=val_every,
            val_limit=val_limit, augment=augment, balance=balance, unknown_weight=unknown_weight, init=None if init is None else str(init), device=device, precision=precision,
        ).items()
        if value is not None
    }
    if not resume:
        if config.network.arch is not None:
            given.setdefault("arch", config.network.arch)
        if config.network.variant is not None:
            given.setdefault("variant", config.network.variant)
        if config.network.width is not None:
            given.setdefault("width", config.network.width)
    main = group_from_env().is_main  # under torchrun, rank 0 alone reports
    try:
        result = train_model(data, out, given, budget, config_to_dict(config), resume=resume)
    except KeyboardInterrupt:
        if main:
            typer.echo(f"interrupted; {out / 'last.pt'} saved, continue with --resume", err=True)
        raise typer.Exit(130) from None
    if not main:
        return
    best = "n/a" if result.best_val_miou == float("-inf") else f"{result.best_val_miou:.3f}"
    dropped = f" ({result.dropped_steps} steps dropped: gradients not finite)" if result.dropped_steps else ""
    typer.echo(f"step {result.step}: best val mean IoU {best}; wrote {out}{dropped}", err=True)


def register(app: typer.Typer) -> None:
    app.command("train")(train)
