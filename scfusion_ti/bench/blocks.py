"""CPU time of candidate network blocks, behind `scfusion speed blocks`: what each building block of a
cheap completion network costs at the size it would run at, fp32, forward and backward.

Every block is a small nn.Module built for a spatial side S and a channel count C (BLOCKS names and
describes them). Per block and size: the FLOPs of one batch-1 forward (convolutions, counted by
torch's FlopCounterMode), the parameters, the median forward time at the inference batch under
torch.inference_mode, and the median forward + backward time at the training batch (the backward
of the output's sum to the input and the weights), each with its ratio against the reference
block, the dense 3^3 convolution, of the same size, measured in the same run. The blocks of a size
are timed round-robin (one call of each per round), so a change in the machine's load reaches every
block alike.

Inference takes the product's path: every dense nn.Conv3d of a block goes through
completion.layers.conv3d, which forces oneDNN at batch 1 (torch's heuristic sends small-channel
batch-1 3-D convolutions to its slow reference kernel); grouped (depthwise) convolutions call
F.conv3d directly, since layers.conv3d asks oneDNN for groups=1; activations and instance norm run
in place where no gradient is needed, as in the product.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional

from scfusion_ti.errors import UserError

# torch loads only when the benchmark runs: the CLI imports this module at start-up.
if TYPE_CHECKING:
    import torch
    from torch import nn

REFERENCE = "dense3"
DEFAULT_CHANNELS = {64: 16, 32: 16, 16: 32, 8: 64}  # channels per side S, largest S first
LEAKY_SLOPE = 0.2
IN_CHANNELS = 2  # the sub-map's occupancy and unknown mask: the stems' input
MAX_GROUPS = 8

# name -> what the block computes (S: the side of its output, but of its input for s2d-stem, whose output is
# (S/2)^3; C: its channels).
BLOCKS: dict[str, str] = {
    REFERENCE: "Conv3d C->C 3^3 at S^3 (the reference)",
    "ddr-1d": "Conv3d C->C (1,1,3), then (1,3,1), then (3,1,1) at S^3 (DDRNet's decomposition)",
    "dw3-pw1": "depthwise Conv3d 3^3 (groups C) then pointwise Conv3d C->C 1^3 at S^3",
    "plan2d-stem": "Conv2d 2S->C 3x3 at S^2: the floor plan, the 2 input channels' heights as channels",
    "plan2d-conv3": "Conv2d C->C 3x3 at S^2",
    "s2d-stem": "2x2x2 space-to-depth, 2 channels at S^3 -> 16 at (S/2)^3, then Conv3d 16->C 3^3",
    "convT-up": "ConvTranspose3d C->C k2 s2, (S/2)^3 -> S^3",
    "nearest-up-conv3": "nearest upsample x2, (S/2)^3 -> S^3, then Conv3d C->C 3^3",
    "conv3-instnorm": "Conv3d C->C 3^3, InstanceNorm3d, LeakyReLU(0.2)",
    "conv3-groupnorm": "Conv3d C->C 3^3, GroupNorm (largest group count <= 8 dividing C), LeakyReLU(0.2)",
    "conv3-bn-train": "Conv3d C->C 3^3, BatchNorm3d in train mode (batch statistics), LeakyReLU(0.2)",
    "conv3-bn-folded": "Conv3d C->C 3^3 with the batch norm folded into weights and bias, LeakyReLU(0.2)",
}


@dataclass(frozen=True)
class BlockRow:
    """One block at one size: its counts and median times, and its ratios against the reference."""

    block: str
    size: int
    channels: int
    flops: int  # one forward of a batch-1 input; convolutions only
    parameters: int
    forward_ms: float  # median, at the inference batch, under torch.inference_mode
    forward_min_ms: float
    train_ms: float  # forward + backward, median, at the training batch
    train_min_ms: float
    forward_ratio: float  # forward_ms / the reference's forward_ms at this size
    train_ratio: float

    def gflops_per_s(self, batch: int) -> float:
        """Effective GFLOP/s of the forward at inference batch `batch`."""
        return self.flops * batch / (self.forward_ms * 1e6) if self.forward_ms > 0 else float("nan")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def default_channels(size: int) -> Optional[int]:
    """The channel count a network would have at side `size` (DEFAULT_CHANNELS), None off that list."""
    return DEFAULT_CHANNELS.get(size)


def group_count(channels: int) -> int:
    """GroupNorm's groups: the largest count <= min(MAX_GROUPS, channels) that divides `channels`."""
    return max(g for g in range(1, min(MAX_GROUPS, channels) + 1) if channels % g == 0)


