"""One optimiser step of the completion network: Adam over `accumulation` micro-batches.

Per micro-batch: the weighted NLL with that batch's class weights and, for `full`, the
non-saturating GAN loss (weight 0.1) against a spectral-norm PatchGAN that is trained in the same
step on the one-hot ground truth versus the detached softmax. Unlike the authors' code, the
generator's adversarial term does not leak gradients into the discriminator.

Precision `bf16` runs the networks' forward passes under torch.autocast with bfloat16 (weights,
optimiser state and losses stay float32): on a CPU with AMX it trains about 2.4x faster than
float32 (measured on this project's 2-core Xeon); `fp32` is exact float32. `auto` (the default)
picks bf16 only where the hardware computes it natively (a CUDA device with bf16, a CPU with
AMX-BF16 or AVX512-BF16). On an AVX-512 CPU without them, oneDNN's emulated bf16 is slower than
float32 (6.5 vs 5.0 s per micro-batch) and its conv3d weight gradient for small channels-last
inputs (the discriminator's fourth layer) returned garbage of order 1e35 in torch 2.13.

A step whose gradients are not finite is not applied (the weights and the optimisers' state stay
as they were) and is reported in StepLosses.applied, so one bad batch cannot poison a run.

In a process group (completion.distributed) each rank is given its share of a step's micro-batches;
the gradients and the reported losses are summed over the ranks, so every rank applies the
one-process update.
"""

from __future__ import annotations

import logging
import math
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils import parametrize

from scfusion_ti.completion import distributed
from scfusion_ti.completion.discriminator import MIN_SIDE, PatchDiscriminator
from scfusion_ti.completion.losses import (
    GAN_WEIGHT,
    class_weights,
    discriminator_gan_loss,
    generator_gan_loss,
    weighted_nll,
)
from scfusion_ti.completion.network import PAPER_ARCH, build_network

# Adam settings: the paper's (lr 1e-3) or the authors' code's (lr 1e-4, betas 0.5 / 0.9).
OPTIMISER_PRESETS: dict[str, tuple[float, tuple[float, float]]] = {
    "paper": (1e-3, (0.9, 0.999)),
    "authors": (1e-4, (0.5, 0.9)),
}
log = logging.getLogger("scfusion")
PRECISIONS = ("auto", "fp32", "bf16")
# Discriminator forwards per micro-batch in Trainer._accumulate (real, fake, fake for the generator):
# each advances spectral norm's power iteration once.
DISCRIMINATOR_CALLS = 3
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as handle:
            return {flag for line in handle if line.startswith("flags") for flag in line.split(":", 1)[1].split()}
    except OSError:
        return set()


def resolved_precision(precision: str, device: str, cpu_flags: set[str] | None = None) -> str:
    """`auto` -> bf16 where the device computes bfloat16 natively, else fp32; others unchanged."""
    assert precision in PRECISIONS, f"precision must be one of {PRECISIONS}"
    if precision != "auto":
        return precision
    if torch.device(device).type == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    flags = _cpu_flags() if cpu_flags is None else cpu_flags
    return "bf16" if any(flag in flags for flag in NATIVE_BF16_CPU_FLAGS) else "fp32"


@dataclass(frozen=True)
class StepLosses:
    loss: float  # the generator's total
    nll: float
    gan_generator: float = math.nan
    gan_discriminator: float = math.nan
    applied: bool = True  # False: the gradients were not finite and the step was dropped


@contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags):
            p.requires_grad_(flag)


