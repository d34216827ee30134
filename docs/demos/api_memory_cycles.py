"""Memory over repeated create / integrate / release cycles of the numpy API with completion on
(issue 30's target: 30 cycles in one process stay flat). Run from a clone:

    .venv/bin/python docs/demos/api_memory_cycles.py [--cycles 30] [--frames 20]

Each cycle makes a DepthReconstruction (its map from the process's pool, a completion worker
process), integrates the same frames as uint16 millimetres, completes the queued sub-maps, reads the
occupied voxels, and closes it. Printed per cycle: this process's resident memory (VmRSS) and the
labelled voxels, so a leak and a cycle that lost its labels both show; at the end the growth from
cycle 5 (after the pools and caches have settled) to the last, per cycle.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from scfusion_ti import DepthReconstruction, load_config, open_sequence


def resident_mib() -> float:
    """This process's VmRSS in MiB (Linux)."""
    with open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def one_cycle(frames: list, camera: np.ndarray, width: int, height: int) -> int:
    with DepthReconstruction(load_config(), camera, width, height, up="z", floor_height=0.0) as system:
        for frame in frames:
            system.integrate(np.round(frame.depth * 1000).astype(np.uint16), camera, frame.pose)
        system.finish()
        return int((system.occupied_voxels().labels > 0).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=30)
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    frames = list(open_sequence("sim:0", sim_frames=args.frames))
    camera, (height, width) = frames[0].intrinsics, frames[0].depth.shape
    memory = []
    start = time.perf_counter()
    for cycle in range(1, args.cycles + 1):
        labelled = one_cycle(frames, camera, width, height)
        memory.append(resident_mib())
        print(f"cycle {cycle:2d}: {memory[-1]:7.1f} MiB resident, {labelled} labelled voxels", flush=True)
    settled = min(5, len(memory)) - 1
    growth = (memory[-1] - memory[settled]) / max(1, len(memory) - 1 - settled)
    print(f"{args.cycles} cycles in {time.perf_counter() - start:.0f} s; resident {memory[0]:.1f} MiB after the "
          f"first, {memory[-1]:.1f} after the last; {growth:+.2f} MiB per cycle from cycle {settled + 1} on")


if __name__ == "__main__":
    main()
