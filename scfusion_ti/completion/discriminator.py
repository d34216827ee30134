"""The training-only discriminator of the `full` variant: a spectral-norm 3-D PatchGAN
(authors' code: 64, 128, 256 channels with k4 s2, 512 with k4 s1, then 1; LeakyReLU 0.2 between).

It sees the 12-channel one-hot ground truth or the generator's softmax and returns one logit per
patch. Three stride-2 layers and two k4 s1 layers: an input side must be at least 24 voxels.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from scfusion_ti.completion.layers import LEAKY_SLOPE
from scfusion_ti.completion.network import scaled
from scfusion_ti.labels import NUM_CLASSES

MIN_SIDE = 24


def _sn_conv(in_channels: int, out_channels: int, stride: int, gain: float) -> nn.Module:
    conv = nn.Conv3d(in_channels, out_channels, 4, stride=stride, padding=1, bias=False)
    nn.init.xavier_normal_(conv.weight, gain=gain)
    return spectral_norm(conv)


class PatchDiscriminator(nn.Module):
    def __init__(self, width: float = 1.0, in_channels: int = NUM_CLASSES) -> None:
        super().__init__()
        self.width = float(width)
        channels = [in_channels] + [scaled(c, width) for c in (64, 128, 256, 512)]
        strides = (2, 2, 2, 1)
        gain = nn.init.calculate_gain("leaky_relu", LEAKY_SLOPE)
        layers: list[nn.Module] = []
        for cin, cout, stride in zip(channels[:-1], channels[1:], strides):
            layers += [_sn_conv(cin, cout, stride, gain), nn.LeakyReLU(LEAKY_SLOPE)]
        layers.append(_sn_conv(channels[-1], 1, 1, 1.0))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 12, X, Y, Z) class probabilities -> (B, 1, x, y, z) patch logits."""
        if x.dim() != 5 or min(x.shape[2:]) < MIN_SIDE:
            raise ValueError(
                f"discriminator input must be (B, C, X, Y, Z) with sides >= {MIN_SIDE}, got {tuple(x.shape)}"
            )
        return self.layers(x)
