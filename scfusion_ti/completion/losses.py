"""Training losses (DESIGN.md section 5): weighted NLL of the clamped softmax with per-batch class
weights, and the non-saturating GAN losses of the `full` variant."""

from __future__ import annotations

import torch
import torch.nn.functional as F

PROBABILITY_FLOOR = 1e-7  # log of the clamped softmax stays finite
GAN_WEIGHT = 0.1


def class_weights(target: torch.Tensor, num_classes: int) -> torch.Tensor:
    """w_c = 1 / (ln n_c + 1) for the classes present in the batch (n_c voxels), 0 for the absent."""
    counts = torch.bincount(target.reshape(-1).long(), minlength=num_classes)[:num_classes].double()
    present = counts > 0
    weights = torch.zeros(num_classes, dtype=torch.float64, device=target.device)
    weights[present] = 1.0 / (torch.log(counts[present]) + 1.0)
    return weights.float()


def weighted_nll(probabilities: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
                 voxel_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted mean over voxels of -log p(target): sum_v w_{t_v} (-log p_v) / sum_v w_{t_v}, each
    voxel's class weight times its `voxel_weight` (shaped like target) where one is given."""
    log_p = torch.log(probabilities.clamp(min=PROBABILITY_FLOOR, max=1.0))
    if voxel_weight is None:
        return F.nll_loss(log_p, target.long(), weight=weights)
    per_voxel = F.nll_loss(log_p, target.long(), reduction="none")
    voxel_weights = weights[target.long()] * voxel_weight
    return (voxel_weights * per_voxel).sum() / voxel_weights.sum()


def generator_gan_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """Non-saturating: the generator maximises log D(G(x))."""
    return F.binary_cross_entropy_with_logits(fake_logits, torch.ones_like(fake_logits))


def discriminator_gan_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    real = F.binary_cross_entropy_with_logits(real_logits, torch.ones_like(real_logits))
    fake = F.binary_cross_entropy_with_logits(fake_logits, torch.zeros_like(fake_logits))
    return 0.5 * (real + fake)
