"""Issue 32, item 2: every resource a flag or a config value asks for is bounded (threads, worker
processes, queues, trajectory frames, sizes), and an out-of-bound value is a one-line error before
any work: `scfusion run --threads 100000` once spawned 32,332 threads and hung the machine."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from scfusion_ti import limits
from scfusion_ti.config import load_config
from scfusion_ti.errors import ConfigError, UserError

HUGE = 100_000


def _one_line(error: BaseException) -> str:
    text = str(error)
    assert text and "\n" not in text, text
    return text


def _cli_error(*args: object) -> str:
    """The UserError a command raises in this process (main() prints it as one line, exit 2)."""
    from runners.cli import app

    result = CliRunner().invoke(app, [str(arg) for arg in args])
    assert isinstance(result.exception, UserError), (result.exception, result.output)
    return _one_line(result.exception)


def test_the_cap_is_the_cpu_count_and_never_below_two() -> None:
    assert limits.parallel_cap() == max(os.cpu_count() or 1, 2)
    assert limits.parallel_problem(limits.parallel_cap()) is None
    assert "at most" in limits.parallel_problem(limits.parallel_cap() + 1)
    assert "at least 1" in limits.parallel_problem(0)
    assert limits.parallel_problem(0, zero_means="all cores") is None


@pytest.mark.parametrize("key", ["pipeline.taichi_threads", "pipeline.torch_threads"])
def test_config_threads_above_the_cpu_count_are_refused(key: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(overrides=[f"{key}={HUGE}"])
    text = _one_line(caught.value)
    assert text.startswith(f"config: {key}: must be at most {limits.parallel_cap()}") and f"(got {HUGE})" in text
    assert load_config(overrides=[f"{key}={limits.parallel_cap()}"])  # the machine's own count is fine
    assert load_config(overrides=[f"{key}=0"])


@pytest.mark.parametrize(
    ("setting", "key"),
    [
        ("pipeline.input_queue_size=1000000", "pipeline.input_queue_size"),
        ("submap.queue_size=1000000000", "submap.queue_size"),
        ("submap.size=4096", "submap.size"),
        ("map.block_size=1024", "map.block_size"),
        ("pipeline.worker_processes=100000", "pipeline.worker_processes"),
    ],
)
def test_config_queues_and_sizes_have_stated_caps(setting: str, key: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(overrides=[setting])
    assert _one_line(caught.value).startswith(f"config: {key}: ")


def test_run_threads_100000_is_refused_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "out"
    threads_before = threading.active_count()
    start = time.perf_counter()
    text = _cli_error("run", tmp_path / "any", "--threads", HUGE, "--out", out)
    assert time.perf_counter() - start < 10
    assert "pipeline.taichi_threads" in text and "--threads" in text and "at most" in text
    assert not out.exists() and threading.active_count() <= threads_before + 1


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("gen-data", "--rooms", 1, "--out", "{tmp}/d", "--workers", HUGE), "--workers must be at most"),
        (("gen-data", "--rooms", 10**12, "--out", "{tmp}/d"), "--rooms must be at most"),
        (("gen-data", "--rooms", 1, "--out", "{tmp}/d", "--frames", 10**9), "--frames must be at most"),
        (("accuracy", "--out", "{tmp}/b", "--workers", HUGE), "--workers must be at most"),
        (("accuracy", "--out", "{tmp}/b", "--frames", 10**9), "--frames must be at most"),
        (("sweep", "--variants", "{tmp}/variants.txt", "--out", "{tmp}/s", "--workers", HUGE), "--workers must be at most"),
        (("sweep", "--variants", "{tmp}/variants.txt", "--out", "{tmp}/s", "--rooms", 10**12), "--first-seed/--rooms"),
        (("train", "{tmp}/data", "--out", "{tmp}/t", "--threads", HUGE), "--threads must be at most"),
        (("eval-submaps", "{tmp}/c.pt", "{tmp}/data", "--threads", HUGE), "--threads must be at most"),
        (("sim", 0, "--out", "{tmp}/r", "--frames", 10**9), "--frames must be at most"),
        (("sim", 0, "--out", "{tmp}/r", "--width", HUGE, "--height", 480), "at most 8192 pixels"),
        (("speed", "completion", "--threads", HUGE), "--threads must be at most"),
        (("speed", "completion", "--size", 4096), "--size must be at most"),
        (("speed", "blocks", "--threads", HUGE), "--threads must be at most"),
        (("speed", "blocks", "--size", 4096, "--channels", 8), "--size must be at most"),
    ],
)
def test_command_flags_are_bounded(tmp_path: Path, args: tuple, says: str) -> None:
    (tmp_path / "variants.txt").write_text("a:\n")
    text = _cli_error(*(arg.format(tmp=tmp_path) if isinstance(arg, str) else arg for arg in args))
    assert says in text, text
    assert not any(name in ("d", "b", "s", "t", "r") for name in os.listdir(tmp_path)), os.listdir(tmp_path)


def test_a_simulated_recording_is_bounded_wherever_it_is_asked_for() -> None:
    from sim_sensor.cache import recording_for
    from sim_sensor.recording_spec import RecordingSpec

    with pytest.raises(UserError) as caught:
        recording_for(RecordingSpec(0, frames=10**9))  # run --sim-frames, benchmark --frames: before anything renders
    assert "at most 1,000,000 frames" in _one_line(caught.value)


def test_profile_sizes_and_frontend_suite_threads_are_bounded() -> None:
    from runners.bench_frontend import _parse_threads
    from scfusion_ti.run.rate_sweep import parse_size

    with pytest.raises(UserError, match="at most 8192 pixels"):
        parse_size("100000x100000")
    assert parse_size("640x480") == (640, 480)
    with pytest.raises(UserError, match="--threads must be at most"):
        _parse_threads(f"1,{HUGE}")
    assert _parse_threads("1,2") == [1, 2]


def test_executor_workers_are_bounded_here_but_not_on_a_cluster() -> None:
    from scfusion_ti.executors import make_executor

    with pytest.raises(UserError, match="--workers must be at most"):
        make_executor("local", HUGE)
    assert make_executor("local", limits.parallel_cap()).workers == limits.parallel_cap()


def test_taichi_is_never_started_with_more_threads_than_the_cap() -> None:
    from scfusion_ti import runtime

    before = runtime._current
    with pytest.raises(UserError, match="pipeline.taichi_threads must be at most"):
        runtime.init_taichi("cpu", HUGE)  # code that skips the config is refused as well
    assert runtime._current == before
