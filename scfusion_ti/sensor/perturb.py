"""Imperfect sensor streams: pose drift and noise, timestamp jitter, bursts and upstream drops.

`StreamPerturbation` (settings: the config's `stream` section) wraps a reader's frames and gives the
playback their emission times. Every random number is drawn from its own generator seeded with
(stream.seed, which perturbation, the frame's position in the stream), so the perturbation is a pure
function of the seed, the settings and the frame's position: the same command replays the same stream,
and turning one perturbation on or off never changes another's draws. The position is the frame's
place among the frames the reader yields (0 first), frames lost upstream included.

- Pose drift: a random walk of the camera centre (`pose_drift_m`, m per sqrt(s) along each world axis)
  and of its orientation (`pose_drift_deg`, deg per sqrt(s) about each world axis, composed on the left
  of the rotation, i.e. about the camera centre), zero at the first frame. Its time is the frames'
  timestamps where they increase, else position / rate (30 Hz at rate 0). White noise per frame
  (`pose_noise_m`, `pose_noise_deg`) is added on top. The pose stays rigid: only rotations are composed.
- Upstream drops: each position starts a run of `drop_run_frames` lost frames with probability
  `drop_probability`; a lost frame never reaches the playback (and is not received). Drift keeps walking
  through lost frames, so other frames' poses do not depend on the drops.
- Timing (live playback only, rate > 0): position n is due at n / rate + N(0, jitter_ms), never before
  the position before it; from every `burst_every_s` seconds on, `burst_frames` positions are held and
  all emitted at the time the last of them is due. Lost frames keep their slots (a gap in the stream).

numpy only: no Taichi, no torch.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from scfusion_ti.config import StreamConfig
from scfusion_ti.geometry import rotation_angle_deg
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.playback import SensorPlayback

log = logging.getLogger("scfusion")

NOMINAL_RATE_HZ = 30.0  # the drift's clock at rate 0 for frames without increasing timestamps
STREAM_CSV = "stream.csv"
CSV_COLUMNS = ("position", "index", "emitted", "emission_s", "translation_error_m", "rotation_error_deg")

# One random stream per perturbation, so that turning one on never changes another's draws.
_WALK, _NOISE, _JITTER, _DROP = 1, 2, 3, 4
_EPSILON = 1e-9  # float slack when positions are turned into burst windows


def rotation_from_vector(vector: np.ndarray) -> np.ndarray:
    """The 3x3 rotation of `vector` (axis times angle, radians), by Rodrigues' formula."""
    vector = np.asarray(vector, np.float64)
    angle = float(np.linalg.norm(vector))
    if angle == 0.0:
        return np.eye(3)
    x, y, z = vector / angle
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * skew + (1.0 - math.cos(angle)) * (skew @ skew)


@dataclass(frozen=True, slots=True)
class StreamRow:
    """What the perturbation did to one frame (one row of stream.csv). emission_s: its scheduled offset
    from the start of playback (None at rate 0); the errors: None for a frame lost upstream."""

    position: int
    index: int
    emitted: bool
    emission_s: float | None
    translation_error_m: float | None
    rotation_error_deg: float | None


