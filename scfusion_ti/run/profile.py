"""`scfusion profile`: short live runs of one source at several input sizes and voxel sizes, each
with completion on at the sensor rate, to see which settings the front-end holds in real time and
what completion throughput and lag they leave. Nothing is written."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Iterator

import numpy as np

from scfusion_ti.config import Config, replace
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.run.loop import run_frames
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.playback import SensorPlayback
from scfusion_ti.sensor.resize import resize_frame, scaled_intrinsics
from scfusion_ti.timing import summarize_ms

if TYPE_CHECKING:
    from scfusion_ti.backend.worker import Completes


@dataclass(frozen=True)
class ProfileRow:
    width: int
    height: int
    voxel_size: float
    received: int
    integrated: int
    dropped: int
    front_end_mean_ms: float
    front_end_p95_ms: float
    submaps: int
    submaps_per_second: float
    lag_frames_mean: float
    lag_frames_p95: float
    worker_errors: int
    rate_hz: float

    @property
    def holds_rate(self) -> bool:
        """No frame dropped and the front-end's p95 within the frame budget."""
        budget = 1000.0 / self.rate_hz if self.rate_hz > 0 else float("inf")
        return self.dropped == 0 and self.front_end_p95_ms <= budget


def resized(frames: Iterable[Frame], width: int, height: int) -> Iterator[Frame]:
    for frame in frames:
        yield resize_frame(frame, width, height)


def profile_setting(reader: SequenceReader, config: Config, completer: Completes, width: int, height: int,
                    voxel_size: float, rate_hz: float) -> ProfileRow:
    """One live run of `reader` at width x height and voxel_size; what was still queued at the end
    is abandoned (only throughput while the sensor streams counts)."""
    config = replace(config, map={"voxel_size": voxel_size})
    first_pose = reader.first_valid_pose()
    system = SCFusion.around_first_camera(config, reader.world_to_map, first_pose, reader.floor_height, completer)
    try:
        size = reader.image_size()
        if size is not None:
            intrinsics = scaled_intrinsics(reader.intrinsics, width / size[0], height / size[1])
            system.warm_up(width, height, intrinsics, first_pose)
        playback = SensorPlayback(resized(reader, width, height), rate_hz, config.pipeline.input_queue_size)
        loop = run_frames(system, playback, len(reader), progress=False)
        system.finish(complete_queued=False)
        per_frame = summarize_ms(system.front_end_ms)
        counts = system.completion_counts()
        return ProfileRow(
            width, height, voxel_size, loop.delivered + loop.dropped, system.frames_integrated, loop.dropped,
            per_frame["mean_ms"], per_frame["p95_ms"], counts.submaps, counts.per_second, counts.lag_frames_mean,
            counts.lag_frames_p95, counts.worker_errors, rate_hz,
        )
    finally:
        system.close()


def profile_rows(reader: SequenceReader, config: Config, completer: Completes, sizes: list[tuple[int, int]],
                 voxel_sizes: list[float], rate_hz: float) -> Iterator[ProfileRow]:
    for width, height in sizes:
        for voxel_size in voxel_sizes:
            yield profile_setting(reader, config, completer, width, height, float(np.float64(voxel_size)), rate_hz)
