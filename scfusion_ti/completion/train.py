"""The training run: a step or wall-clock budget, validation, checkpoints, a CSV log, resume.

Files in the output folder:
- `last.pt`: float32 weights plus the training state (discriminator, optimisers, RNG states,
  step, elapsed time, best validation score), written at each validation and at the end;
- `best.pt`: float16 generator only, the best validation mean IoU so far (ready to ship);
- `train_log.csv`: step, wall_s, loss, nll, gan_generator, gan_discriminator, val_miou;
- `training_curve.png`: from the CSV.

`--resume` continues the step count, the optimiser state and every RNG, so a run split over
sittings reaches the same weights as one uninterrupted run. The step budget counts the run's
total steps; the minutes budget is this sitting's wall clock.

Under torchrun (WORLD_SIZE > 1) the same call trains on several processes or machines
(completion.distributed): each rank takes its share of every step's micro-batches, the gradients
are summed, and rank 0 alone reads the run's folder, validates and writes; the others receive its
stored state on --resume and need only the data folder.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import torch
from tqdm import tqdm

from scfusion_ti.completion import distributed
from scfusion_ti.completion.checkpoint import load_checkpoint, save_checkpoint
from scfusion_ti.completion.crops import CropSampler
from scfusion_ti.completion.curve import plot_training_curve
from scfusion_ti.completion.discriminator import MIN_SIDE
from scfusion_ti.completion.evaluate import split_confusions
from scfusion_ti.completion.light import LIGHT_ARCHS, widen
from scfusion_ti.completion.losses import GAN_WEIGHT
from scfusion_ti.completion.network import ARCHS, DEFAULT_WIDTHS, PAPER_ARCH, VARIANTS, check_arch
from scfusion_ti.completion.predictor import Completer
from scfusion_ti.completion.shards import SubmapBatch, load_split, read_manifest
from scfusion_ti.completion.trainer import OPTIMISER_PRESETS, PRECISIONS, StepLosses, Trainer
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.metrics import mean_iou

log = logging.getLogger("scfusion")

LAST, BEST, LOG, CURVE = "last.pt", "best.pt", "train_log.csv", "training_curve.png"
LOG_COLUMNS = ("step", "wall_s", "loss", "nll", "gan_generator", "gan_discriminator", "val_miou")


@dataclass(frozen=True)
class TrainOptions:
    arch: str = "plan2d"  # the shipped network's arch (make train-network); scfusion: the paper's encoder
    variant: str = "gated"  # the shipped weights' (docs/RESULTS.md: the GAN did not help here)
    width: float | None = None  # None: the arch's default (network.DEFAULT_WIDTHS)
    crop: int = 32  # in x and z
    crop_height: int | None = None  # in y; None: the sub-maps' full height (they stand on the floor)
    batch_size: int = 4
    accumulation: int = 4
    optimiser: str = "paper"  # a preset of OPTIMISER_PRESETS
    lr: float | None = None  # None: the preset's
    cosine_steps: int | None = None  # the lr falls along a half cosine to 0 at this step; None: constant
    gan_weight: float = GAN_WEIGHT
    seed: int = 0
    augment: bool = True
    balance: float = 0.5  # share of crops centred on a rare-class voxel (completion.crops)
    unknown_weight: float = 1.0  # loss weight of voxels the input has as unknown, relative to observed ones
    init: str | None = None  # a checkpoint whose generator weights a fresh run starts from (fine-tuning)
    val_every: int = 50  # optimiser steps between validations (0: only at the end)
    val_limit: int = 32  # validation sub-maps (the split's first ones)
    device: str = "cpu"  # or "cuda"
    precision: str = "auto"  # bf16 (autocast) where the hardware has it natively, else fp32

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise UserError(f"--variant: unknown '{self.variant}' (expected one of {', '.join(VARIANTS)})")
        if self.arch not in ARCHS:
            raise UserError(f"--arch: unknown '{self.arch}' (expected one of {', '.join(ARCHS)})")
        try:
            check_arch(self.arch, self.variant)
        except ValueError as error:
            raise UserError(f"--arch {self.arch} --variant {self.variant}: {error}") from None
        if self.width is None:
            object.__setattr__(self, "width", DEFAULT_WIDTHS[self.arch])
        if not (0 < self.width <= 4):
            raise UserError(f"--width must be in (0, 4] (got {self.width})")
        if self.optimiser not in OPTIMISER_PRESETS:
            raise UserError(f"--optimiser: unknown '{self.optimiser}' (expected {', '.join(OPTIMISER_PRESETS)})")
        for flag, size in (("--crop", self.crop), ("--crop-height", self.crop_height)):
            if size is not None and (size <= 0 or size % 2):
                raise UserError(f"{flag} must be a positive even number (got {size})")
            if size is not None and self.variant == "full" and size < MIN_SIDE:
                raise UserError(f"{flag} {size}: the full variant's discriminator needs at least {MIN_SIDE}")
        for name in ("batch_size", "accumulation"):
            if getattr(self, name) < 1:
                raise UserError(f"{name} must be at least 1 (got {getattr(self, name)})")
        if not 0.0 <= self.balance <= 1.0:
            raise UserError(f"--balance must be in [0, 1] (got {self.balance})")
        if not 0.0 < self.unknown_weight <= 100.0:
            raise UserError(f"--unknown-weight must be in (0, 100] (got {self.unknown_weight})")
        if self.lr is not None and self.lr <= 0:
            raise UserError(f"--lr must be > 0 (got {self.lr})")
        if self.cosine_steps is not None and self.cosine_steps < 1:
            raise UserError(f"--cosine-steps must be >= 1 (got {self.cosine_steps})")
        if self.val_every < 0 or self.val_limit < 0:
            raise UserError("--val-every and --val-limit must not be negative")
        if self.precision not in PRECISIONS:
            raise UserError(f"--precision: expected {', '.join(PRECISIONS)} (got '{self.precision}')")
        if self.device not in ("cpu", "cuda"):
            raise UserError(f"--device: expected cpu or cuda (got '{self.device}')")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise UserError("--device cuda: torch sees no CUDA device")

    @property
    def adam(self) -> tuple[float, tuple[float, float]]:
        lr, betas = OPTIMISER_PRESETS[self.optimiser]
        return (self.lr if self.lr is not None else lr), betas

    def learning_rate(self, step: int) -> float:
        """The lr of optimiser step `step` (0-based): the base lr, or its cosine decay to 0 at
        cosine_steps (and 0 after): a function of the step alone, so a resumed run follows it too."""
        base = self.adam[0]
        if self.cosine_steps is None:
            return base
        return base * 0.5 * (1.0 + math.cos(math.pi * min(step, self.cosine_steps) / self.cosine_steps))


@dataclass(frozen=True)
class Budget:
    steps: int | None = None  # the run's total optimiser steps
    minutes: float | None = None  # this sitting's wall clock

    def __post_init__(self) -> None:
        if self.steps is None and self.minutes is None:
            raise UserError("give a budget: --steps N and/or --minutes M")
        if (self.steps is not None and self.steps < 1) or (self.minutes is not None and self.minutes <= 0):
            raise UserError("--steps must be >= 1 and --minutes > 0")


@dataclass(frozen=True)
class TrainResult:
    step: int
    best_val_miou: float
    last_val_miou: float
    out_dir: Path
    dropped_steps: int = 0  # steps of this sitting whose gradients were not finite (not applied)


def validate(trainer: Trainer, val: SubmapBatch) -> float:
    """Mean IoU over all voxels of the validation sub-maps (nan without any)."""
    if len(val) == 0:
        return math.nan
    confusions = split_confusions(Completer(trainer.generator), [val])
    trainer.generator.train()
    return mean_iou(confusions["all"])


class _Run:
    """The mutable state of one sitting; `train_model` drives it."""

    def __init__(self, data_dir: Path, out_dir: Path, given: Mapping[str, Any], config: dict[str, Any],
                 resume: bool, group: distributed.Group = distributed.SINGLE) -> None:
        self.manifest = read_manifest(data_dir)
        self.out_dir = out_dir
        self.group = group
        # Only rank 0 looks into the run's folder (it need not exist on the other machines).
        stored = distributed.on_main(lambda: self._stored_training(resume), group)
        self.options = _resumed_options(stored, given, out_dir) if stored else TrainOptions(**given)
        self.config = stored["config"] if stored else config
        self._check_data(stored)
        distributed.check_same(self.manifest.sha256, group, f"{data_dir}: the data (manifest SHA-256)")
        distributed.check_device(self.options.device, group)
        self.mine = distributed.share(self.options.accumulation, group)
        self.train = load_split(self.manifest, "train")
        if len(self.train) == 0:
            raise UserError(f"{data_dir}: the train split holds no sub-maps")
        side = self.train.target.shape[1]
        if self.options.crop > side or (self.options.crop_height or 0) > self.train.target.shape[2]:
            raise UserError(f"--crop {self.options.crop} / --crop-height {self.options.crop_height} "
                            f"exceed the sub-maps' side {side}")
        self.val = load_split(self.manifest, "val", limit=self.options.val_limit if group.is_main else 0)
        lr, betas = self.options.adam
        self.trainer = Trainer(self.options.variant, self.options.width, lr, betas,
                               self.options.gan_weight, self.options.seed, self.options.device,
                               self.options.precision, group, arch=self.options.arch,
                               arch_options=self._arch_options(self.train.target.shape[2]),
                               unknown_weight=self.options.unknown_weight)
        self.sampler = CropSampler(self.train, self.options.crop, self.options.seed, self.options.augment,
                                   self.options.crop_height, self.options.balance)
        self.step, self.elapsed, self.best = 0, 0.0, -math.inf
        if stored:
            self._restore(stored)
        elif self.options.init is not None:
            distributed.on_main(lambda: self._start_from(Path(self.options.init)), group)
        distributed.broadcast_modules(self.trainer.networks(), group)  # --init's weights, and a guarantee

    def _arch_options(self, height: int) -> dict[str, int]:
        """plan2d's channels depend on the boxes' height: the data's, which its crops keep whole."""
        if self.options.arch != "plan2d":
            return {}
        if self.options.crop_height not in (None, height):
            raise UserError(f"--arch plan2d sees the whole height: --crop-height {self.options.crop_height} "
                            f"must be left out or equal the sub-maps' height {height}")
        return {"height": height}

    def _start_from(self, path: Path) -> None:
        """The generator's weights from checkpoint `path` (`full` trains a `gated` generator, so it
        may start from one); optimiser and discriminator start fresh. A light arch's checkpoint of a
        smaller width is widened first (light.widen: the same function, more channels)."""
        if not path.is_file():
            raise UserError(f"{path}: --init checkpoint not found")
        generator_variant = "gated" if self.options.variant == "full" else self.options.variant
        loaded = load_checkpoint(path, arch=self.options.arch)
        network, width = loaded.network, self.options.width
        if abs(loaded.info.width - width) > 1e-9:
            if self.options.arch not in LIGHT_ARCHS or loaded.info.width > width:
                raise UserError(f"{path}: the checkpoint has width {loaded.info.width:g}, --width {width:g} was asked "
                                f"for (only a light arch's narrower checkpoint can be widened)")
            network = widen(network, width, seed=self.options.seed)
            log.info("generator widened from width %g to %g", loaded.info.width, width)
        if loaded.info.variant not in (self.options.variant, generator_variant):
            raise UserError(f"{path}: a '{loaded.info.variant}' network cannot start a '{self.options.variant}' run")
        self.trainer.generator.load_state_dict(network.state_dict())
        log.info("generator starts from %s (step %d, data %s)", path, loaded.info.step, loaded.info.data_sha256[:12])

    def _stored_training(self, resume: bool) -> dict[str, Any] | None:
        last = self.out_dir / LAST
        if not resume:
            if last.exists():
                raise UserError(
                    f"{self.out_dir}: already holds a training run ({LAST}); pass --resume or another --out"
                )
            return None
        if not last.exists():
            raise UserError(f"{last}: nothing to resume (no {LAST} in the output folder)")
        loaded = load_checkpoint(last)
        if loaded.training is None:
            raise UserError(f"{last}: holds no training state, cannot resume from it")
        return {"generator": loaded.network.state_dict(), "data_sha256": loaded.info.data_sha256,
                "config": loaded.info.config, **loaded.training}

    def _check_data(self, stored: dict[str, Any] | None) -> None:
        if stored and stored["data_sha256"] != self.manifest.sha256:
            raise UserError(f"{self.manifest.folder}: not the data this run was trained on (manifest SHA-256 differs)")

    def _restore(self, stored: dict[str, Any]) -> None:
        try:
            self.trainer.load_state_dict(stored["generator"], stored["trainer"])
            self.sampler.restore(stored["sampler_rng"])
            torch.set_rng_state(stored["torch_rng"])
            self.step = int(stored["step"])
            self.elapsed = float(stored["elapsed_s"])
            self.best = float(stored["best_val_miou"])
        except (KeyError, ValueError, RuntimeError, TypeError) as error:
            problem = f"{type(error).__name__}: {error}".splitlines()[0]
            raise UserError(f"{self.out_dir / LAST}: damaged training state ({problem})") from None

    def training_state(self) -> dict[str, Any]:
        return {
            "options": asdict(self.options),
            "trainer": self.trainer.state_dict(),
            "sampler_rng": self.sampler.state(),
            "torch_rng": torch.get_rng_state(),
            "step": self.step,
            "elapsed_s": self.elapsed,
            "best_val_miou": self.best,
        }

    def save(self, name: str) -> None:
        if not self.group.is_main:
            return
        common = dict(config=self.config, data_sha256=self.manifest.sha256, step=self.step,
                      train_options=asdict(self.options))
        if name == LAST:
            save_checkpoint(self.out_dir / LAST, self.trainer.generator, training=self.training_state(), **common)
        else:
            save_checkpoint(self.out_dir / BEST, self.trainer.generator, half=True, **common)

    def one_step(self) -> StepLosses:
        # Every rank draws the whole step, so all samplers stay in the state rank 0 saves.
        batches = [self.sampler.sample(self.options.batch_size) for _ in range(self.options.accumulation)]
        self.trainer.set_learning_rate(self.options.learning_rate(self.step))
        losses = self.trainer.step([batches[i] for i in self.mine])
        self.step += 1
        return losses


