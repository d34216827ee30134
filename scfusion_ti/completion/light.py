"""Completion networks sized for a 2-core CPU (DESIGN.md section 5.4, docs/RESULTS.md "A network
sized for this CPU"): at most 5 GFLOP per 64^3 box against the paper's encoder's 29.7.

- `unet3d`: a 3-D UNet-lite. A 2x2x2 space-to-depth stem takes the box to 32^3 (8x fewer voxels
  for the same receptive field), an encoder of 3^3 convolutions at 32^3, 16^3 and 8^3 (dilated at
  8^3 for context), strided 2^3 convolutions down and transposed 2^3 ones up with additive skips,
  and a thin full-resolution head: depth-to-space back to 64^3, concatenated with the 2 input
  channels, two 1x1x1 convolutions.
- `plan2d`: a floor-plan 2-D UNet (LMSCNet's idea): the height axis becomes channels, a 2-D UNet
  runs over the x-z plan at 64^2, 32^2 and 16^2, a 1x1 convolution gives every height 8 features
  back, and the same thin 3-D head as `unet3d` labels each voxel.

Both take the `gated` variant's 2 input channels (occupancy, unknown mask) and return the 12-class
softmax of the same size. Norms are batch norms: unlike instance norm their inference statistics do
not depend on the box, so crops in training and whole boxes at run time see the same
normalisation (and `fold_batch_norms` folds them into the convolutions for inference).
The map frame is y up: axis 2 of (B, C, X, Y, Z) is height.
"""

from __future__ import annotations

import torch
from torch import nn

from scfusion_ti.completion.layers import conv3d, inference_path
from scfusion_ti.labels import NUM_CLASSES

LEAKY_SLOPE = 0.2
IN_CHANNELS = 2  # occupancy, unknown mask
HEAD_FEATURES = 8  # features per full-resolution voxel that the thin head gets from the coarse network
HEAD_HIDDEN = 16


def _scaled(channels: int, width: float) -> int:
    if width <= 0:
        raise ValueError(f"width must be > 0 (got {width})")
    return max(4, int(round(channels * width)))


def _act() -> nn.Module:
    return nn.LeakyReLU(LEAKY_SLOPE, inplace=True)


class Conv3d(nn.Conv3d):
    """nn.Conv3d whose batch-of-one inference goes to oneDNN: torch's heuristic sends a single box
    with few channels to its slow reference kernel (4x slower here; layers.conv3d)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if inference_path(x) and x.shape[0] == 1:
            return conv3d(x, self)
        return super().forward(x)


class ConvBN3d(nn.Sequential):
    """conv 3^3 (or k) -> batch norm -> LeakyReLU; size kept ('same' zero padding) unless strided."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, dilation: int = 1, act: bool = True,
                 stride: int = 1) -> None:
        layers: list[nn.Module] = [Conv3d(cin, cout, kernel, stride=stride, padding=dilation * (kernel - 1) // 2,
                                          dilation=dilation, bias=False), nn.BatchNorm3d(cout)]
        super().__init__(*layers, *([_act()] if act else []))


class ConvBN2d(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int = 3, dilation: int = 1, stride: int = 1,
                 act: bool = True) -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, kernel, stride=stride,
                                             padding=dilation * (kernel - 1) // 2, dilation=dilation, bias=False),
                                   nn.BatchNorm2d(cout)]
        super().__init__(*layers, *([_act()] if act else []))


class Residual(nn.Module):
    """act(x + body(x)) where body ends without activation."""

    def __init__(self, body: nn.Module) -> None:
        super().__init__()
        self.body = body
        self.act = _act()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.body(x))


def res_block3d(channels: int, dilation: int = 1) -> Residual:
    return Residual(nn.Sequential(ConvBN3d(channels, channels, 3, dilation),
                                  ConvBN3d(channels, channels, 3, dilation, act=False)))


