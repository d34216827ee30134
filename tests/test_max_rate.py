"""The rate search on fake trials with a known answer: a pipeline whose per-frame cost is known holds
exactly the rates up to 1000 / cost."""

from __future__ import annotations

import pytest

from scfusion_ti.run.max_rate import find_max_rate, rate_range


@pytest.mark.parametrize("sustainable_hz", [3.3, 17.0, 29.0, 47.3, 95.0])
def test_finds_the_known_rate_within_the_tolerance(sustainable_hz: float) -> None:
    cost_ms = 1000.0 / sustainable_hz  # a fake front-end: holds while its cost fits the frame budget
    search = find_max_rate(lambda rate: cost_ms <= 1000.0 / rate, tolerance=0.1)
    assert search.held_hz is not None and search.failed_hz is not None
    assert search.held_hz <= sustainable_hz < search.failed_hz
    assert search.failed_hz / search.held_hz <= 1.1
    assert search.held_hz >= sustainable_hz / 1.1
    assert len(search.tried) <= 12  # each trial is a live run: the search must stay short
    assert all(held == (rate <= sustainable_hz) for rate, held in search.tried)


def test_limits_are_reported_not_exceeded() -> None:
    always = find_max_rate(lambda rate: True, high_limit_hz=240.0)
    assert always.held_hz == 240.0 and always.failed_hz is None and max(r for r, _ in always.tried) == 240.0
    never = find_max_rate(lambda rate: False, low_limit_hz=1.0)
    assert never.held_hz is None and never.failed_hz == 1.0 and min(r for r, _ in never.tried) == 1.0


class NoisyFrontEnd:
    """A fake whose sustainable rate varies from run to run, cycling through known values: a run at
    `rate` holds when rate <= this run's capacity."""

    def __init__(self, capacities: list[float]) -> None:
        self.capacities, self.runs = capacities, 0

    def __call__(self, rate: float) -> bool:
        capacity = self.capacities[self.runs % len(self.capacities)]
        self.runs += 1
        return rate <= capacity


def test_the_range_plans_with_a_rate_every_repeat_held() -> None:
    # Capacity 50, 40 or 45 Hz run by run: the bisection alone may land anywhere in 40-50.
    fake = NoisyFrontEnd([50.0, 40.0, 45.0])
    search = find_max_rate(fake, tolerance=0.1)
    found = rate_range(fake, search, repeats=3, tolerance=0.1)
    assert found.plan_hz is not None and found.plan_hz <= 40.0  # holds in the worst run
    assert found.plan_hz >= 40.0 / 1.1 ** 2  # within two grid steps of the worst capacity
    assert found.high_hz is not None and 40.0 <= found.high_hz <= 50.0
    assert found.spread == pytest.approx(found.high_hz / found.plan_hz)
    assert all(runs == 3 for _, _, runs in found.trials)
    assert found.trials[-1] == (found.plan_hz, 3, 3)  # the search stopped at the first rate all held


def test_a_steady_front_end_has_no_spread() -> None:
    fake = NoisyFrontEnd([30.0])
    search = find_max_rate(fake, tolerance=0.1)
    found = rate_range(fake, search, repeats=3)
    assert found.plan_hz == search.held_hz and found.high_hz == search.held_hz and found.spread == 1.0
    # The failed rate fails again in every repeat, then the held rate holds in every one.
    assert [(held, runs) for _, held, runs in found.trials] == [(0, 3), (3, 3)]


def test_the_range_is_none_when_nothing_held() -> None:
    found = rate_range(lambda rate: False, find_max_rate(lambda rate: False))
    assert found.plan_hz is None and found.high_hz is None and found.trials == []


def profile_row(rate_hz: float = 20.0, p95_ms: float = 10.0, dropped: int = 0, received: int = 200,
                submaps: int = 10, lag_frames: float = 20.0, queue_dropped: int = 0, errors: int = 0,
                late_s: float = 0.0, backlog: tuple[float, float] = (1.0, 1.0)):
    from scfusion_ti.run.profile import ProfileRow

    return ProfileRow(320, 240, 0.05, received, received - dropped, dropped, p95_ms * 0.8, p95_ms, submaps,
                      submaps / 10.0, lag_frames, lag_frames * 1.5, errors, rate_hz, queue_dropped, late_s, *backlog)