# What may change between sittings without changing what is trained.
SITTING_OPTIONS = ("device", "precision", "val_every", "val_limit")


def _resumed_options(stored: dict[str, Any], given: Mapping[str, Any], out_dir: Path) -> TrainOptions:
    """A resumed run keeps its options (but for SITTING_OPTIONS); another value is a mistake."""
    saved = stored.get("options")
    if not isinstance(saved, dict):
        raise UserError(f"{out_dir / LAST}: training state lacks its options")
    known = {f.name for f in fields(TrainOptions)}
    kept = {k: v for k, v in saved.items() if k in known}
    kept.setdefault("balance", 0.0)  # runs from before balanced sampling sampled uniformly
    kept.setdefault("arch", PAPER_ARCH)  # runs from before the light archs trained the paper's
    kept.setdefault("unknown_weight", 1.0)  # runs from before it weighted every voxel alike
    for name, value in given.items():
        if name not in known:
            raise ValueError(f"unknown training option '{name}'")
        if name in SITTING_OPTIONS:
            kept[name] = value
        elif value != kept.get(name, getattr(TrainOptions, name)):
            flag = "--" + name.replace("_", "-")
            raise UserError(f"{flag} {value} differs from the resumed run's {kept.get(name)} "
                            f"(a resumed run keeps its options)")
    return TrainOptions(**kept)