def res_block2d(channels: int, dilation: int = 1) -> Residual:
    return Residual(nn.Sequential(ConvBN2d(channels, channels, 3, dilation),
                                  ConvBN2d(channels, channels, 3, dilation, act=False)))


def space_to_depth3d(x: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """(B, C, X, Y, Z) -> (B, C * f^3, X / f, Y / f, Z / f)."""
    b, c, sx, sy, sz = x.shape
    f = factor
    x = x.reshape(b, c, sx // f, f, sy // f, f, sz // f, f)
    return x.permute(0, 1, 3, 5, 7, 2, 4, 6).reshape(b, c * f ** 3, sx // f, sy // f, sz // f)


def depth_to_space3d(x: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """The inverse of space_to_depth3d."""
    b, c, sx, sy, sz = x.shape
    f = factor
    x = x.reshape(b, c // f ** 3, f, f, f, sx, sy, sz)
    return x.permute(0, 1, 5, 2, 6, 3, 7, 4).reshape(b, c // f ** 3, sx * f, sy * f, sz * f)


class ThinHead(nn.Module):
    """Per full-resolution voxel: HEAD_FEATURES coarse features and the 2 input channels -> 12 logits."""

    def __init__(self, num_classes: int) -> None:
        super().__init__()
        self.hidden = Conv3d(HEAD_FEATURES + IN_CHANNELS, HEAD_HIDDEN, 1)
        self.act = _act()
        self.out = Conv3d(HEAD_HIDDEN, num_classes, 1)

    def forward(self, features: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.act(self.hidden(torch.cat((features, x), dim=1))))


class _LightNet(nn.Module):
    """What the rest of the code reads of a completion network: arch, variant, width, in_channels."""

    arch = ""
    variant = "gated"  # both input channels, no discriminator

    @property
    def arch_options(self) -> dict[str, int]:
        """What besides width fixes the weights' shapes (recorded in checkpoints)."""
        return {}

    def __init__(self, width: float, num_classes: int) -> None:
        super().__init__()
        self.width = float(width)
        self.in_channels = IN_CHANNELS
        self.num_classes = num_classes

    def _check(self, x: torch.Tensor, multiple: int) -> None:
        if x.dim() != 5 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, X, Y, Z) input, got {tuple(x.shape)}")
        if any(side % multiple for side in x.shape[2:]):
            raise ValueError(f"every spatial side must be a multiple of {multiple} (got {tuple(x.shape[2:])})")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 2, X, Y, Z) -> (B, num_classes, X, Y, Z) softmax probabilities."""
        return torch.softmax(self.logits(x), dim=1)

    def logits(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - each arch defines it
        raise NotImplementedError


class UNet3DLite(_LightNet):
    arch = "unet3d"
    SIDE_MULTIPLE = 8  # space-to-depth 2, then two 2x downsamplings

    def __init__(self, width: float = 1.0, num_classes: int = NUM_CLASSES) -> None:
        super().__init__(width, num_classes)
        c1, c2, c3 = (_scaled(c, width) for c in (16, 32, 64))
        self.stem = ConvBN3d(IN_CHANNELS * 8, c1)
        self.enc1 = res_block3d(c1)
        self.down1 = ConvBN3d(c1, c2, 2, stride=2)
        self.enc2 = res_block3d(c2)
        self.down2 = ConvBN3d(c2, c3, 2, stride=2)
        self.bottleneck = nn.Sequential(res_block3d(c3, 1), res_block3d(c3, 2))
        self.up2 = nn.ConvTranspose3d(c3, c2, 2, stride=2, bias=False)
        self.dec2 = res_block3d(c2)
        self.up1 = nn.ConvTranspose3d(c2, c1, 2, stride=2, bias=False)
        self.dec1 = ConvBN3d(c1, c1)
        self.to_fine = Conv3d(c1, HEAD_FEATURES * 8, 1)
        self.head = ThinHead(num_classes)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x, self.SIDE_MULTIPLE)
        s1 = self.enc1(self.stem(space_to_depth3d(x)))  # 1/2
        s2 = self.enc2(self.down1(s1))  # 1/4
        h = self.bottleneck(self.down2(s2))  # 1/8
        h = self.dec2(self.up2(h) + s2)
        h = self.dec1(self.up1(h) + s1)
        return self.head(depth_to_space3d(self.to_fine(h)), x)


class PlanUNet2D(_LightNet):
    """Needs the boxes' height fixed at construction (`height`, the sub-map side in y)."""

    arch = "plan2d"
    SIDE_MULTIPLE = 4  # in x and z: two 2x downsamplings of the plan

    def __init__(self, width: float = 1.0, num_classes: int = NUM_CLASSES, height: int = 64) -> None:
        super().__init__(width, num_classes)
        if height <= 0 or height % 2:
            raise ValueError(f"height must be even and positive (got {height})")
        self.height = int(height)
        c1, c2, c3 = (_scaled(c, width) for c in (48, 96, 128))
        self.stem = ConvBN2d(IN_CHANNELS * height, c1)
        self.enc1 = res_block2d(c1)
        self.down1 = ConvBN2d(c1, c2, 3, stride=2)
        self.enc2 = res_block2d(c2)
        self.down2 = ConvBN2d(c2, c3, 3, stride=2)
        self.bottleneck = nn.Sequential(res_block2d(c3, 1), res_block2d(c3, 2))
        self.up2 = nn.ConvTranspose2d(c3, c2, 2, stride=2, bias=False)
        self.dec2 = res_block2d(c2)
        self.up1 = nn.ConvTranspose2d(c2, c1, 2, stride=2, bias=False)
        self.dec1 = ConvBN2d(c1, c1)
        self.to_fine = nn.Conv2d(c1, HEAD_FEATURES * height, 1)
        self.head = ThinHead(num_classes)

    @property
    def arch_options(self) -> dict[str, int]:
        return {"height": self.height}

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x, 2)
        b, c, sx, sy, sz = x.shape
        if sy != self.height or sx % self.SIDE_MULTIPLE or sz % self.SIDE_MULTIPLE:
            raise ValueError(f"plan2d network built for height {self.height} and x, z multiples of "
                             f"{self.SIDE_MULTIPLE}, got {tuple(x.shape[2:])}")
        plan = x.permute(0, 1, 3, 2, 4).reshape(b, c * sy, sx, sz)  # heights as channels
        s1 = self.enc1(self.stem(plan))
        s2 = self.enc2(self.down1(s1))
        h = self.bottleneck(self.down2(s2))
        h = self.dec2(self.up2(h) + s2)
        h = self.dec1(self.up1(h) + s1)
        fine = self.to_fine(h).reshape(b, HEAD_FEATURES, sy, sx, sz).permute(0, 1, 3, 2, 4)
        return self.head(fine, x)


def fold_batch_norm(conv: nn.Module, norm: nn.Module) -> nn.Module:
    """A new convolution of conv's class (with bias) computing norm(conv(x)) as in eval mode: the
    norm's running statistics (and affine parameters, if any) folded into weights and bias."""
    scale = 1.0 / torch.sqrt(norm.running_var + norm.eps)
    if norm.affine:
        scale = norm.weight * scale
    shift = norm.bias if norm.affine else torch.zeros_like(norm.running_mean)
    folded = type(conv)(conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
                        padding=conv.padding, dilation=conv.dilation, groups=conv.groups, bias=True)
    with torch.no_grad():
        folded.weight.copy_(conv.weight * scale.reshape((-1,) + (1,) * (conv.weight.dim() - 1)))
        bias = conv.bias if conv.bias is not None else torch.zeros_like(norm.running_mean)
        folded.bias.copy_((bias - norm.running_mean) * scale + shift)
    return folded


def fold_batch_norms(network: nn.Module) -> nn.Module:
    """Each conv -> batch norm pair of a ConvBN block replaced by one conv with the norm folded into
    its weights and bias (eval-mode arithmetic, up to float rounding); in place, returns `network`."""
    for module in network.modules():
        if isinstance(module, (ConvBN3d, ConvBN2d)) and isinstance(module[1], (nn.BatchNorm3d, nn.BatchNorm2d)):
            module[0] = fold_batch_norm(module[0], module[1])
            module[1] = nn.Identity()
    return network


def _channel_map(old: int, new: int, generator: torch.Generator) -> torch.Tensor:
    """Net2WiderNet's mapping of a layer's `new` channels to its `old` ones: the old ones first,
    then copies of old channels drawn at random (each at most once while there are enough)."""
    extra = new - old
    if extra <= old:
        copies = torch.randperm(old, generator=generator)[:extra]
    else:
        copies = torch.randint(old, (extra,), generator=generator)
    return torch.cat((torch.arange(old), copies))


def _split_fractions(shape: torch.Size, in_axis: int, in_map: torch.Tensor, old_in: int, noise: float,
                     generator: torch.Generator) -> torch.Tensor:
    """Per weight element, the share of the old weight a copy of its input channel takes: random
    around 1 / copies, summing to 1 over the copies of each input channel (so the widened layer
    computes the same). Random per element: with equal shares the copies would get the same
    gradients (Adam's step is scale-free) and stay copies."""
    shares = 1.0 + noise * torch.randn(shape, generator=generator)
    shares = shares.clamp_min(0.1)
    totals = torch.zeros(shape[:in_axis] + (old_in,) + shape[in_axis + 1:]).index_add_(in_axis, in_map, shares)
    return shares / totals.index_select(in_axis, in_map)


def widen(source: _LightNet, width: float, noise: float = 0.1, seed: int = 0) -> _LightNet:
    """A wider network of source's arch that computes what `source` computes (up to float rounding,
    in eval and in train mode): every layer's channels are the old ones and random copies of them
    (Net2WiderNet, Chen et al. 2016), each consumer splitting an input's weight among its copies.
    For growing a trained network into a larger one that trains on from there."""
    if width < source.width:
        raise ValueError(f"widen makes networks wider: width {width:g} < {source.width:g}")
    target = type(source)(width, source.num_classes, **source.arch_options)
    generator = torch.Generator().manual_seed(seed)
    maps: dict[tuple[int, int], torch.Tensor] = {}

    def channel_map(old: int, new: int) -> torch.Tensor:
        if old == new:
            return torch.arange(old)
        if (old, new) not in maps:  # one map per channel count: a level's tensors stay copies of one another
            maps[(old, new)] = _channel_map(old, new, generator)
        return maps[(old, new)]

    old_modules = dict(source.named_modules())
    with torch.no_grad():
        for name, new in target.named_modules():
            old = old_modules[name]
            if isinstance(new, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
                transposed = isinstance(new, (nn.ConvTranspose2d, nn.ConvTranspose3d))
                in_axis, out_axis = (0, 1) if transposed else (1, 0)
                in_map = channel_map(old.in_channels, new.in_channels)
                out_map = channel_map(old.out_channels, new.out_channels)
                weight = old.weight.index_select(out_axis, out_map).index_select(in_axis, in_map)
                new.weight.copy_(weight * _split_fractions(weight.shape, in_axis, in_map, old.in_channels,
                                                           noise, generator))
                if new.bias is not None:
                    new.bias.copy_(old.bias.index_select(0, out_map))
            elif isinstance(new, (nn.BatchNorm2d, nn.BatchNorm3d)):
                out_map = channel_map(old.num_features, new.num_features)
                for key in ("weight", "bias", "running_mean", "running_var"):
                    getattr(new, key).copy_(getattr(old, key).index_select(0, out_map))
                new.num_batches_tracked.copy_(old.num_batches_tracked)
    return target


LIGHT_ARCHS: dict[str, type[_LightNet]] = {UNet3DLite.arch: UNet3DLite, PlanUNet2D.arch: PlanUNet2D}