def check_settings(sizes: Optional[list[int]], channels: Optional[int], batch: int, train_batch: int,
                   threads: int, repeats: int, warmup: int, blocks: Optional[list[str]]) -> list[tuple[int, int]]:
    """(side, channels) per size to time (default: DEFAULT_CHANNELS); a UserError for a setting that
    cannot be timed."""
    if threads < 1 or repeats < 1 or warmup < 0 or batch < 1 or train_batch < 1:
        raise UserError("speed blocks: --threads, --repeats, --batch and --train-batch >= 1, --warmup >= 0")
    if channels is not None and channels < 1:
        raise UserError(f"speed blocks: --channels must be >= 1 (got {channels})")
    unknown = [name for name in blocks or [] if name not in BLOCKS]
    if unknown:
        raise UserError(f"speed blocks: unknown block '{unknown[0]}' (one of {', '.join(BLOCKS)})")
    wanted = list(dict.fromkeys(sizes)) if sizes else list(DEFAULT_CHANNELS)
    bad = [s for s in wanted if s < 4 or s % 2]
    if bad:
        raise UserError(f"speed blocks: --size must be even and >= 4 (got {bad[0]})")
    if channels is None:
        missing = [s for s in wanted if default_channels(s) is None]
        if missing:
            raise UserError(f"speed blocks: --size {missing[0]} has no default channel count "
                            f"(defaults for {', '.join(str(s) for s in DEFAULT_CHANNELS)}); give --channels")
    return [(s, channels if channels is not None else DEFAULT_CHANNELS[s]) for s in wanted]


def blocks_to_time(names: Optional[list[str]]) -> list[str]:
    """The reference first, then the blocks named (default: all of BLOCKS) in BLOCKS' order."""
    wanted = set(names) if names else set(BLOCKS)
    return [REFERENCE] + [name for name in BLOCKS if name in wanted and name != REFERENCE]


def set_torch_threads(threads: int) -> tuple[str, int]:
    """torch's intra-op threads set to `threads`; returns (torch's version, the threads in effect)."""
    import torch

    torch.set_num_threads(threads)
    return torch.__version__, torch.get_num_threads()


def onednn_available() -> bool:
    import torch

    return bool(torch.backends.mkldnn.is_available())


def cpu_count() -> int:
    return os.cpu_count() or 1


# ---- the blocks ---------------------------------------------------------------------------------


def space_to_depth(x: torch.Tensor) -> torch.Tensor:
    """(B, C, X, Y, Z) -> (B, 8C, X/2, Y/2, Z/2): output channel c*8 + a*4 + b*2 + d at (i, j, k) is
    input channel c at (2i + a, 2j + b, 2k + d); the networks' own (completion/light.py)."""
    from scfusion_ti.completion.light import space_to_depth3d

    return space_to_depth3d(x)


def depth_to_space(x: torch.Tensor) -> torch.Tensor:
    """The inverse of space_to_depth: (B, 8C, X, Y, Z) -> (B, C, 2X, 2Y, 2Z)."""
    from scfusion_ti.completion.light import depth_to_space3d

    return depth_to_space3d(x)


def fold_batch_norm(conv: nn.Conv3d, norm: nn.BatchNorm3d) -> nn.Conv3d:
    """A new convolution (with bias) computing norm(conv(x)) as in eval mode (running statistics);
    the networks' own folding (completion/light.py), so the block times what the product runs."""
    from scfusion_ti.completion.light import fold_batch_norm as fold

    return fold(conv, norm)


_CLASSES: dict[str, type] = {}