@pytest.mark.parametrize("row, stage, load", [
    # 20 Hz: a 50 ms budget; a 60 ms p95 is 120 % of it.
    (profile_row(p95_ms=60.0, dropped=4), "front-end", 1.2),
    # Within budget but 6 of 200 frames dropped: the sensor queue, at 1 + 3 %.
    (profile_row(p95_ms=40.0, dropped=6), "input queue", 1.03),
    # 120 frames of lag at 20 Hz is 6 s, twice the 3 s bound.
    (profile_row(lag_frames=120.0), "completion", 2.0),
    # Nothing completed: completion, at 2 (past its limit whatever the lag).
    (profile_row(submaps=0), "completion", 2.0),
    # Frames left the playback up to 1 s late at 20 Hz (0.1 s allowed): the reader, ten times over.
    (profile_row(p95_ms=10.0, late_s=1.0), "reader", 10.0),
])
def test_the_limiting_stage_is_the_one_furthest_past_its_limit(row, stage: str, load: float) -> None:
    from scfusion_ti.run.profile import limiting_stage, stage_loads

    limit = limiting_stage(row, max_lag_s=3.0)
    assert limit.stage == stage and limit.load == pytest.approx(load)
    loads = stage_loads(row, max_lag_s=3.0)
    assert {entry.stage for entry in loads} == {"front-end", "input queue", "completion", "reader"}
    assert [entry.load for entry in loads] == sorted((entry.load for entry in loads), reverse=True)


def test_a_setting_that_holds_has_every_stage_within_its_limit() -> None:
    from scfusion_ti.run.profile import stage_loads

    row = profile_row(p95_ms=25.0, lag_frames=30.0)  # half the budget; 1.5 s of 3 s
    assert row.holds_rate
    loads = {entry.stage: entry.load for entry in stage_loads(row, max_lag_s=3.0)}
    assert loads == pytest.approx({"front-end": 0.5, "input queue": 0.0, "completion": 0.5, "reader": 0.0})
    assert row.completion_keeps_up(max_lag_s=3.0)


@pytest.mark.parametrize("row", [
    profile_row(late_s=1.0),  # the rate was not played: a slow reader is no test of it
    profile_row(received=100),  # 5 s of streaming at 20 Hz: too short to judge a 3 s bound
    profile_row(lag_frames=80.0),  # 4 s at 20 Hz, above 3 s
    profile_row(submaps=0),
])
def test_completion_does_not_keep_up_when_any_of_its_conditions_fails(row) -> None:
    assert not row.completion_keeps_up(max_lag_s=3.0)


def test_a_rate_the_reader_could_not_play_does_not_hold() -> None:
    assert profile_row(p95_ms=10.0).holds_rate and not profile_row(p95_ms=10.0, late_s=0.2).holds_rate


def test_verify_runs_twice_at_the_rate_and_twice_20_percent_above() -> None:
    from runners.profile_cmd import _verify

    sustainable_hz, rates = 21.0, []

    def run_again(rate: float):
        rates.append(rate)
        return profile_row(rate_hz=rate, p95_ms=1000.0 / sustainable_hz)  # holds up to 21 Hz exactly

    checks = _verify(20.0, lambda row: row.holds_rate, run_again)
    assert rates == pytest.approx([20.0, 20.0, 24.0, 24.0])
    assert [(c["expected"], c["held"]) for c in checks] == [("hold", 2), ("fail", 0)]


@pytest.mark.parametrize("text, axis, values", [
    ("sensor=kinect_v1,realsense_d435", "sensor", ("kinect_v1", "realsense_d435")),
    ("voxel=0.05, 0.08", "voxel", ("0.05", "0.08")),
    ("speed=1,2,3", "speed", ("1", "2", "3")),
    ("speed=1.5", "speed", ("1.5",)),
    ("size=320x240", "size", ("320x240",)),
])
def test_a_sweep_names_its_axis_and_values(text: str, axis: str, values: tuple[str, ...]) -> None:
    from scfusion_ti.run.rate_sweep import parse_sweep

    parsed = parse_sweep(text)
    assert (parsed.name, parsed.values) == (axis, values)


@pytest.mark.parametrize("text, says", [
    ("colour=rgb", "AXIS one of"), ("voxel", "AXIS one of"), ("voxel=", "no values"), ("voxel=-0.1", "> 0"),
    ("speed=0", "speed factor > 0"), ("speed=fast", "speed factor"), ("threads=two", "whole number"), ("size=320", "WIDTHxHEIGHT"),
])
def test_a_bad_sweep_is_a_one_line_error(text: str, says: str) -> None:
    from scfusion_ti.errors import UserError
    from scfusion_ti.run.rate_sweep import parse_sweep

    with pytest.raises(UserError, match=says):
        parse_sweep(text)


def test_the_sweep_plot_is_a_png_with_a_panel_per_axis(tmp_path) -> None:
    import matplotlib.image

    from scfusion_ti.run.rate_sweep import write_sweep_plot

    entries = [{"axis": "speed", "value": "1", "front_end_max_hz": 21.0, "completion_max_hz": 16.0},
               {"axis": "speed", "value": "2", "front_end_max_hz": 19.0, "completion_max_hz": None},
               {"axis": "voxel", "value": "0.08", "front_end_max_hz": 40.0, "completion_max_hz": 30.0}]
    path = tmp_path / "rates.png"
    write_sweep_plot(path, entries)
    image = matplotlib.image.imread(path)
    assert image.shape[1] > image.shape[0] > 100  # two panels side by side