class StreamPerturbation:
    """The perturbations of `settings` for a playback at `rate_hz` (0: as fast as possible, where only
    pose drift, pose noise and upstream drops apply). `frames` wraps a frame iterable (poses, drops)
    and records a `StreamRow` per frame in `rows`; `emission_offsets` gives the playback the emission
    time of each frame `frames` lets through, in the same order."""

    def __init__(self, settings: StreamConfig, rate_hz: float = 0.0) -> None:
        self.settings = settings
        self.rate_hz = float(rate_hz)
        self.rows: list[StreamRow] = []
        self.upstream_dropped = 0
        self._due: list[float] = []  # position -> its jittered time, never before the one before it
        # A run-length window looks back drop_run_frames positions: cache the events of those.
        self._drop_event = functools.lru_cache(maxsize=2 * settings.drop_run_frames + 64)(self._drop_event_uncached)

    @property
    def timed(self) -> bool:
        """Whether the playback follows `emission_offsets` (live playback only)."""
        return self.rate_hz > 0

    # --- pure functions of (seed, settings, position) ----------------------------------------
    def _generator(self, kind: int, position: int) -> np.random.Generator:
        return np.random.default_rng([self.settings.seed, kind, position])

    def _drop_event_uncached(self, position: int) -> bool:
        return bool(self._generator(_DROP, position).random() < self.settings.drop_probability)

    def is_dropped(self, position: int) -> bool:
        """Whether the frame at `position` is lost upstream: a run of drop_run_frames starting at it or
        at one of the positions just before it."""
        if self.settings.drop_probability <= 0:
            return False
        first = max(0, position - self.settings.drop_run_frames + 1)
        return any(self._drop_event(earlier) for earlier in range(first, position + 1))

    def _due_time(self, position: int) -> float:
        # Sequential by nature (each time is at least the one before): computed once, in order.
        jitter_s = self.settings.jitter_ms / 1000.0
        while len(self._due) <= position:
            number = len(self._due)
            slot = number / self.rate_hz  # exactly SensorPlayback's plain n / rate when nothing is perturbed
            if jitter_s > 0:
                slot += jitter_s * float(self._generator(_JITTER, number).standard_normal())
            self._due.append(max(self._due[-1] if self._due else 0.0, slot))
        return self._due[position]

    def _burst_end(self, position: int) -> int | None:
        """The last position of the burst that holds `position` (the latest, where bursts overlap), if any."""
        settings = self.settings
        if settings.burst_every_s <= 0 or settings.burst_frames <= 0:
            return None
        period = settings.burst_every_s * self.rate_hz  # positions between burst starts
        burst = math.floor(position / period + _EPSILON)  # the latest burst starting at or before position
        if burst < 1:  # the first burst starts burst_every_s after the start
            return None
        start = math.ceil(burst * period - _EPSILON)
        end = start + settings.burst_frames - 1
        return end if start <= position <= end else None

    def emission_offset(self, position: int) -> float:
        """Seconds after the start of playback at which the frame at `position` is emitted (rate > 0)."""
        if not self.timed:
            raise ValueError("emission offsets need a playback rate above 0")
        end = self._burst_end(position)
        return self._due_time(position if end is None else max(position, end))

    def emission_offsets(self) -> Iterator[float]:
        """The emission offset of each frame not lost upstream, in stream order (endless)."""
        for position in itertools.count():
            if not self.is_dropped(position):
                yield self.emission_offset(position)

    # --- the frames --------------------------------------------------------------------------
    def _walk_seconds(self, previous: tuple[int, float], position: int, timestamp: float) -> float:
        """The drift's time between the previous frame read and this one: the timestamps' difference
        where they increase, else the positions' at the rate."""
        before_position, before_timestamp = previous
        if math.isfinite(timestamp) and math.isfinite(before_timestamp) and timestamp > before_timestamp:
            return timestamp - before_timestamp
        rate = self.rate_hz if self.rate_hz > 0 else NOMINAL_RATE_HZ
        return (position - before_position) / rate

    def frames(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        """`frames` without those lost upstream, their poses perturbed. Each call is a fresh pass: it
        resets `rows` and `upstream_dropped`."""
        settings = self.settings
        self.rows = []
        self.upstream_dropped = 0
        walks = settings.pose_drift_m > 0 or settings.pose_drift_deg > 0
        walk_m, walk_rad = settings.pose_drift_m, math.radians(settings.pose_drift_deg)
        noise_m, noise_rad = settings.pose_noise_m, math.radians(settings.pose_noise_deg)
        shift, turn = np.zeros(3), np.eye(3)  # the walk so far
        previous: tuple[int, float] | None = None
        for position, frame in enumerate(frames):
            if walks:
                if previous is not None:
                    root_dt = math.sqrt(max(0.0, self._walk_seconds(previous, position, frame.timestamp)))
                    step = self._generator(_WALK, position).standard_normal(6) * root_dt
                    shift = shift + walk_m * step[:3]
                    turn = rotation_from_vector(walk_rad * step[3:]) @ turn
                previous = (position, float(frame.timestamp))
            emission = self.emission_offset(position) if self.timed else None
            if self.is_dropped(position):
                self.upstream_dropped += 1
                self.rows.append(StreamRow(position, frame.index, False, emission, None, None))
                continue
            translation_error = rotation_error = 0.0
            if settings.perturbs_poses:
                frame_shift, frame_turn = shift, turn
                if noise_m > 0 or noise_rad > 0:
                    noise = self._generator(_NOISE, position).standard_normal(6)
                    frame_shift = shift + noise_m * noise[:3]
                    frame_turn = rotation_from_vector(noise_rad * noise[3:]) @ turn
                pose = np.array(frame.pose, np.float64)
                pose[:3, :3] = frame_turn @ pose[:3, :3]
                pose[:3, 3] = pose[:3, 3] + frame_shift
                frame = dataclasses.replace(frame, pose=pose)
                translation_error = float(np.linalg.norm(frame_shift))
                rotation_error = rotation_angle_deg(frame_turn)
            self.rows.append(StreamRow(position, frame.index, True, emission, translation_error, rotation_error))
            yield frame

    def write_csv(self, path: Path) -> None:
        """stream.csv: one row per frame read (docs/FORMATS.md); empty fields where there is no value."""

        def cell(value: float | None) -> str:
            return "" if value is None else repr(float(value))

        lines = [",".join(CSV_COLUMNS)]
        for row in self.rows:
            lines.append(",".join([str(row.position), str(row.index), "1" if row.emitted else "0",
                                   cell(row.emission_s), cell(row.translation_error_m),
                                   cell(row.rotation_error_deg)]))
        Path(path).write_text("\n".join(lines) + "\n")

    def describe(self) -> str:
        """One line naming the perturbations that are on, for the summary."""
        settings = self.settings
        parts = []
        if settings.pose_drift_m or settings.pose_drift_deg:
            parts.append(f"pose drift {settings.pose_drift_m:g} m and {settings.pose_drift_deg:g} deg per sqrt(s)")
        if settings.pose_noise_m or settings.pose_noise_deg:
            parts.append(f"pose noise {settings.pose_noise_m:g} m and {settings.pose_noise_deg:g} deg")
        timing = "" if self.timed else " (ignored at --rate 0)"
        if settings.jitter_ms:
            parts.append(f"jitter {settings.jitter_ms:g} ms{timing}")
        if settings.burst_every_s:
            parts.append(f"bursts of {settings.burst_frames} frames every {settings.burst_every_s:g} s{timing}")
        if settings.drop_probability:
            parts.append(f"upstream drops p = {settings.drop_probability:g} in runs of {settings.drop_run_frames}: "
                         f"{self.upstream_dropped} frames lost")
        return f"seed {settings.seed}: " + ", ".join(parts)


def stream_playback(frames: Iterable[Frame], rate_hz: float, queue_size: int,
                    settings: StreamConfig) -> tuple[SensorPlayback, StreamPerturbation | None]:
    """The playback of `frames` at `rate_hz`, perturbed as `settings` say; with every perturbation off,
    the plain playback and None."""
    if not settings.enabled:
        return SensorPlayback(frames, rate_hz, queue_size), None
    perturbation = StreamPerturbation(settings, rate_hz)
    if settings.perturbs_timing and not perturbation.timed:
        log.warning("stream.jitter_ms and stream.burst_* apply to live playback only: ignored at --rate 0")
    schedule = perturbation.emission_offsets() if perturbation.timed else None
    return SensorPlayback(perturbation.frames(frames), rate_hz, queue_size, schedule=schedule), perturbation
