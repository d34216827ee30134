"""The completion network (the generator). Architectures (`network.arch`, `ARCHS`): `scfusion`, the
authors' SCFusion encoder with a width multiplier and the paper's ablation variants (DESIGN.md
section 5.4), and the CPU-sized `unet3d` and `plan2d` (completion/light.py); `build_network`
makes any of them.

Variants of the `scfusion` arch:

- `base`: plain convolutions, occupancy input only (1 channel);
- `gated`: gated convolutions, occupancy and unknown mask (2 channels);
- `full`: the `gated` generator, trained with a discriminator (the generator is identical).

Input (B, C_in, X, Y, Z) with every side even; output the 12-class softmax, same size.
Without autograd and for a batch of one, the forward takes a fast path with the same arithmetic
(channels-last oneDNN convolutions, in-place ops, the chunked head; see layers.py and
chunked_head.py); training uses the plain modules.
"""

from __future__ import annotations

import torch
from torch import nn

from scfusion_ti.completion.chunked_head import chunked_head_softmax
from scfusion_ti.completion.layers import CHANNELS_LAST, NormAct, Res3D, conv3d, conv_unit, inference_path
from scfusion_ti.completion.light import LIGHT_ARCHS
from scfusion_ti.labels import NUM_CLASSES

VARIANTS: tuple[str, ...] = ("base", "gated", "full")
PAPER_ARCH = "scfusion"
ARCHS: tuple[str, ...] = (PAPER_ARCH, *LIGHT_ARCHS)
# The width each arch trains at unless told: the paper's encoder at 0.375 (its shipped weights).
DEFAULT_WIDTHS: dict[str, float] = {PAPER_ARCH: 0.375, **{arch: 1.0 for arch in LIGHT_ARCHS}}
# The main path pads by replication, the Res3D blocks and the plain branch by zeros (authors' code).
_MAIN_PADDING = "replicate"


def check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"unknown network variant '{variant}' (expected one of {', '.join(VARIANTS)})")


def input_channels(variant: str) -> int:
    check_variant(variant)
    return 1 if variant == "base" else 2


def scaled(channels: int, width: float) -> int:
    """A layer's channel count at this width multiplier: rounded, at least 1."""
    if width <= 0:
        raise ValueError(f"width must be > 0 (got {width})")
    return max(1, int(round(channels * width)))


def check_arch(arch: str, variant: str) -> None:
    """A ValueError unless `arch` is known and takes `variant` (the light archs: gated only, both
    input channels; `full`'s discriminator trains the paper's generator)."""
    if arch not in ARCHS:
        raise ValueError(f"unknown network arch '{arch}' (expected one of {', '.join(ARCHS)})")
    check_variant(variant)
    if arch != PAPER_ARCH and variant != "gated":
        raise ValueError(f"arch '{arch}' takes variant 'gated' (its 2 input channels), not '{variant}'")


def build_network(arch: str = PAPER_ARCH, variant: str = "gated", width: float | None = None,
                  **arch_options: int) -> nn.Module:
    """A freshly initialised network of `arch` (width None: the arch's DEFAULT_WIDTHS); every
    network has .arch, .variant, .width, .in_channels, .num_classes and .arch_options (what else
    its shape needs, recorded in checkpoints: plan2d's `height`)."""
    check_arch(arch, variant)
    width = DEFAULT_WIDTHS[arch] if width is None else width
    if arch == PAPER_ARCH:
        return CompletionNet(variant, width)
    return LIGHT_ARCHS[arch](width, **arch_options)


class CompletionNet(nn.Module):
    arch = PAPER_ARCH

    @property
    def arch_options(self) -> dict[str, int]:
        return {}

    def __init__(self, variant: str = "gated", width: float = 1.0, num_classes: int = NUM_CLASSES) -> None:
        super().__init__()
        check_variant(variant)
        self.variant = variant
        self.width = float(width)
        self.in_channels = input_channels(variant)
        self.num_classes = num_classes
        gated = variant != "base"
        c16, c32, c64, c128 = (scaled(c, width) for c in (16, 32, 64, 128))

        def unit(cin: int, cout: int, k: int, **kwargs) -> nn.Module:
            return conv_unit(gated, cin, cout, k, padding_mode=_MAIN_PADDING, **kwargs)

        self.stem = nn.Sequential(
            unit(self.in_channels, c16, 7, stride=2),  # to half resolution
            Res3D(gated, c16, c32, convs=3),
            unit(c32, c64, 3),
        )
        # Two parallel k3 convolutions, added, then norm and act.
        self.branch_conv = unit(c64, c64, 3)
        self.branch_plain = nn.Conv3d(c64, c64, 3, padding=1, bias=True)
        self.merge = NormAct(c64)
        self.stages = nn.ModuleList(
            nn.Sequential(unit(c64, c64, 3, dilation=dilation), Res3D(gated, c64, c64, convs=1))
            for dilation in (1, 2, 2)
        )
        self.upsample = nn.ConvTranspose3d(3 * c64, c64, 4, stride=2, padding=1, bias=False)
        self.head = nn.Sequential(
            unit(c64 + self.in_channels, c128, 1),
            unit(c128, c128, 1),
            unit(c128, num_classes, 1, activate=False, normalize=False),
        )
        nn.init.xavier_normal_(self.branch_plain.weight, gain=nn.init.calculate_gain("leaky_relu", 0.2))
        nn.init.zeros_(self.branch_plain.bias)
        nn.init.xavier_normal_(self.upsample.weight, gain=1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, X, Y, Z) -> (B, num_classes, X, Y, Z) softmax probabilities."""
        if x.dim() != 5 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, X, Y, Z) input, got {tuple(x.shape)}")
        if any(side % 2 for side in x.shape[2:]):
            raise ValueError(f"every spatial side must be even (got {tuple(x.shape[2:])})")
        if inference_path(x) and x.shape[0] == 1:
            x = x.contiguous(memory_format=CHANNELS_LAST)
        h = self.stem(x)
        branches = self.branch_conv(h)
        plain = conv3d(h, self.branch_plain)
        h = self.merge(branches.add_(plain) if inference_path(plain) else branches + plain)
        stage_outputs = []
        for stage in self.stages:
            h = stage(h)
            stage_outputs.append(h)
        up = self.upsample(torch.cat(stage_outputs, dim=1))
        if inference_path(up) and up.shape[0] == 1:
            return chunked_head_softmax(self.head, (up, x))
        return torch.softmax(self.head(torch.cat((up, x), dim=1)), dim=1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