def test_frames_decoded_ahead_are_the_readers_frames_resized_once() -> None:
    import numpy as np

    from scfusion_ti.run.profile import decoded_frames
    from scfusion_ti.sensor.frame import Frame

    class CountingReader:
        reads = 0

        def __len__(self) -> int:
            return 3

        def __iter__(self):
            for index in range(3):
                CountingReader.reads += 1
                depth = np.full((8, 12), 1.0 + index, dtype=np.float32)
                depth[:2] = 0.0  # holes stay holes under nearest-neighbour resizing
                yield Frame(index=index, timestamp=index / 30.0, depth=depth,
                            intrinsics=np.array([[10.0, 0, 6], [0, 10.0, 4], [0, 0, 1]]), pose=np.eye(4))

    frames = decoded_frames(CountingReader(), 6, 4)
    assert CountingReader.reads == 3 and [frame.index for frame in frames] == [0, 1, 2]
    for index, frame in enumerate(frames):
        assert frame.depth.shape == (4, 6)
        assert np.all(frame.depth[0] == 0.0) and np.all(frame.depth[1:] == 1.0 + index)
        np.testing.assert_allclose(frame.intrinsics[0, 0], 5.0)  # the intrinsics follow the size


def test_decoded_frames_decode_only_as_far_as_a_run_asks() -> None:
    import numpy as np

    from scfusion_ti.run.profile import DecodedFrames
    from scfusion_ti.sensor.frame import Frame

    reads = []

    class Reader:
        def __len__(self) -> int:
            return 5

        def __iter__(self):
            for index in range(5):
                reads.append(index)
                yield Frame(index=index, timestamp=index / 30.0, depth=np.ones((4, 6), np.float32),
                            intrinsics=np.eye(3), pose=np.eye(4))

    decoded = DecodedFrames(Reader(), 6, 4)
    assert [frame.index for frame in decoded.first(2)] == [0, 1] and reads == [0, 1]
    assert [frame.index for frame in decoded.first(1)] == [0] and reads == [0, 1]  # nothing decoded twice
    assert [frame.index for frame in decoded.first(9)] == [0, 1, 2, 3, 4] and reads == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("rate, available, expected", [
    (20.0, 900, 150),  # 20 Hz x 6 s = 120 + 1 < --frames 150
    (30.0, 900, 181),  # 30 Hz streams 6 s (twice the 3 s bound) in 180 frames, one more to pass the bound
    (120.0, 900, 721),
    (240.0, 900, 900),  # the recording ends first: the run is too short to judge completion there
])
def test_a_search_plays_long_enough_runs_to_judge_the_lag_bound(rate: float, available: int, expected: int) -> None:
    from runners.profile_cmd import _SearchOptions

    search = _SearchOptions(max_lag_s=3.0, verify=False, repeats=1, decode_ahead=True, min_frames=150)
    assert search.frames_at(rate, available) == expected


def test_the_search_command_finds_and_checks_each_settings_rate_on_a_fake_pipeline(monkeypatch) -> None:
    """_find_max_rates over two settings with --verify, on a fake live run whose front-end p95 is a
    known 40 ms (so it holds up to 25 Hz) and whose completion lag is a known 2 s below 20 Hz, 4 s above."""
    import io

    from rich.console import Console

    from runners import profile_cmd
    from scfusion_ti.run import profile

    def fake_run(reader, config, completer, width, height, voxel_size, rate, frames=None, count=None):
        received = count or len(reader)
        lag_s = 2.0 if rate < 20.0 else 4.0
        return profile.ProfileRow(width, height, voxel_size, received, received, 0, 30.0, 40.0, 5, 0.5,
                                  lag_s * rate, lag_s * rate, 0, rate)

    class Reader:
        def __len__(self) -> int:
            return 900

        def __iter__(self):
            return iter(())

    monkeypatch.setattr(profile, "profile_setting", fake_run)
    search = profile_cmd._SearchOptions(max_lag_s=3.0, verify=True, repeats=1, decode_ahead=False, min_frames=150)
    console = Console(file=io.StringIO(), width=200)
    entries = profile_cmd._find_max_rates(console, Reader(), None, None, [(640, 480)], [0.05, 0.08], search)
    assert [entry["voxel_size"] for entry in entries] == [0.05, 0.08]
    for entry in entries:
        assert 25.0 / 1.1 <= entry["front_end_max_hz"] <= 25.0 < entry["front_end_failed_hz"] <= 25.0 * 1.1
        assert 20.0 / 1.1 <= entry["completion_max_hz"] < 20.0 <= entry["completion_failed_hz"] <= 20.0 * 1.1
        for name in ("front_end", "completion"):
            hold, fail = entry[f"{name}_verify"]
            assert (hold["expected"], hold["held"], fail["expected"], fail["held"]) == ("hold", 2, "fail", 0)
        assert all(run["received"] >= 150 and run["received"] >= 6.0 * run["rate_hz"] for run in entry["runs"])
