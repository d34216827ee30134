"""Losses against hand computations: class weights, weighted NLL of the clamped softmax, GAN terms."""

from __future__ import annotations

import math

import torch

from scfusion_ti.completion.losses import (
    PROBABILITY_FLOOR,
    class_weights,
    discriminator_gan_loss,
    generator_gan_loss,
    weighted_nll,
)


def test_class_weights_equal_a_hand_computation() -> None:
    # 20 voxels of class 0, 3 of class 2, 1 of class 5; the other nine classes are absent.
    target = torch.tensor([0] * 20 + [2] * 3 + [5]).reshape(2, 3, 4)
    weights = class_weights(target, 12)
    expected = [0.0] * 12
    expected[0] = 1 / (math.log(20) + 1)  # 0.25026...
    expected[2] = 1 / (math.log(3) + 1)  # 0.47650...
    expected[5] = 1.0  # ln 1 = 0
    assert weights.shape == (12,)
    assert torch.allclose(weights, torch.tensor(expected), atol=1e-7)
    assert abs(float(weights[0]) - 0.250259) < 1e-5


def test_weighted_nll_is_the_weighted_mean_of_minus_log_p() -> None:
    # Three voxels (B=1, X=3, Y=Z=1), two classes.
    probabilities = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.0, 1.0]]).T.reshape(1, 2, 3, 1, 1)
    target = torch.tensor([0, 0, 1]).reshape(1, 3, 1, 1)
    weights = torch.tensor([0.5, 2.0])
    expected = (0.5 * -math.log(0.9) + 0.5 * -math.log(0.2) + 2.0 * -math.log(1.0)) / (0.5 + 0.5 + 2.0)
    assert abs(float(weighted_nll(probabilities, target, weights)) - expected) < 1e-6


def test_voxel_weights_multiply_the_class_weights() -> None:
    # The same three voxels; the second is unknown in the input and weighs 3 times more.
    probabilities = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.0, 1.0]]).T.reshape(1, 2, 3, 1, 1)
    target = torch.tensor([0, 0, 1]).reshape(1, 3, 1, 1)
    weights = torch.tensor([0.5, 2.0])
    voxel_weight = torch.tensor([1.0, 3.0, 1.0]).reshape(1, 3, 1, 1)
    expected = (0.5 * -math.log(0.9) + 1.5 * -math.log(0.2) + 2.0 * -math.log(1.0)) / (0.5 + 1.5 + 2.0)
    assert abs(float(weighted_nll(probabilities, target, weights, voxel_weight)) - expected) < 1e-6
    ones = torch.ones_like(voxel_weight)
    assert abs(float(weighted_nll(probabilities, target, weights, ones))
               - float(weighted_nll(probabilities, target, weights))) < 1e-6


def test_a_zero_probability_is_clamped_not_infinite() -> None:
    probabilities = torch.tensor([[1.0, 0.0]]).T.reshape(1, 2, 1, 1, 1)
    target = torch.ones(1, 1, 1, 1, dtype=torch.long)
    loss = weighted_nll(probabilities, target, torch.tensor([1.0, 1.0]))
    assert abs(float(loss) + math.log(PROBABILITY_FLOOR)) < 1e-4  # -ln(1e-7) = 16.118


def test_gan_losses_are_non_saturating_bce() -> None:
    logits = torch.tensor([0.0, 2.0])
    expected_g = (math.log(2) + math.log(1 + math.exp(-2.0))) / 2  # -log sigmoid(x)
    assert abs(float(generator_gan_loss(logits)) - expected_g) < 1e-6
    real, fake = torch.tensor([3.0]), torch.tensor([-1.0])
    expected_d = 0.5 * (math.log(1 + math.exp(-3.0)) + math.log(1 + math.exp(-1.0)))
    assert abs(float(discriminator_gan_loss(real, fake)) - expected_d) < 1e-6
