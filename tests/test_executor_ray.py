"""`--executor ray` (scfusion_ti/executors.py) on a local Ray cluster of 2 CPUs: gen-data writes the
same manifest and shards, byte for byte, as the local pool, and resumes an interrupted generation
without making its finished rooms again; a benchmark job scores the same as a local one and a
finished run is not run again; bad options are one-line errors before any work."""

from __future__ import annotations

import json
import shutil
import socket
import sys
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from typer.testing import CliRunner

ray = pytest.importorskip("ray", reason="Ray is not installed (the ray extra: pip install -e '.[ray]'; "
                                       "make installs it)")

from runners.cli import app  # noqa: E402
from scfusion_ti.datagen.room_cache import ROOM_CACHE, RoomCache  # noqa: E402
from scfusion_ti.errors import UserError  # noqa: E402
from scfusion_ti.bench.scene_plan import CONFUSIONS_FILE, load_confusions  # noqa: E402
from scfusion_ti.executors import RAY_MISSING, make_executor  # noqa: E402

# Two v1 rooms of two fused frames each, 32^3 sub-maps (as tests/test_datagen.py); with these
# fractions room 1000 is in val and 1001 in train.
ROOMS = ["--rooms", "2", "--first-seed", "1000", "--generator", "v1", "--val-fraction", "0.3", "--test-fraction", "0.3"]
TINY = ["--frames", "400", "--every", "200", "--submaps-per-room", "3", "--set", "submap.size=32", "--no-progress"]
# One mapping-only run of held-out room 0, skip-frame protocol.
ONE_JOB = ["--protocol", "skip", "--rooms", "1", "--method", "mapping", "--workers", "1"]
RUN_FOLDER = Path("skip") / "room0000" / "mapping"


def _invoke(*args: object):
    return CliRunner().invoke(app, [str(arg) for arg in args])


def _ok(result) -> None:
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"


def _data_files(folder: Path) -> dict[str, bytes]:
    """What makes the data set (gen_stats.json holds timings and is not part of it)."""
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())
            if path.name == "manifest.json" or path.name.startswith("shard_")}


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The two rooms in one local worker process, and (beside the data) the room cache that the
    generation removes when it finishes, kept here to play an interrupted generation's."""
    root = tmp_path_factory.mktemp("local")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(RoomCache, "remove", lambda self: None)
        _ok(_invoke("gen-data", "--out", root / "data", "--workers", 1, *ROOMS, *TINY))
    kept = root / "kept_cache"
    shutil.move(root / "data" / ROOM_CACHE, kept)
    return root / "data", kept


@pytest.mark.slow
def test_ray_writes_the_local_pools_data_byte_for_byte(ray_cluster: None, local_data: tuple[Path, Path],
                                                         tmp_path: Path) -> None:
    local, _ = local_data
    out = tmp_path / "data"
    _ok(_invoke("gen-data", "--out", out, "--workers", 2, "--executor", "ray", *ROOMS, *TINY))
    expected = _data_files(local)
    assert sorted(expected) == ["manifest.json", "shard_00000.npz", "shard_00001.npz"]
    assert _data_files(out) == expected
    assert json.loads((out / "gen_stats.json").read_text())["executor"] == "ray"
    assert not (out / ROOM_CACHE).exists()  # removed once the manifest is written


@pytest.mark.slow
def test_an_interrupted_generation_resumes_without_making_its_rooms_again(
        ray_cluster: None, local_data: tuple[Path, Path], tmp_path: Path) -> None:
    local, kept = local_data
    out = tmp_path / "data"
    # What a generation stopped after its first room leaves: the settings and room 1000.
    (out / ROOM_CACHE).mkdir(parents=True)
    for name in ("settings.json", "room_1000.npz"):
        shutil.copy(kept / name, out / ROOM_CACHE / name)
    result = _invoke("gen-data", "--out", out, "--workers", 2, "--executor", "ray", *ROOMS, *TINY)
    _ok(result)
    assert "resuming an unfinished generation (1 finished rooms kept)" in result.output
    assert _data_files(out) == _data_files(local)
    # Room 1000's record (its timings to 0.1 ms) is the cached one; room 1001 was made again.
    before = json.loads((local / "gen_stats.json").read_text())["rooms"]
    after = json.loads((out / "gen_stats.json").read_text())["rooms"]
    assert after["1000"] == before["1000"]
    assert after["1001"]["seconds"] != before["1001"]["seconds"]


