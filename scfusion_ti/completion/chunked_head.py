"""The network's 1x1x1 head evaluated in chunks of voxels, for inference.

The head works at full resolution (64^3 voxels x up to 128 channels), where the arithmetic is
small and the memory traffic is not: a module-by-module forward streams about a dozen 64^3 x C
tensors through memory, allocating each. Here each layer is one pass over cache-sized blocks of
voxel rows that does the product, the gating and the statistics for instance norm together, and
stores only the layer's pre-norm output once; the next pass normalises it block by block.
The result equals the module-by-module forward up to float rounding.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from scfusion_ti.completion.layers import CHANNELS_LAST, LEAKY_SLOPE, NORM_EPS, GatedConv3d, PlainConv3d

CHUNK_VOXELS = 4096


class _Pointwise:
    """One 1x1x1 unit as (C_in, C_out) matrices acting on (voxels, C_in) blocks."""

    def __init__(self, unit: nn.Module) -> None:
        if not isinstance(unit, (GatedConv3d, PlainConv3d)):
            raise TypeError(f"not a head unit: {type(unit).__name__}")
        self.gated = isinstance(unit, GatedConv3d)
        convs = (unit.feature, unit.gate) if self.gated else (unit.conv,)
        if any(c.kernel_size != (1, 1, 1) or c.bias is not None for c in convs):
            raise ValueError("the chunked head needs bias-free 1x1x1 convolutions")
        # Separate products keep every operand contiguous, so the elementwise ops vectorise.
        self.weights = [c.weight.reshape(c.out_channels, c.in_channels) for c in convs]
        self.out_channels = convs[0].out_channels
        self.activate = unit.activation is not None
        self.normalize = unit.norm is not None
        self.mean: torch.Tensor | None = None
        self.inv_std: torch.Tensor | None = None

    def pre_norm(self, block: torch.Tensor, transposed: bool = False) -> torch.Tensor:
        """The value instance norm sees, act(f) * sigmoid(g) for gated, the conv for plain:
        (voxels, C_out), or (C_out, voxels) if `transposed`."""
        def product(weight: torch.Tensor) -> torch.Tensor:
            return weight @ block.t() if transposed else block @ weight.t()

        features = product(self.weights[0])
        if not self.gated:
            return features
        if self.activate:
            features = F.leaky_relu_(features, LEAKY_SLOPE)
        return features.mul_(torch.sigmoid_(product(self.weights[1])))

    def finish_(self, value: torch.Tensor) -> torch.Tensor:
        """Instance norm with the measured statistics (and, for plain units, the activation after it)."""
        if self.normalize:
            value = value.sub_(self.mean).mul_(self.inv_std)
        if not self.gated and self.activate:
            value = F.leaky_relu_(value, LEAKY_SLOPE)
        return value


class _ChannelMoments:
    """Per-channel mean and variance over all rows of many blocks: block sums in float32 (fast
    column reductions), running totals in float64."""

    def __init__(self, channels: int) -> None:
        self.count = 0
        self.total = torch.zeros(channels, dtype=torch.float64)
        self.total_sq = torch.zeros(channels, dtype=torch.float64)

    def add(self, block: torch.Tensor) -> None:
        self.count += block.shape[0]
        self.total += block.sum(dim=0)
        self.total_sq += (block * block).sum(dim=0)

    def mean_inv_std(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.total / self.count
        var = (self.total_sq / self.count - mean * mean).clamp_(min=0.0)
        return mean.float(), torch.rsqrt(var + NORM_EPS).float()


def _voxel_rows(t: torch.Tensor) -> torch.Tensor:
    """(1, C, X, Y, Z) as a (voxels, C) view, whatever the memory format."""
    if t.is_contiguous(memory_format=CHANNELS_LAST):
        return t.permute(0, 2, 3, 4, 1).reshape(-1, t.shape[1])
    return t.reshape(t.shape[1], -1).t()


def chunked_head_softmax(units: Sequence[nn.Module], inputs: Sequence[torch.Tensor]) -> torch.Tensor:
    """softmax(head(cat(inputs, dim=1))) for a batch of one, without materialising the concat.
    inputs: (1, C_i, X, Y, Z) tensors; the result is (1, C_out, X, Y, Z), contiguous."""
    if any(t.shape[0] != 1 for t in inputs):
        raise ValueError("the chunked head takes a batch of one")
    spatial = tuple(inputs[0].shape[2:])
    rows = [_voxel_rows(t) for t in inputs]
    total = rows[0].shape[0]
    chunks = [slice(start, min(start + CHUNK_VOXELS, total)) for start in range(0, total, CHUNK_VOXELS)]
    layers = [_Pointwise(u) for u in units]

    def first_block(part: slice) -> torch.Tensor:
        return torch.cat([r[part] for r in rows], dim=1)

    read = first_block
    for layer in layers[:-1]:
        if not layer.normalize:
            raise ValueError("only the head's last unit may skip instance norm")
        stored = torch.empty(total, layer.out_channels)
        moments = _ChannelMoments(layer.out_channels)
        for part in chunks:
            value = layer.pre_norm(read(part))
            moments.add(value)
            stored[part] = value
        layer.mean, layer.inv_std = moments.mean_inv_std()

        def read(part: slice, stored: torch.Tensor = stored, layer: _Pointwise = layer) -> torch.Tensor:
            return layer.finish_(stored[part])

    last = layers[-1]
    if last.normalize or (last.activate and not last.gated):
        raise ValueError("the head's last unit feeds the softmax directly")
    # Classes as rows: a softmax down 12 rows vectorises along the voxels, one along 12 columns does not.
    out = torch.empty(last.out_channels, total)
    for part in chunks:
        out[:, part] = torch.softmax(last.pre_norm(read(part), transposed=True), dim=0)
    return out.reshape(1, -1, *spatial)
