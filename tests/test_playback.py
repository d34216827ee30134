"""Sensor playback: a fixed-rate sensor drops and counts frames when the consumer is slow; at rate 0
nothing is dropped; errors of the reading thread reach the consumer."""

from __future__ import annotations

import threading
import time
from typing import Iterator

import numpy as np
import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.playback import SensorPlayback


def tiny_frames(count: int, fail_after: int | None = None, error: BaseException | None = None) -> Iterator[Frame]:
    for index in range(count):
        if fail_after is not None and index == fail_after:
            raise error  # type: ignore[misc]
        yield Frame(index, index / 30.0, np.full((2, 2), 1.0, np.float32), np.eye(3), np.eye(4))


def consume(playback: SensorPlayback, seconds_per_frame: float) -> list[int]:
    got = []
    with playback:
        for frame in playback:
            got.append(frame.index)
            time.sleep(seconds_per_frame)
    return got


def test_rate_zero_drops_nothing_even_for_a_slow_consumer() -> None:
    playback = SensorPlayback(tiny_frames(12), rate_hz=0, queue_size=2)
    got = consume(playback, seconds_per_frame=0.01)
    assert got == list(range(12))
    assert (playback.received, playback.delivered, playback.dropped) == (12, 12, 0)


def test_fixed_rate_drops_and_counts_frames_when_the_consumer_falls_behind() -> None:
    # The sensor emits a frame every 2 ms; the consumer takes 30 ms per frame: most frames are lost.
    playback = SensorPlayback(tiny_frames(30), rate_hz=500, queue_size=2)
    got = consume(playback, seconds_per_frame=0.03)
    assert playback.dropped > 10
    assert playback.delivered == len(got) < 30
    assert playback.received == playback.delivered + playback.dropped == 30
    # In order; frame 0 may be among the dropped: on a loaded machine the consumer can start after
    # the sensor has emitted more than the queue holds (a full suite beside a training job did).
    assert got == sorted(got)
    # The oldest waiting frames are the ones dropped, so the last frame always gets through.
    assert got[-1] == 29


def test_fixed_rate_paces_frames_in_wall_time_and_keeps_up_with_a_fast_consumer() -> None:
    rate, count = 50.0, 8
    start = time.perf_counter()
    playback = SensorPlayback(tiny_frames(count), rate_hz=rate, queue_size=4)
    got = consume(playback, seconds_per_frame=0.0)
    elapsed = time.perf_counter() - start
    assert got == list(range(count)) and playback.dropped == 0
    assert elapsed >= (count - 1) / rate - 0.005


@pytest.mark.parametrize("rate", [0.0, 500.0])
def test_an_error_while_reading_reaches_the_consumer_after_the_frames_before_it(rate: float) -> None:
    playback = SensorPlayback(tiny_frames(10, fail_after=4, error=KeyboardInterrupt()), rate_hz=rate, queue_size=8)
    got = []
    with pytest.raises(KeyboardInterrupt):
        with playback:
            for frame in playback:
                got.append(frame.index)
    assert got == [0, 1, 2, 3]


def test_a_user_error_of_the_reader_is_raised_in_the_consumer() -> None:
    playback = SensorPlayback(tiny_frames(3, fail_after=0, error=UserError("seq: no usable frame")))
    with pytest.raises(UserError, match="no usable frame"):
        consume(playback, 0.0)


def test_stopping_early_ends_the_playback_thread() -> None:
    before = threading.active_count()
    playback = SensorPlayback(tiny_frames(1000), rate_hz=0, queue_size=2)
    with playback:
        for frame in playback:
            if frame.index == 3:
                break
    assert threading.active_count() == before
    assert playback.delivered == 4 and playback.dropped == 0


def test_negative_rate_is_a_user_error() -> None:
    with pytest.raises(UserError, match="--rate"):
        SensorPlayback(tiny_frames(1), rate_hz=-1)


def slowly_read(count: int, seconds_per_frame: float) -> Iterator[Frame]:
    for frame in tiny_frames(count):
        time.sleep(seconds_per_frame)  # a recording decoded at 20 frames/s
        yield frame


def test_lateness_shows_a_rate_the_reader_cannot_play() -> None:
    # At 100 Hz frame n is due 0.01 n s in but read by 0.05 (n + 1) s: 0.05 + 0.04 n s late, so the
    # last ten of 20 frames (n = 10..19) are at least 0.45 s late.
    fast = SensorPlayback(slowly_read(20, 0.05), rate_hz=100.0, queue_size=30)
    assert len(consume(fast, 0.0)) == 20
    assert fast.late_s >= 0.4
    # At 5 Hz each 50 ms read fits its 200 ms slot: on time but for scheduling noise.
    slow = SensorPlayback(slowly_read(5, 0.05), rate_hz=5.0, queue_size=20)
    assert len(consume(slow, 0.0)) == 5
    assert slow.late_s < 0.15