def _module_classes() -> dict[str, type]:
    """The block modules, defined on first use (they subclass torch's, which loads only then)."""
    if _CLASSES:
        return _CLASSES
    import torch.nn.functional as F
    from torch import nn

    from scfusion_ti.completion import layers

    class Conv3d(nn.Conv3d):
        """nn.Conv3d whose forward goes through layers.conv3d (oneDNN at batch 1 without autograd);
        grouped convolutions call F.conv3d, as nn.Conv3d does."""

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            if self.groups != 1:
                return F.conv3d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
            return layers.conv3d(x, self)

    class LeakyReLU(nn.Module):
        """LeakyReLU(0.2), in place (safe for autograd with a positive slope), as in the product."""

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return F.leaky_relu_(x, LEAKY_SLOPE)

    class InstanceNorm(nn.InstanceNorm3d):
        """Instance norm without affine or running statistics; in place without autograd (the product's)."""

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return layers.instance_norm_(x) if layers.inference_path(x) else super().forward(x)

    class SpaceToDepthStem(nn.Module):
        def __init__(self, channels: int) -> None:
            super().__init__()
            self.conv = Conv3d(IN_CHANNELS * 8, channels, 3, padding=1, bias=False)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.conv(space_to_depth(x))

    class NearestUpConv(nn.Module):
        def __init__(self, channels: int) -> None:
            super().__init__()
            self.conv = Conv3d(channels, channels, 3, padding=1, bias=False)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))

    _CLASSES.update(Conv3d=Conv3d, LeakyReLU=LeakyReLU, InstanceNorm=InstanceNorm,
                    SpaceToDepthStem=SpaceToDepthStem, NearestUpConv=NearestUpConv)
    return _CLASSES


