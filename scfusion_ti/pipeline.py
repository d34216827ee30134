"""The core SCFusion object: frames in, map out, no I/O (DESIGN.md section 1).

Whoever owns an `SCFusion` is the map owner: the one thread that calls Taichi. Each frame goes
through input processing and mapping (the front-end); the back-end stages (sub-map covering and
extraction, the completion worker, sub-map fusion, CRF) hook in after mapping in `integrate`, and
drain in `finish`. Their stage names are already in `STAGES`, so timings always list all six.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from scfusion_ti.config import Config
from scfusion_ti.geometry import intrinsics_problem, pose_problem
from scfusion_ti.mapping import IntegrationStats, OccupancyMap
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.timing import StageTimer

log = logging.getLogger("scfusion")

INPUT_PROCESSING = "input_processing"
MAPPING = "mapping"
SUBMAP_EXTRACTION = "submap_extraction"
COMPLETION = "completion"
SUBMAP_FUSION = "submap_fusion"
CRF = "crf"
# The paper's runtime table, in its order.
STAGES = (INPUT_PROCESSING, MAPPING, SUBMAP_EXTRACTION, COMPLETION, SUBMAP_FUSION, CRF)


@dataclass(frozen=True)
class FrameReport:
    """What `integrate` did with one frame."""

    frame_index: int  # the frame's own index in its sequence
    stats: IntegrationStats  # the map's view: pixels, blocks, out-of-extent, why rejected
    front_end_ms: float  # everything the owner did for this frame, 0 if rejected

    @property
    def integrated(self) -> bool:
        return self.stats.integrated

    @property
    def rejected(self) -> str | None:
        return self.stats.rejected


class SCFusion:
    """Incremental mapping (and, once wired in, semantic completion) of a stream of depth frames.

    Counters: `frames_integrated`, `frames_rejected`; latency: `timer` (per stage, ms, ti.sync
    included) and `front_end_ms` (per integrated frame)."""

    def __init__(self, config: Config, occupancy_map: OccupancyMap, floor_height: float | None = None) -> None:
        self.config = config
        self.map = occupancy_map
        # Map-frame floor height for the bottom of sub-maps; None: estimated from the map when needed.
        self.floor_height = config.map.floor_height if config.map.floor_height is not None else floor_height
        self.timer = StageTimer(sync=ti.sync)
        self.front_end_ms: list[float] = []
        self.frames_integrated = 0
        self.frames_rejected = 0

    @classmethod
    def around_first_camera(
        cls, config: Config, world_to_map: np.ndarray, first_pose: np.ndarray, floor_height: float | None = None
    ) -> "SCFusion":
        """A fresh map whose extent is placed around the first camera (DESIGN.md section 2)."""
        return cls(config, OccupancyMap.around_camera(config, first_pose, world_to_map), floor_height)

    def warm_up(self, width: int, height: int, intrinsics: np.ndarray, pose: np.ndarray) -> float:
        """Compile (or load from Taichi's cache) the per-frame kernels on an all-hole frame, which
        changes no voxel and no counter, so that the first real frame is not a 0.5 s outlier that a
        live sensor would answer with dropped frames. Returns its milliseconds."""
        start = time.perf_counter()
        frame_count = self.map.frame_count
        self.map.process_input(np.zeros((height, width), np.float32))
        self.map.update_map(intrinsics, pose)
        self.map.frame_count = frame_count
        ti.sync()
        return (time.perf_counter() - start) * 1e3

    @property
    def mapping_only(self) -> bool:
        return not self.config.pipeline.completion

    def integrate(self, frame: Frame) -> FrameReport:
        """Process and map one frame. A frame with an unusable pose or intrinsics is counted as
        rejected and changes nothing."""
        problem = intrinsics_problem(frame.intrinsics) or pose_problem(frame.pose)
        if problem is not None:
            return self._reject(frame, IntegrationStats(frame_index=self.map.frame_count, rejected=problem))
        start = time.perf_counter()
        with self.timer.stage(INPUT_PROCESSING):
            self.map.process_input(frame.depth)
        with self.timer.stage(MAPPING):
            stats = self.map.update_map(frame.intrinsics, frame.pose)
        if not stats.integrated:
            return self._reject(frame, stats)
        # The back-end's owner-side work (covering, extraction, fusing finished results) goes here,
        # inside the front-end time: it is what the owner spends on this frame.
        elapsed_ms = (time.perf_counter() - start) * 1e3
        self.front_end_ms.append(elapsed_ms)
        self.frames_integrated += 1
        return FrameReport(frame.index, stats, elapsed_ms)

    def _reject(self, frame: Frame, stats: IntegrationStats) -> FrameReport:
        log.warning("frame %d (%s) not integrated: %s", frame.index, frame.source or "no file", stats.rejected)
        self.frames_rejected += 1
        return FrameReport(frame.index, stats, 0.0)

    def finish(self) -> None:
        """Complete what is still queued (nothing while mapping-only) and wait for the device."""
        ti.sync()

    def export(self) -> dict[str, np.ndarray]:
        """The map.npz arrays (docs/FORMATS.md)."""
        return self.map.export()

    def close(self) -> None:
        """Give the map's memory back to Taichi; the object is unusable afterwards."""
        self.map.release()
