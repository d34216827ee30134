"""Convolution units of the authors' network: gated and plain 3-D convolutions and Res3D blocks.

Every unit pads to keep the size ("same" padding, dilation * (k - 1) / 2) and has no bias, as in
the authors' code. A gated unit computes act(conv_f(x)) * sigmoid(conv_g(x)) and then instance
norm; a plain unit computes act(norm(conv(x))). Instance norm has neither affine parameters nor
running statistics, so train and eval modes compute the same thing.

Inference (no autograd) takes a faster path with the same arithmetic: channels-last tensors,
oneDNN convolutions also for the small channel counts that torch's heuristic (tuned for 2-D)
sends to its slow reference kernel, and in-place activations and norms, because on a 2-core CPU
each fresh 64^3 x C tensor costs page faults that take as long as the arithmetic on it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

LEAKY_SLOPE = 0.2
NORM_EPS = 1e-5
# Inference runs channels-last (N, X, Y, Z, C in memory): oneDNN's native layout, no reorders.
CHANNELS_LAST = torch.channels_last_3d


def same_padding(kernel_size: int, dilation: int = 1) -> int:
    return dilation * (kernel_size - 1) // 2


def instance_norm(channels: int) -> nn.InstanceNorm3d:
    return nn.InstanceNorm3d(channels, affine=False, track_running_stats=False, eps=NORM_EPS)


def leaky_relu() -> nn.LeakyReLU:
    return nn.LeakyReLU(LEAKY_SLOPE, inplace=False)


def _probe_onednn() -> bool:
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        x = torch.ones(1, 1, 4, 4, 4)
        y = torch.ops.aten.mkldnn_convolution(x, torch.ones(1, 1, 3, 3, 3), None, [1] * 3, [1] * 3, [1] * 3, 1)
        return bool(abs(float(y[0, 0, 1, 1, 1]) - 27.0) < 1e-4)
    except (RuntimeError, AttributeError):
        return False


_ONEDNN = _probe_onednn()
_fast_inference = True


def set_fast_inference(enabled: bool) -> None:
    """Switch the inference fast path off (the plain module forward) or back on, e.g. to compare."""
    global _fast_inference
    _fast_inference = bool(enabled)


def inference_path(x: torch.Tensor) -> bool:
    """True when no gradient is needed: in-place ops and forced oneDNN are then safe."""
    return _fast_inference and not torch.is_grad_enabled() and x.device.type == "cpu" and x.dtype == torch.float32


def conv3d(x: torch.Tensor, conv: nn.Conv3d, weight: torch.Tensor | None = None) -> torch.Tensor:
    """`conv` applied to `x` (optionally with another weight of the same geometry)."""
    weight = conv.weight if weight is None else weight
    padding = conv.padding
    if conv.padding_mode == "replicate" and any(padding):
        p = padding[0]
        x = F.pad(x, (p, p, p, p, p, p), mode="replicate")
        padding = (0, 0, 0)
    if _ONEDNN and inference_path(x) and x.shape[0] == 1:
        if not x.is_contiguous(memory_format=CHANNELS_LAST):
            x = x.contiguous()
        return torch.ops.aten.mkldnn_convolution(
            x, weight.contiguous(), conv.bias, list(padding), list(conv.stride), list(conv.dilation), 1
        )
    return F.conv3d(x, weight, conv.bias, conv.stride, padding, conv.dilation)


def instance_norm_(x: torch.Tensor) -> torch.Tensor:
    """In-place instance norm (inference only): per sample and channel, over the spatial dims."""
    var, mean = torch.var_mean(x, dim=(2, 3, 4), keepdim=True, correction=0)
    return x.sub_(mean).mul_(torch.rsqrt(var.add_(NORM_EPS)))


def _conv3d_module(in_channels: int, out_channels: int, kernel_size: int, stride: int, dilation: int,
                   padding_mode: str, bias: bool = False) -> nn.Conv3d:
    return nn.Conv3d(
        in_channels, out_channels, kernel_size, stride=stride, padding=same_padding(kernel_size, dilation),
        dilation=dilation, bias=bias, padding_mode=padding_mode,
    )


class GatedConv3d(nn.Module):
    """Gated convolution (Yu et al. 2019, FreeGated): the gate learns where features are valid,
    so the unknown mask is not washed out by repeated convolutions."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 dilation: int = 1, padding_mode: str = "zeros", activate: bool = True,
                 normalize: bool = True) -> None:
        super().__init__()
        self.feature = _conv3d_module(in_channels, out_channels, kernel_size, stride, dilation, padding_mode)
        self.gate = _conv3d_module(in_channels, out_channels, kernel_size, stride, dilation, padding_mode)
        self.activation = leaky_relu() if activate else None
        self.norm = instance_norm(out_channels) if normalize else None
        # The authors' initialisation: features scaled for what follows them, gates for a sigmoid.
        gain = nn.init.calculate_gain("leaky_relu", LEAKY_SLOPE) if activate else 1.0
        nn.init.xavier_normal_(self.feature.weight, gain=gain)
        nn.init.xavier_uniform_(self.gate.weight, gain=1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if inference_path(x):
            return self._infer(x)
        features = conv3d(x, self.feature)
        if self.activation is not None:
            features = self.activation(features)
        out = features * torch.sigmoid(conv3d(x, self.gate))
        return self.norm(out) if self.norm is not None else out

    def _infer(self, x: torch.Tensor) -> torch.Tensor:
        features = conv3d(x, self.feature)
        gate = conv3d(x, self.gate)
        if self.activation is not None:
            F.leaky_relu_(features, LEAKY_SLOPE)
        features.mul_(gate.sigmoid_())
        del gate
        return instance_norm_(features) if self.norm is not None else features


class PlainConv3d(nn.Module):
    """conv, then instance norm, then LeakyReLU: the ungated unit of the `base` variant."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 dilation: int = 1, padding_mode: str = "zeros", activate: bool = True,
                 normalize: bool = True) -> None:
        super().__init__()
        self.conv = _conv3d_module(in_channels, out_channels, kernel_size, stride, dilation, padding_mode)
        self.norm = instance_norm(out_channels) if normalize else None
        self.activation = leaky_relu() if activate else None
        nn.init.xavier_normal_(self.conv.weight, gain=nn.init.calculate_gain("leaky_relu", LEAKY_SLOPE))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fast = inference_path(x)
        x = conv3d(x, self.conv)
        if self.norm is not None:
            x = instance_norm_(x) if fast else self.norm(x)
        if self.activation is not None:
            x = F.leaky_relu_(x, LEAKY_SLOPE) if fast else self.activation(x)
        return x


def conv_unit(gated: bool, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
              dilation: int = 1, padding_mode: str = "zeros", activate: bool = True,
              normalize: bool = True) -> nn.Module:
    unit = GatedConv3d if gated else PlainConv3d
    return unit(in_channels, out_channels, kernel_size, stride=stride, dilation=dilation,
                padding_mode=padding_mode, activate=activate, normalize=normalize)


class NormAct(nn.Module):
    """Instance norm then LeakyReLU (in place when no gradient is needed)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = instance_norm(channels)
        self.activation = leaky_relu()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if inference_path(x):
            return F.leaky_relu_(instance_norm_(x), LEAKY_SLOPE)
        return self.activation(self.norm(x))


class Res3D(nn.Module):
    """The authors' ResSSC without the 1x1 shortcut: `convs` k3 convolutions; when the channel
    count changes, the first of them converts (then norm and act) and the shortcut starts from
    its output. Output: act(norm(c + convs(c)))."""

    def __init__(self, gated: bool, in_channels: int, out_channels: int, convs: int) -> None:
        super().__init__()
        if convs < 1 or (in_channels != out_channels and convs < 2):
            raise ValueError(f"Res3D needs at least one convolution after the conversion (got {convs})")
        self.conversion: nn.Module | None = None
        if in_channels != out_channels:
            self.conversion = nn.Sequential(
                conv_unit(gated, in_channels, out_channels, 3, activate=False, normalize=False),
                NormAct(out_channels),
            )
            convs -= 1
        middle: list[nn.Module] = []
        for index in range(convs):
            middle.append(conv_unit(gated, out_channels, out_channels, 3, activate=False, normalize=False))
            if index + 1 < convs:
                middle.append(NormAct(out_channels))
        self.middle = nn.Sequential(*middle)
        self.output = NormAct(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.conversion(x) if self.conversion is not None else x
        residual = self.middle(shortcut)
        if inference_path(residual):
            return self.output(residual.add_(shortcut))
        return self.output(shortcut + residual)