@pytest.mark.slow
def test_resuming_with_other_settings_is_refused(local_data: tuple[Path, Path], tmp_path: Path) -> None:
    _, kept = local_data
    out = tmp_path / "data"
    shutil.copytree(kept, out / ROOM_CACHE)
    other = [*TINY[:4], "--submaps-per-room", "2", *TINY[6:]]
    result = _invoke("gen-data", "--out", out, "--workers", 1, *ROOMS, *other)
    assert isinstance(result.exception, UserError), result.output
    assert "unfinished generation with other settings" in str(result.exception)
    assert sorted(path.name for path in (out / ROOM_CACHE).iterdir()) == sorted(p.name for p in kept.iterdir())


@pytest.fixture(scope="module")
def local_benchmark(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench_local")
    _ok(_invoke("accuracy", "--out", out, *ONE_JOB))
    return out


@pytest.mark.slow
def test_a_ray_benchmark_job_scores_like_a_local_one_and_is_not_run_again(
        ray_cluster: None, local_benchmark: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    _ok(_invoke("accuracy", "--out", out, "--executor", "ray", *ONE_JOB))
    local, shipped = local_benchmark / RUN_FOLDER, out / RUN_FOLDER
    # The driver wrote the run folder the worker sent back: the same files as a local run.
    assert sorted(p.name for p in shipped.iterdir()) == sorted(p.name for p in local.iterdir())
    mine, theirs = load_confusions(local / CONFUSIONS_FILE), load_confusions(shipped / CONFUSIONS_FILE)
    for key in ("filled", "surface", "geometry_all", "geometry_unobserved"):
        np.testing.assert_array_equal(getattr(theirs, key), getattr(mine, key), err_msg=key)
    assert np.asarray(theirs.geometry_all).sum() > 0
    assert "Mapping only 1" in (out / "skip_table.md").read_text()
    # Resuming: the finished run is kept as it is.
    stamp = (shipped / CONFUSIONS_FILE).stat().st_mtime_ns
    _ok(_invoke("accuracy", "--out", out, "--executor", "ray", *ONE_JOB))
    assert (shipped / CONFUSIONS_FILE).stat().st_mtime_ns == stamp


@pytest.mark.parametrize("command", ["gen-data", "accuracy"])
@pytest.mark.parametrize("options, message", [
    (["--executor", "dask"], "--executor: unknown 'dask' (expected local or ray)"),
    (["--ray-address", "127.0.0.1:6379"], "--ray-address needs --executor ray"),
    (["--executor", "ray", "--ray-address", "CLOSED"], "no Ray cluster answers there"),
    (["--executor", "ray", "--ray-address", "headnode"], "expected HOST:PORT"),
])
def test_bad_executor_options_are_one_line_errors_before_any_work(
        command: str, options: list[str], message: str, tmp_path: Path) -> None:
    options = [f"127.0.0.1:{_closed_port()}" if option == "CLOSED" else option for option in options]
    out = tmp_path / "out"
    args = ["--rooms", 1, "--out", out] if command == "gen-data" else ["--out", out, *ONE_JOB]
    result = _invoke(command, *args, *options)
    assert isinstance(result.exception, UserError), result.output
    assert message in str(result.exception) and "\n" not in str(result.exception)
    assert not out.exists()


def test_ray_not_installed_is_a_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(UserError) as raised:
        make_executor("ray", 1)
    assert str(raised.value) == RAY_MISSING == "Ray is not installed: pip install 'scfusion-ti[ray]'"
    assert make_executor("local", 2).workers == 2  # the local executor never needs Ray
