"""The front-ends timed each alone: ours (input processing + mapping) and Open3D's VoxelBlockGrid
integration, each in a process of its own, on the same frames decoded ahead into one file, in
several passes whose order alternates (ours first in even passes, Open3D first in odd ones).

Why processes: timed in one process, each system's idle threads (Open3D's OpenMP pool spinning
after a parallel region, Taichi's workers) sit on the cores while the other runs, and a user who
times the tools one after the other never sees that. A pass is one fresh process per system: it
loads the frames into memory, warms its system up on the first frame (thread pools, kernels, first
allocations), then times `integrate` of every frame in order into one map. Nothing else of ours runs
meanwhile: the driver waits on the child.

Each pass gives one median per frame per system; the report is the median over passes with the
lowest and highest, and the per-pass ratios (pass p of ours against pass p of Open3D, run next to
each other in time) with their range. `python -m scfusion_ti.bench.frontend_alone CHILD_ARGS` is the
child; `time_alone` the driver. Open3D is the optional bench extra (frontend.import_open3d).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scfusion_ti.bench.frontend import OPEN3D_HINT, Open3DIntegrator, import_open3d
from scfusion_ti.config import Config, config_to_yaml, load_config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame

SYSTEMS = ("ours", "open3d")
FRAMES_FILE, CONFIG_FILE = "frames.npz", "config.yaml"
DEFAULT_PASSES = 5
CHILD_TIMEOUT_S = 900


def open3d_problem() -> str | None:
    """Why Open3D cannot be timed here (not installed, or its import fails: e.g. Debian's libusb
    missing), found in a child process so that this one never loads Open3D's OpenMP; None if it can."""
    if importlib.util.find_spec("open3d") is None:
        return OPEN3D_HINT
    done = subprocess.run([sys.executable, "-c", "import open3d"], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return f"{OPEN3D_HINT} ({last})"
    return None


def save_frames(folder: Path, frames: list[Frame], reader: SequenceReader, config: Config) -> None:
    """The frames' depth, intrinsics and poses, the reader's map frame and floor, and the config,
    into `folder`: what every pass loads."""
    floor = reader.floor_height
    np.savez(folder / FRAMES_FILE,
             depth=np.stack([frame.depth for frame in frames]).astype(np.float32),
             intrinsics=np.stack([frame.intrinsics for frame in frames]).astype(np.float64),
             poses=np.stack([frame.pose for frame in frames]).astype(np.float64),
             world_to_map=np.asarray(reader.world_to_map, np.float64),
             floor_height=np.float64(np.nan if floor is None else floor))
    # The front-end alone: no completion back-end in the timed process.
    (folder / CONFIG_FILE).write_text(config_to_yaml(replace(config, pipeline={"completion": False})))


def load_frames(folder: Path) -> tuple[list[Frame], np.ndarray, float | None]:
    """(frames, world_to_map, floor height) as save_frames wrote them."""
    with np.load(folder / FRAMES_FILE) as data:
        depth, intrinsics, poses = data["depth"], data["intrinsics"], data["poses"]
        world_to_map, floor = data["world_to_map"], float(data["floor_height"])
    frames = [Frame(index=number, timestamp=number / 30.0, depth=np.ascontiguousarray(depth[number]),
                    intrinsics=intrinsics[number], pose=poses[number], source="frontend_alone")
              for number in range(len(depth))]
    return frames, world_to_map, None if math.isnan(floor) else floor


def _time_ours(folder: Path, threads: int) -> dict[str, Any]:
    # Taichi and the pipeline load only in the child that times them.
    from scfusion_ti import runtime
    from scfusion_ti.mapping.memory import measured_bytes_per_voxel
    from scfusion_ti.pipeline import SCFusion

    frames, world_to_map, floor = load_frames(folder)
    config = load_config(folder / CONFIG_FILE)
    runtime.init_taichi("cpu", threads)
    system = SCFusion.around_first_camera(config, world_to_map, frames[0].pose, floor)
    system.warm_up(frames[0].width, frames[0].height, frames[0].intrinsics, frames[0].pose)
    wall, touched = [], []
    for frame in frames:
        start = time.perf_counter()
        report = system.integrate(frame)
        wall.append((time.perf_counter() - start) * 1e3)
        touched.append(report.stats.touched_blocks)
    samples = system.timer.samples
    result = {"ms": wall, "input_processing_ms": list(samples["input_processing"]),
              "mapping_ms": list(samples["mapping"]), "blocks_per_frame": touched,
              "blocks": system.map.num_active_blocks(),
              "bytes_per_voxel": measured_bytes_per_voxel(config.map.block_size), "block_voxels": config.map.block_size**3}
    system.close()
    return result


def _time_open3d(folder: Path, threads: int, trunc_voxels: float) -> dict[str, Any]:
    frames, _, _ = load_frames(folder)
    integrator = Open3DIntegrator(import_open3d(threads), trunc_voxels)
    integrator.warm_up(frames[0])
    wall, touched = [], []
    for frame in frames:
        start = time.perf_counter()
        touched.append(integrator.integrate(frame))
        wall.append((time.perf_counter() - start) * 1e3)
    return {"ms": wall, "blocks_per_frame": touched, "blocks": integrator.active_blocks()}


def child_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scfusion_ti.bench.frontend_alone")
    parser.add_argument("system", choices=SYSTEMS)
    parser.add_argument("folder", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--trunc-voxels", type=float, default=8.0)
    args = parser.parse_args(argv)
    try:
        result = (_time_ours(args.folder, args.threads) if args.system == "ours"
                  else _time_open3d(args.folder, args.threads, args.trunc_voxels))
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    args.out.write_text(json.dumps(result))
    return 0


@dataclass(frozen=True)
class AloneResult:
    """Per pass and system: the per-frame times (ms). `passes[p][system]`."""

    passes: list[dict[str, dict[str, Any]]]
    frames: int

    def pass_medians(self, system: str, key: str = "ms") -> list[float]:
        return [statistics.median(one[system][key]) for one in self.passes]

    def median(self, system: str, key: str = "ms") -> float:
        return statistics.median(self.pass_medians(system, key))

    def pass_ratios(self) -> list[float]:
        """Ours over Open3D, pass by pass."""
        return [ours / theirs for ours, theirs in zip(self.pass_medians("ours"), self.pass_medians("open3d"))]

    @property
    def ratio(self) -> float:
        """The median of ours over the median of Open3D, both over passes."""
        return self.median("ours") / self.median("open3d")

    def per_frame_median(self, system: str) -> list[float]:
        """Each frame's median over the passes (ms)."""
        return [statistics.median(times) for times in zip(*(one[system]["ms"] for one in self.passes))]

    def document(self) -> dict[str, object]:
        """Plain JSON values, with the keys of frontend.result_document (what `speed frontend --json`
        writes and the suite reads) and the passes' spread: `<system>_ms.median` is the median over
        passes of each pass's median, min and max the lowest and highest pass median."""
        last = self.passes[-1]
        ratios = self.pass_ratios()
        document: dict[str, object] = {"protocol": "alone", "frames": self.frames, "passes": len(self.passes)}
        for system in SYSTEMS:
            medians = self.pass_medians(system)
            every = [value for one in self.passes for value in one[system]["ms"]]
            document[f"{system}_ms"] = {"median": statistics.median(medians), "mean": float(np.mean(every)),
                                        "p95": float(np.percentile(every, 95)), "min": min(medians),
                                        "max": max(medians), "passes": medians}
            document[f"{system}_blocks_per_frame"] = statistics.median(last[system]["blocks_per_frame"])
            document[f"{system}_blocks"] = last[system]["blocks"]
        document["input_processing_ms"] = self.median("ours", "input_processing_ms")
        document["mapping_ms"] = self.median("ours", "mapping_ms")
        document["bytes_per_voxel"] = last["ours"]["bytes_per_voxel"]
        document["block_voxels"] = last["ours"]["block_voxels"]
        document.update(ratio=self.ratio, ratio_min=min(ratios), ratio_max=max(ratios), pass_ratios=ratios)
        return document


def _one_pass(system: str, folder: Path, threads: int, trunc_voxels: float) -> dict[str, Any]:
    out = folder / f"{system}.json"
    out.unlink(missing_ok=True)
    command = [sys.executable, "-m", "scfusion_ti.bench.frontend_alone", system, str(folder), str(out),
               "--threads", str(threads), "--trunc-voxels", str(trunc_voxels)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S,
                          env={**os.environ, "TI_LOG_LEVEL": "error"})
    if done.returncode != 0 or not out.exists():
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise UserError(f"speed frontend: the {system} pass failed (exit {done.returncode}): {last}")
    return json.loads(out.read_text())


def time_alone(frames: list[Frame], reader: SequenceReader, config: Config, threads: int,
               passes: int = DEFAULT_PASSES, trunc_voxels: float = 8.0, open3d_threads: int | None = None) -> AloneResult:
    """Each system alone, `passes` times, in alternating order, on these frames (Open3D on
    `open3d_threads`, default as many as ours)."""
    if passes < 1:
        raise UserError(f"speed frontend: --passes must be at least 1 (got {passes})")
    with tempfile.TemporaryDirectory(prefix="scfusion-frontend-") as scratch:
        folder = Path(scratch)
        save_frames(folder, frames, reader, config)
        results = []
        for number in range(passes):
            order = SYSTEMS if number % 2 == 0 else SYSTEMS[::-1]
            counts = {"ours": threads, "open3d": threads if open3d_threads is None else open3d_threads}
            results.append({system: _one_pass(system, folder, counts[system], trunc_voxels) for system in order})
    return AloneResult(results, len(frames))


if __name__ == "__main__":
    sys.exit(child_main())
