"""`scfusion profile`: short live runs of one source at several input sizes and voxel sizes, each
with completion on at the sensor rate, to see which settings the front-end holds in real time and
what completion throughput and lag they leave. Nothing is written."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Iterator, Sequence

import numpy as np

from scfusion_ti.config import Config, replace
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.run.loop import run_frames
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.perturb import stream_playback
from scfusion_ti.sensor.resize import resize_frame, scaled_intrinsics
from scfusion_ti.timing import summarize_ms

if TYPE_CHECKING:
    from scfusion_ti.backend.worker import Completes


# A run judges a lag bound only if it streams for this many bounds: a shorter run's lag cannot exceed
# its length, however far completion falls behind.
LAG_BOUNDS_PER_RUN = 2.0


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
    queue_dropped: int = 0  # due sub-maps the full completion queue turned away
    late_s: float = 0.0  # how late the last frames left the sensor playback (SensorPlayback.late_s)
    backlog_start: float = 0.0  # due sub-maps waiting, mean over the run's middle third of frames
    backlog_end: float = 0.0  # and over its last third (reported: see completion_keeps_up)

    @property
    def late_allowed_s(self) -> float:
        """Lateness the playback may show and still count as playing the rate: two frame periods,
        at least 50 ms (a decoding hiccup)."""
        return max(2.0 / self.rate_hz, 0.05) if self.rate_hz > 0 else float("inf")

    @property
    def played_rate(self) -> bool:
        """Whether the playback kept the rate (a recording read slower than the rate is not a test of it)."""
        return self.late_s <= self.late_allowed_s

    @property
    def budget_ms(self) -> float:
        """The time one frame may take at the sensor rate."""
        return 1000.0 / self.rate_hz if self.rate_hz > 0 else float("inf")

    @property
    def holds_rate(self) -> bool:
        """The rate was played, no frame dropped and the front-end's p95 within the frame budget."""
        return self.played_rate and self.dropped == 0 and self.front_end_p95_ms <= self.budget_ms

    @property
    def lag_s(self) -> float:
        """Completion's mean lag in seconds (frames between a sub-map falling due and its fusion)."""
        return self.lag_frames_mean / self.rate_hz if self.rate_hz > 0 else 0.0

    @property
    def run_s(self) -> float:
        """How long the sensor streamed: frames received over the rate."""
        return self.received / self.rate_hz if self.rate_hz > 0 else 0.0

    def long_enough(self, max_lag_s: float) -> bool:
        """Whether the run streamed for at least LAG_BOUNDS_PER_RUN lag bounds (twice the bound)."""
        return self.run_s >= LAG_BOUNDS_PER_RUN * max_lag_s

    def completion_keeps_up(self, max_lag_s: float) -> bool:
        """The rate was played for long enough to judge a lag bound (long_enough), sub-maps were
        completed without errors, and their mean lag is within `max_lag_s`. (The due queue's backlog
        and the due sub-maps it turned away are reported, not judged: the queue is full whenever the
        view holds more stale boxes than it, at any rate.)"""
        return (self.played_rate and self.long_enough(max_lag_s) and self.worker_errors == 0 and self.submaps > 0
                and self.lag_s <= max_lag_s)


@dataclass(frozen=True)
class StageLoad:
    """How much of its limit one stage used in a profile run: load 1.0 is exactly at the limit, above
    1 it is what stops the setting from holding; `why` says it in a user's words."""

    stage: str  # "front-end", "input queue", "completion" or "reader"
    load: float
    why: str


def stage_loads(row: ProfileRow, max_lag_s: float) -> list[StageLoad]:
    """Each stage's load against its limit, the heaviest first:
    - front-end: its p95 against the frame budget 1000 / rate ms;
    - input queue: frames dropped although the p95 is within budget (spikes the sensor queue of
      pipeline.input_queue_size frames could not absorb): 1 + the share of frames dropped, else 0;
    - completion: its mean lag against `max_lag_s`, or, where nothing was completed (or the worker
      failed), at least 2;
    - reader: the playback's lateness against what it may show (late_allowed_s): above 1 the
      recording is read and decoded slower than the rate."""
    front_end = row.front_end_p95_ms / row.budget_ms
    loads = [StageLoad("front-end", front_end,
                       f"p95 {row.front_end_p95_ms:.1f} ms of the {row.budget_ms:.1f} ms frame budget ({front_end:.0%})")]
    spikes = row.dropped > 0 and front_end <= 1.0
    dropped_share = row.dropped / row.received if row.received else 0.0
    loads.append(StageLoad("input queue", 1.0 + dropped_share if spikes else 0.0,
                           f"{row.dropped} of {row.received} frames dropped while the p95 is within budget"
                           if spikes else "no frame dropped for want of room"))
    lag_load = row.lag_s / max_lag_s if max_lag_s > 0 else 0.0
    if row.submaps == 0 or row.worker_errors:
        loads.append(StageLoad("completion", max(lag_load, 1.0) + 1.0,
                               f"{row.submaps} sub-maps completed, {row.worker_errors} worker errors"))
    else:
        loads.append(StageLoad("completion", lag_load,
                               f"mean lag {row.lag_s:.1f} s of the {max_lag_s:g} s bound ({lag_load:.0%}), "
                               f"{row.submaps_per_second:.2f} sub-maps/s"))
    reader = row.late_s / row.late_allowed_s if row.rate_hz > 0 else 0.0
    loads.append(StageLoad("reader", reader, f"the last frames left the playback {row.late_s:.2f} s late "
                           f"(allowed {row.late_allowed_s:.2f} s)"))
    return sorted(loads, key=lambda load: -load.load)