def _open_log(path: Path, resumed_step: int):
    """Append to the log, first dropping rows past `resumed_step`: a sitting killed between
    checkpoints logged steps that the resumed run repeats."""
    if path.exists() and path.stat().st_size > 0:
        with open(path, newline="") as old:
            rows = list(csv.reader(old))
        kept = [row for row in rows[1:] if row and row[0].isdigit() and int(row[0]) <= resumed_step]
        if len(kept) != len(rows) - 1:
            with open(path, "w", newline="") as fresh:
                csv.writer(fresh).writerows([rows[0], *kept])
    new = not path.exists() or path.stat().st_size == 0
    handle = open(path, "a", newline="")
    writer = csv.writer(handle)
    if new:
        writer.writerow(LOG_COLUMNS)
    return handle, writer


def _fmt(value: float) -> str:
    return "" if value is None or math.isnan(value) else f"{value:.6g}"


def train_model(data_dir: Path | str, out_dir: Path | str, options: Mapping[str, Any], budget: Budget,
                config: dict[str, Any], resume: bool = False, progress: bool = True) -> TrainResult:
    """Train (or, with `resume`, continue) a run in `out_dir`.

    options: TrainOptions fields; a fresh run fills the rest with defaults, a resumed run keeps
    its stored options and refuses different values. config: the resolved Config as a dict,
    recorded in the checkpoints (a resumed run keeps its own). Under torchrun every rank calls it
    with the same arguments (distributed.join_group joins the process group).
    """
    out_dir = Path(out_dir)
    if not resume:
        TrainOptions(**options)  # a bad option fails before anything is written
    group = distributed.join_group()
    main = group.is_main
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
    run = _Run(Path(data_dir), out_dir, options, config, resume, group)
    if len(run.val) == 0 and main:
        log.warning("%s: no validation sub-maps; best.pt will hold the final weights", data_dir)
    # The other ranks log into the null device: the loop stays one loop for all ranks.
    handle, writer = _open_log(out_dir / LOG if main else Path(os.devnull), run.step)
    start, start_elapsed = time.perf_counter(), run.elapsed
    bar = tqdm(total=budget.steps, initial=run.step, desc=f"train {run.options.arch} w{run.options.width:g}",
               unit="step", disable=not (progress and main), dynamic_ncols=True)
    last_val = math.nan
    dropped = 0

    def finished() -> bool:
        # Rank 0's clock decides for all: a rank that stopped alone would leave the others waiting.
        over_time = budget.minutes is not None and time.perf_counter() - start >= budget.minutes * 60
        return distributed.from_main(over_time or (budget.steps is not None and run.step >= budget.steps), group)

    done = finished()
    try:
        while not done:
            losses = run.one_step()
            if not losses.applied:
                dropped += 1
                if main:
                    log.warning("step %d: gradients not finite, update dropped (weights unchanged)", run.step)
            done = finished()
            val = math.nan
            if main and ((run.options.val_every and run.step % run.options.val_every == 0) or done):
                val = last_val = validate(run.trainer, run.val)
            run.elapsed = start_elapsed + time.perf_counter() - start
            writer.writerow([run.step, f"{run.elapsed:.2f}", _fmt(losses.loss), _fmt(losses.nll),
                             _fmt(losses.gan_generator), _fmt(losses.gan_discriminator), _fmt(val)])
            handle.flush()
            if not math.isnan(val) and val > run.best:
                run.best = val
                run.save(BEST)
            if not math.isnan(val) or done:
                run.save(LAST)
            bar.update(1)
            bar.set_postfix(nll=f"{losses.nll:.3f}", val="-" if math.isnan(last_val) else f"{last_val:.3f}")
    except KeyboardInterrupt:
        run.elapsed = start_elapsed + time.perf_counter() - start
        run.save(LAST)
        raise
    finally:
        bar.close()
        handle.close()
    if main and (len(run.val) == 0 or not (out_dir / BEST).exists()):
        run.save(BEST)
    if main:
        title = f"{run.options.arch} {run.options.variant}, width {run.options.width:g}, data {run.manifest.sha256[:12]}"
        plot_training_curve(out_dir / LOG, out_dir / CURVE, title=title)
    return TrainResult(run.step, run.best, last_val, out_dir, dropped)