@dataclass
class Block:
    """A block's module and its input's shape without the batch."""

    name: str
    module: nn.Module
    input_shape: tuple[int, ...]

    def input(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        import torch

        return torch.randn((batch, *self.input_shape), generator=generator)


def build_block(name: str, size: int, channels: int) -> Block:
    """Block `name` (a key of BLOCKS) for output side `size` (input side for s2d-stem) and `channels`
    channels, freshly initialised from torch's global generator."""
    from torch import nn

    k = _module_classes()
    s, c, half = size, channels, size // 2
    cube = (c, s, s, s)

    def conv3(cin: int = c, cout: int = c, bias: bool = False) -> nn.Module:
        return k["Conv3d"](cin, cout, 3, padding=1, bias=bias)

    builders: dict[str, Callable[[], tuple[nn.Module, tuple[int, ...]]]] = {
        REFERENCE: lambda: (conv3(), cube),
        "ddr-1d": lambda: (nn.Sequential(k["Conv3d"](c, c, (1, 1, 3), padding=(0, 0, 1), bias=False),
                                         k["Conv3d"](c, c, (1, 3, 1), padding=(0, 1, 0), bias=False),
                                         k["Conv3d"](c, c, (3, 1, 1), padding=(1, 0, 0), bias=False)), cube),
        "dw3-pw1": lambda: (nn.Sequential(k["Conv3d"](c, c, 3, padding=1, groups=c, bias=False),
                                          k["Conv3d"](c, c, 1, bias=False)), cube),
        "plan2d-stem": lambda: (nn.Conv2d(IN_CHANNELS * s, c, 3, padding=1, bias=False), (IN_CHANNELS * s, s, s)),
        "plan2d-conv3": lambda: (nn.Conv2d(c, c, 3, padding=1, bias=False), (c, s, s)),
        "s2d-stem": lambda: (k["SpaceToDepthStem"](c), (IN_CHANNELS, s, s, s)),
        "convT-up": lambda: (nn.ConvTranspose3d(c, c, 2, stride=2, bias=False), (c, half, half, half)),
        "nearest-up-conv3": lambda: (k["NearestUpConv"](c), (c, half, half, half)),
        "conv3-instnorm": lambda: (nn.Sequential(conv3(), k["InstanceNorm"](c), k["LeakyReLU"]()), cube),
        "conv3-groupnorm": lambda: (nn.Sequential(conv3(), nn.GroupNorm(group_count(c), c), k["LeakyReLU"]()),
                                    cube),
        "conv3-bn-train": lambda: (nn.Sequential(conv3(), nn.BatchNorm3d(c), k["LeakyReLU"]()), cube),
        "conv3-bn-folded": lambda: (nn.Sequential(fold_batch_norm(conv3(), nn.BatchNorm3d(c).eval()),
                                                  k["LeakyReLU"]()), cube),
    }
    if name not in builders:
        raise UserError(f"speed blocks: unknown block '{name}' (one of {', '.join(BLOCKS)})")
    module, shape = builders[name]()
    return Block(name, module.train(), shape)


def forward_flops(block: Block) -> int:
    """FLOPs of one forward of a batch-1 input (torch's FlopCounterMode: convolutions and matmuls;
    under autograd, so that layers.conv3d takes F.conv3d, which the counter knows)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    x = block.input(1, torch.Generator().manual_seed(0))
    counter = FlopCounterMode(display=False)
    with torch.enable_grad(), counter:
        block.module(x)
    return int(counter.get_total_flops())


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---- timing -------------------------------------------------------------------------------------


def _inference_input(block: Block, batch: int, generator: torch.Generator, channels_last: bool) -> torch.Tensor:
    import torch

    x = block.input(batch, generator)
    if channels_last and x.dim() == 5:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    return x


def _forward_once(block: Block, x: torch.Tensor) -> float:
    import torch

    with torch.inference_mode():
        start = time.perf_counter()
        block.module(x)
        return (time.perf_counter() - start) * 1000


def _train_once(block: Block, x: torch.Tensor) -> float:
    x.grad = None
    block.module.zero_grad(set_to_none=True)
    start = time.perf_counter()
    block.module(x).sum().backward()
    return (time.perf_counter() - start) * 1000


def _round_robin(blocks: list[Block], inputs: list[torch.Tensor], once: Callable[[Block, torch.Tensor], float],
                 repeats: int, warmup: int) -> list[list[float]]:
    """ms per call of `once`, `repeats` rounds of every block after `warmup` untimed rounds."""
    for _ in range(warmup):
        for block, x in zip(blocks, inputs):
            once(block, x)
    times: list[list[float]] = [[] for _ in blocks]
    for _ in range(repeats):
        for index, (block, x) in enumerate(zip(blocks, inputs)):
            times[index].append(once(block, x))
    return times


def time_size(names: list[str], size: int, channels: int, batch: int, train_batch: int, repeats: int,
              warmup: int, channels_last: bool = False) -> list[BlockRow]:
    """The rows of blocks `names` (the first is the reference) at one size, timed round-robin:
    forward at `batch` under inference_mode, then forward + backward at `train_batch`."""
    import torch

    torch.manual_seed(0)
    blocks = [build_block(name, size, channels) for name in names]
    flops = [forward_flops(block) for block in blocks]
    generator = torch.Generator().manual_seed(0)
    inputs = [_inference_input(block, batch, generator, channels_last) for block in blocks]
    forward = _round_robin(blocks, inputs, _forward_once, repeats, warmup)
    del inputs
    train_inputs = [block.input(train_batch, generator).requires_grad_(True) for block in blocks]
    train = _round_robin(blocks, train_inputs, _train_once, repeats, warmup)
    del train_inputs
    reference_forward, reference_train = statistics.median(forward[0]), statistics.median(train[0])
    rows = []
    for block, count, f, t in zip(blocks, flops, forward, train):
        rows.append(BlockRow(block.name, size, channels, count, count_parameters(block.module),
                             statistics.median(f), min(f), statistics.median(t), min(t),
                             statistics.median(f) / reference_forward, statistics.median(t) / reference_train))
    return rows


def time_blocks(names: list[str], sizes: list[tuple[int, int]], batch: int, train_batch: int, repeats: int,
                warmup: int, channels_last: bool = False) -> Iterator[BlockRow]:
    """Every block of `names` at every (side, channels) of `sizes`, one size after another."""
    for size, channels in sizes:
        yield from time_size(names, size, channels, batch, train_batch, repeats, warmup, channels_last)


def table_header(batch: int) -> list[str]:
    """The markdown table's header lines; table_row gives its rows."""
    return [f"| block | S | C | MFLOP | parameters | fwd ms (batch {batch}) | fwd GFLOP/s | fwd+bwd ms "
            f"| fwd vs {REFERENCE} | fwd+bwd vs {REFERENCE} |", "|---|---|---|---|---|---|---|---|---|---|"]


def table_row(row: BlockRow, batch: int) -> str:
    """One row of the markdown table (forward at inference batch `batch`)."""
    return (f"| {row.block} | {row.size} | {row.channels} | {row.flops / 1e6:,.1f} | {row.parameters:,} | "
            f"{_ms(row.forward_ms)} | {row.gflops_per_s(batch):.1f} | {_ms(row.train_ms)} | "
            f"{row.forward_ratio:.2f} | {row.train_ratio:.2f} |")


def _ms(value: float) -> str:
    return f"{value:.0f}" if value >= 100 else f"{value:.1f}" if value >= 1 else f"{value:.3f}"