def limiting_stage(row: ProfileRow, max_lag_s: float) -> StageLoad:
    """The stage nearest to (or furthest past) its limit in this run."""
    return stage_loads(row, max_lag_s)[0]


def resized(frames: Iterable[Frame], width: int, height: int) -> Iterator[Frame]:
    for frame in frames:
        yield resize_frame(frame, width, height)


class DecodedFrames:
    """The reader's frames decoded and resized once, before the live runs that play them, as far as
    the runs ask (`first`): played from memory, as a live sensor's driver hands over images already
    decoded. Replayed from a recording instead, the playback thread decodes each PNG while the
    front-end runs, and since a Taichi kernel holds the GIL for as long as it runs, that thread then
    falls behind the rate long before the front-end does (docs/RESULTS.md, "The highest sustainable
    rate")."""

    def __init__(self, reader: SequenceReader, width: int, height: int) -> None:
        self._source = resized(reader, width, height)
        self._frames: list[Frame] = []

    def first(self, count: int) -> list[Frame]:
        """The first `count` frames (fewer where the recording ends first), decoding what is new."""
        while len(self._frames) < count:
            frame = next(self._source, None)
            if frame is None:
                break
            self._frames.append(frame)
        return self._frames[:count]


def decoded_frames(reader: SequenceReader, width: int, height: int) -> list[Frame]:
    """Every frame of the reader, decoded and resized once (DecodedFrames)."""
    return DecodedFrames(reader, width, height).first(len(reader))


def profile_setting(reader: SequenceReader, config: Config, completer: Completes, width: int, height: int,
                    voxel_size: float, rate_hz: float, frames: Sequence[Frame] | None = None,
                    count: int | None = None) -> ProfileRow:
    """One live run of `reader` at width x height and voxel_size; what was still queued at the end
    is abandoned (only throughput while the sensor streams counts). frames: the reader's frames
    already decoded at that size (DecodedFrames), played instead of reading the recording live;
    count: play only the first `count` frames (default: all)."""
    config = replace(config, map={"voxel_size": voxel_size})
    first_pose = reader.first_valid_pose()
    system = SCFusion.around_first_camera(config, reader.world_to_map, first_pose, reader.floor_height, completer)
    try:
        size = reader.image_size()
        if size is not None:
            intrinsics = scaled_intrinsics(reader.intrinsics, width / size[0], height / size[1])
            system.warm_up(width, height, intrinsics, first_pose)
        # Unperturbed unless the config's stream section is on (then received excludes upstream drops).
        played = resized(reader, width, height) if frames is None else iter(frames)
        played = played if count is None else itertools.islice(played, count)
        playback, _ = stream_playback(played, rate_hz, config.pipeline.input_queue_size, config.stream)
        loop = run_frames(system, playback, count or len(reader), progress=False)
        system.finish(complete_queued=False)
        per_frame = summarize_ms(system.front_end_ms)
        counts = system.completion_counts()
        start, end = _backlog_thirds(system.backend_stats.trace.queue_length)
        return ProfileRow(
            width, height, voxel_size, loop.delivered + loop.dropped, system.frames_integrated, loop.dropped,
            per_frame["mean_ms"], per_frame["p95_ms"], counts.submaps, counts.per_second, counts.lag_frames_mean,
            counts.lag_frames_p95, counts.worker_errors, rate_hz, counts.queue_dropped, playback.late_s, start, end,
        )
    finally:
        system.close()


def _backlog_thirds(queue_length: list[int]) -> tuple[float, float]:
    """The due queue's mean length over the middle and the last third of the frames."""
    third = len(queue_length) // 3
    if third == 0:
        return 0.0, 0.0
    return float(np.mean(queue_length[third:2 * third])), float(np.mean(queue_length[-third:]))


def profile_rows(reader: SequenceReader, config: Config, completer: Completes, sizes: list[tuple[int, int]],
                 voxel_sizes: list[float], rate_hz: float, decode_ahead: bool = True) -> Iterator[ProfileRow]:
    for width, height in sizes:
        frames = decoded_frames(reader, width, height) if decode_ahead else None
        for voxel_size in voxel_sizes:
            yield profile_setting(reader, config, completer, width, height, float(np.float64(voxel_size)), rate_hz,
                                  frames)
