"""What the back-end did: sub-maps completed, lag, drops and errors, and a trace of the run over
wall time (per-frame front-end latency, queue length, completion events) for the latency picture.

In bounded memory however long the run: the lags are `timing.Samples`; the trace keeps at most
`MAX_TRACE_POINTS` points (a longer run's is thinned: each point then stands for `stride`
consecutive frames, the slowest of them, with the longest queue among them) and at most
`MAX_TRACE_EVENTS` events (thinned to every `event_stride`-th; `event_counts` counts them all)."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

from scfusion_ti.timing import Samples

MAX_TRACE_POINTS = 10_000  # latency.png is 1,000 pixels wide
MAX_TRACE_EVENTS = 4_096  # vertical lines on latency.png; about 200 bytes each


@dataclass(frozen=True)
class CompletionCounts:
    """The completion worker's throughput and lag, as timings.json's "completion" (zeros while
    completion is off)."""

    submaps: int = 0
    per_second: float = 0.0
    lag_frames_mean: float = 0.0
    lag_frames_p95: float = 0.0
    queue_dropped: int = 0
    worker_errors: int = 0


@dataclass(frozen=True)
class CompletionEvent:
    seconds: float  # since the first frame
    kind: str  # "fused", "crf" or "failed"
    anchor: tuple[int, int, int]
    lag_frames: int  # frames between queueing and this event


@dataclass
class LatencyTrace:
    """Per integrated frame (per `stride` frames in a thinned trace, module docstring): seconds
    since the first frame, front-end ms, due boxes waiting; and the completion events."""

    frame_seconds: list[float] = field(default_factory=list)
    front_end_ms: list[float] = field(default_factory=list)
    queue_length: list[int] = field(default_factory=list)
    events: list[CompletionEvent] = field(default_factory=list)
    stride: int = 1  # frames per point
    event_stride: int = 1  # events per event kept
    event_counts: Counter = field(default_factory=Counter)  # every event, by kind
    _last_frames: int = 0  # frames in the last point (at most stride)
    _events_seen: int = 0

    def add_frame(self, seconds: float, front_end_ms: float, queue_length: int) -> None:
        if self.frame_seconds and self._last_frames < self.stride:  # the last point's group goes on
            self._last_frames += 1
            if front_end_ms > self.front_end_ms[-1]:
                self.frame_seconds[-1], self.front_end_ms[-1] = seconds, front_end_ms
            self.queue_length[-1] = max(self.queue_length[-1], queue_length)
            return
        self.frame_seconds.append(seconds)
        self.front_end_ms.append(front_end_ms)
        self.queue_length.append(queue_length)
        self._last_frames = 1
        if len(self.frame_seconds) > MAX_TRACE_POINTS:
            self._halve()

    def _halve(self) -> None:
        """Merge the points in pairs (the slower frame of each, the longer queue): twice the stride."""
        seconds, milliseconds, queues = self.frame_seconds, self.front_end_ms, self.queue_length
        odd = len(seconds) % 2
        merged_seconds, merged_ms, merged_queue = [], [], []
        for first in range(0, len(seconds), 2):
            pair = slice(first, first + 2)
            slower = first + int(first + 1 < len(seconds) and milliseconds[first + 1] > milliseconds[first])
            merged_seconds.append(seconds[slower])
            merged_ms.append(milliseconds[slower])
            merged_queue.append(max(queues[pair]))
        self._last_frames = self._last_frames if odd else self.stride + self._last_frames
        self.frame_seconds, self.front_end_ms, self.queue_length = merged_seconds, merged_ms, merged_queue
        self.stride *= 2

    def add_event(self, event: CompletionEvent) -> None:
        self.event_counts[event.kind] += 1
        self._events_seen += 1
        if (self._events_seen - 1) % self.event_stride:
            return
        self.events.append(event)
        if len(self.events) > MAX_TRACE_EVENTS:
            self.events = self.events[::2]
            self.event_stride *= 2


@dataclass(frozen=True)
class CompletionStatus:
    """Whether semantic completion is working (`SCFusion.completion_status`, the scheduler's
    `status()`): `failure` is one line saying why it is not, or None. It fails when the worker can
    complete nothing more (its process exited: killed, out of memory, died at start-up) or when
    every sub-map sent to it failed (e.g. a network that cannot load there); some failed boxes
    among completed ones are counted, not a failure. Mapping only: `enabled` False, never failed."""

    enabled: bool = False
    submaps_completed: int = 0  # network results fused into the map
    submaps_failed: int = 0  # network jobs that failed: those boxes were dropped
    crf_failed: int = 0  # CRF jobs that failed (the box keeps its fused labels)
    worker_problem: str | None = None  # why the worker takes no more jobs, if it does not
    last_error: str = ""  # the last failed job's one-line message

    @property
    def failure(self) -> str | None:
        if not self.enabled:
            return None
        if self.worker_problem is not None:
            counts = f"{self.submaps_completed} sub-maps completed, {self.submaps_failed} failed"
            return f"{self.worker_problem} ({counts})"
        if self.submaps_failed and not self.submaps_completed:
            return (f"every sub-map sent to the completion worker failed ({self.submaps_failed}): "
                    f"{self.last_error or 'no reason given'}")
        return None

    @property
    def ok(self) -> bool:
        return self.failure is None


class BackendStats:
    def __init__(self, clock=time.perf_counter) -> None:
        self._clock = clock
        self._start: float | None = None
        self._end: float | None = None
        self.trace = LatencyTrace()
        self.lag_frames = Samples()  # frames between queueing and fusion, per fused box
        self.submaps = 0  # network results fused into the map
        self.regularized = 0  # CRF results written back
        self.worker_errors = 0  # failed jobs, network and CRF
        self.network_errors = 0  # of which network jobs (boxes dropped)
        self.last_error = ""  # the last failed job's message
        self.voxels_completed = 0  # unknown voxels made occupied by fusion
        self.crf_written = 0
        self.crf_skipped = 0  # CRF nodes changed between snapshot and write-back

    def now(self) -> float:
        """Seconds since the first frame (which starts the clock)."""
        if self._start is None:
            self._start = self._clock()
        return self._clock() - self._start

    def record_frame(self, front_end_ms: float, queue_length: int) -> None:
        self.trace.add_frame(self.now(), float(front_end_ms), int(queue_length))

    def record_event(self, kind: str, anchor: tuple[int, int, int], lag_frames: int) -> None:
        self.trace.add_event(CompletionEvent(self.now(), kind, anchor, int(lag_frames)))

    def mark_end(self) -> None:
        self._end = self.now()

    @property
    def elapsed_s(self) -> float:
        """From the first frame to `mark_end` (or now)."""
        if self._start is None:
            return 0.0
        return self._end if self._end is not None else self.now()

    def counts(self, queue_dropped: int) -> CompletionCounts:
        lags = self.lag_frames.summary()
        elapsed = self.elapsed_s
        return CompletionCounts(
            submaps=self.submaps,
            per_second=self.submaps / elapsed if elapsed > 0 else 0.0,
            lag_frames_mean=float(lags["mean_ms"]),
            lag_frames_p95=float(lags["p95_ms"]),
            queue_dropped=int(queue_dropped),
            worker_errors=self.worker_errors,
        )
