"""Floating-point operations of one forward of the shipped network on a 64^3 sub-map (torch's own
FlopCounterMode, which counts every convolution and matrix product from its shapes), and what that
means on a CPU: the time per box at a given sustained GFLOP/s.

    .venv/bin/python docs/demos/network_macs.py [--gflops 128]

Why: `scfusion speed completion` measures about 1 s per 64^3 box on the 2-core VM; this says how
much of that is the arithmetic itself (docs/RESULTS.md, "Completion throughput: worker processes").
The forward runs with gradients on, which takes the plain module path (the fast path's direct
oneDNN calls are invisible to the counter); both paths do the same arithmetic.
"""

from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from scfusion_ti.completion.predictor import load_completer
from scfusion_ti.config import NetworkConfig


def forward_flops(network: torch.nn.Module, size: int) -> tuple[int, dict[str, int]]:
    """Total FLOPs of one forward on a (1, C, size, size, size) input, and FLOPs per aten op."""
    counter = FlopCounterMode(display=False)
    x = torch.zeros(1, network.in_channels, size, size, size)
    with torch.enable_grad(), counter:
        network(x)
    per_op = {str(op): int(n) for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return int(counter.get_total_flops()), per_op


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--gflops", type=float, action="append",
                        help="sustained GFLOP/s to convert to ms per box (repeatable; default 32, 64, 128)")
    args = parser.parse_args()
    network = load_completer(NetworkConfig(engine="torch")).network.float()
    total, per_op = forward_flops(network, args.size)
    for op, flops in sorted(per_op.items(), key=lambda item: -item[1]):
        print(f"{op:40s} {flops / 1e9:8.2f} GFLOP")
    print(f"total: {total / 1e9:.1f} GFLOP ({total / 2e9:.1f} GMAC) per {args.size}^3 box")
    for gflops in args.gflops or [32.0, 64.0, 128.0]:
        print(f"at {gflops:.0f} GFLOP/s sustained: {total / 1e9 / gflops * 1e3:.0f} ms per box")


if __name__ == "__main__":
    main()