class Trainer:
    def __init__(self, variant: str, width: float, lr: float, betas: tuple[float, float],
                 gan_weight: float = GAN_WEIGHT, seed: int = 0, device: str = "cpu",
                 precision: str = "fp32", group: distributed.Group = distributed.SINGLE,
                 arch: str = PAPER_ARCH, arch_options: dict[str, int] | None = None,
                 unknown_weight: float = 1.0) -> None:
        torch.manual_seed(seed)
        self.group = group
        self.device = torch.device(device)
        self.precision = resolved_precision(precision, device)
        if self.precision == "bf16" and resolved_precision("auto", device) != "bf16":
            log.warning("bf16 on a device without native bfloat16: slower than fp32, and steps with "
                        "non-finite gradients will be dropped (--precision auto avoids it)")
        self.generator = build_network(arch, variant, width, **(arch_options or {})).to(self.device)
        self.discriminator = PatchDiscriminator(width).to(self.device) if variant == "full" else None
        self.gan_weight = gan_weight
        self.unknown_weight = unknown_weight  # loss weight of the input's unknown voxels (observed: 1)
        self.generator_optimiser = torch.optim.Adam(self.generator.parameters(), lr=lr, betas=betas)
        self.discriminator_optimiser = (
            torch.optim.Adam(self.discriminator.parameters(), lr=lr, betas=betas)
            if self.discriminator is not None else None
        )

    def step(self, micro_batches: Sequence[tuple[np.ndarray, np.ndarray]]) -> StepLosses:
        """micro_batches: (inputs float32 (B, 2, X, Y, Z), target int64 (B, X, Y, Z)) each; in a
        process group, this rank's share (the same count on every rank) of the step's micro-batches."""
        if not micro_batches:
            raise ValueError("a step needs at least one micro-batch")
        self.generator.train()
        self.generator_optimiser.zero_grad(set_to_none=True)
        if self.discriminator_optimiser is not None:
            self.discriminator_optimiser.zero_grad(set_to_none=True)
        sums = np.zeros(4)
        count = len(micro_batches) * self.group.world_size  # the step's micro-batches over all ranks
        share = 1.0 / count
        self._advance_power_iteration(self.group.rank * len(micro_batches))
        for inputs, target in micro_batches:
            sums += self._accumulate(torch.from_numpy(inputs).to(self.device),
                                     torch.from_numpy(target).to(self.device), share)
        self._advance_power_iteration((self.group.world_size - 1 - self.group.rank) * len(micro_batches))
        distributed.sum_gradients(self.networks(), self.group)
        sums = distributed.sum_values(sums, self.group)
        applied = self._gradients_finite()  # the same verdict on every rank: the sums are the same
        if applied:
            self.generator_optimiser.step()
            if self.discriminator_optimiser is not None:
                self.discriminator_optimiser.step()
        loss, nll, gan_g, gan_d = sums * share
        if self.discriminator is None:
            return StepLosses(loss, nll, applied=applied)
        return StepLosses(loss, nll, gan_g, gan_d, applied=applied)

    def set_learning_rate(self, lr: float) -> None:
        """Every optimiser's learning rate from now on (a schedule sets it before each step)."""
        for optimiser in (self.generator_optimiser, self.discriminator_optimiser):
            for group in optimiser.param_groups if optimiser is not None else ():
                group["lr"] = lr

    def networks(self) -> list[nn.Module]:
        """The trained networks: the generator and, for `full`, the discriminator."""
        return [self.generator] + ([self.discriminator] if self.discriminator is not None else [])

    def _advance_power_iteration(self, micro_batches: int) -> None:
        """Run spectral norm's power iteration as `micro_batches` micro-batches of other ranks would
        have, so each rank's discriminator normalises by the one-process estimate."""
        if self.discriminator is None or micro_batches == 0:
            return
        convs = [m for m in self.discriminator.modules() if parametrize.is_parametrized(m, "weight")]
        with torch.no_grad(), self._autocast():  # as inside the forwards
            for _ in range(micro_batches * DISCRIMINATOR_CALLS):
                for conv in convs:
                    conv.weight  # noqa: B018 - reading the weight runs one power iteration

    def _gradients_finite(self) -> bool:
        # The norm of all gradients also catches finite values too large to square (Adam's second
        # moment would overflow to inf and turn the weights into NaN).
        grads = [p.grad for m in self.networks() for p in m.parameters() if p.grad is not None]
        norms = [grad.detach().float().norm() for grad in grads]
        return bool(torch.isfinite(torch.stack(norms).norm())) if norms else True

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def _accumulate(self, inputs: torch.Tensor, target: torch.Tensor, share: float) -> np.ndarray:
        with self._autocast():
            probabilities = self.generator(inputs[:, : self.generator.in_channels])
        probabilities = probabilities.float()
        voxel_weight = None if self.unknown_weight == 1.0 else 1.0 + (self.unknown_weight - 1.0) * inputs[:, 1]
        nll = weighted_nll(probabilities, target, class_weights(target, self.generator.num_classes), voxel_weight)
        loss = nll
        gan_g = gan_d = torch.zeros((), device=inputs.device)
        if self.discriminator is not None:
            if min(target.shape[1:]) < MIN_SIDE:
                raise ValueError(f"the `full` variant needs crops of at least {MIN_SIDE} voxels")
            real = F.one_hot(target, self.generator.num_classes).permute(0, 4, 1, 2, 3).float()
            with self._autocast():
                real_logits, fake_logits = self.discriminator(real), self.discriminator(probabilities.detach())
            gan_d = discriminator_gan_loss(real_logits.float(), fake_logits.float())
            (gan_d * share).backward()
            with _frozen(self.discriminator), self._autocast():
                fake_logits = self.discriminator(probabilities)
            gan_g = generator_gan_loss(fake_logits.float())
            loss = nll + self.gan_weight * gan_g
        (loss * share).backward()
        return np.array([loss.item(), nll.item(), gan_g.item(), gan_d.item()])

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"generator_optimiser": self.generator_optimiser.state_dict()}
        if self.discriminator is not None:
            state["discriminator"] = self.discriminator.state_dict()
            state["discriminator_optimiser"] = self.discriminator_optimiser.state_dict()
        return state

    def load_state_dict(self, generator: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        self.generator.load_state_dict(generator)
        self.generator_optimiser.load_state_dict(state["generator_optimiser"])
        if self.discriminator is not None:
            self.discriminator.load_state_dict(state["discriminator"])
            self.discriminator_optimiser.load_state_dict(state["discriminator_optimiser"])
