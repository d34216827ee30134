"""One optimiser step of the completion network: Adam over `accumulation` micro-batches.

Per micro-batch: the weighted NLL with that batch's class weights and, for `full`, the
non-saturating GAN loss (weight 0.1) against a spectral-norm PatchGAN that is trained in the same
step on the one-hot ground truth versus the detached softmax. Unlike the authors' code, the
generator's adversarial term does not leak gradients into the discriminator.

Precision `bf16` runs the networks' forward passes under torch.autocast with bfloat16 (weights,
optimiser state and losses stay float32): on a CPU with AMX it trains about 2.4x faster than
float32 (measured on this project's 2-core Xeon); `fp32` is exact float32.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from scfusion_ti.completion.discriminator import MIN_SIDE, PatchDiscriminator
from scfusion_ti.completion.losses import (
    GAN_WEIGHT,
    class_weights,
    discriminator_gan_loss,
    generator_gan_loss,
    weighted_nll,
)
from scfusion_ti.completion.network import CompletionNet

# Adam settings: the paper's (lr 1e-3) or the authors' code's (lr 1e-4, betas 0.5 / 0.9).
OPTIMISER_PRESETS: dict[str, tuple[float, tuple[float, float]]] = {
    "paper": (1e-3, (0.9, 0.999)),
    "authors": (1e-4, (0.5, 0.9)),
}
PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class StepLosses:
    loss: float  # the generator's total
    nll: float
    gan_generator: float = math.nan
    gan_discriminator: float = math.nan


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
                 precision: str = "fp32") -> None:
        assert precision in PRECISIONS, f"precision must be one of {PRECISIONS}"
        torch.manual_seed(seed)
        self.device = torch.device(device)
        self.precision = precision
        self.generator = CompletionNet(variant, width).to(self.device)
        self.discriminator = PatchDiscriminator(width).to(self.device) if variant == "full" else None
        self.gan_weight = gan_weight
        self.generator_optimiser = torch.optim.Adam(self.generator.parameters(), lr=lr, betas=betas)
        self.discriminator_optimiser = (
            torch.optim.Adam(self.discriminator.parameters(), lr=lr, betas=betas)
            if self.discriminator is not None else None
        )

    def step(self, micro_batches: Sequence[tuple[np.ndarray, np.ndarray]]) -> StepLosses:
        """micro_batches: (inputs float32 (B, 2, X, Y, Z), target int64 (B, X, Y, Z)) each."""
        if not micro_batches:
            raise ValueError("a step needs at least one micro-batch")
        self.generator.train()
        self.generator_optimiser.zero_grad(set_to_none=True)
        if self.discriminator_optimiser is not None:
            self.discriminator_optimiser.zero_grad(set_to_none=True)
        sums = np.zeros(4)
        share = 1.0 / len(micro_batches)
        for inputs, target in micro_batches:
            sums += self._accumulate(torch.from_numpy(inputs).to(self.device),
                                     torch.from_numpy(target).to(self.device), share)
        self.generator_optimiser.step()
        if self.discriminator_optimiser is not None:
            self.discriminator_optimiser.step()
        loss, nll, gan_g, gan_d = sums * share
        if self.discriminator is None:
            return StepLosses(loss, nll)
        return StepLosses(loss, nll, gan_g, gan_d)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def _accumulate(self, inputs: torch.Tensor, target: torch.Tensor, share: float) -> np.ndarray:
        with self._autocast():
            probabilities = self.generator(inputs[:, : self.generator.in_channels])
        probabilities = probabilities.float()
        nll = weighted_nll(probabilities, target, class_weights(target, self.generator.num_classes))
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
