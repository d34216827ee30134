"""`scfusion speed frontend`: the install hints when Open3D or pyoctomap is missing, its one-line
errors, and a smoke run on a tiny sequence (the speed targets are the benchmark's business, not a
test's)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from runners.bench_frontend import NO_OCTOMAP, OCTOMAP_NOT_INSTALLED, _octomap
from scfusion_ti.bench.frontend import import_open3d
from scfusion_ti.bench.octomap_reference import import_octomap
from scfusion_ti.errors import UserError
from test_run_command import scfusion_process, write_room_sequence


def test_missing_open3d_is_a_one_line_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(UserError) as raised:
        import_open3d(0)
    message = str(raised.value)
    assert "\n" not in message and "pip install" in message and "[bench]" in message and "libusb" in message


def test_missing_pyoctomap_is_a_one_line_hint_and_leaves_the_column_out(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyoctomap", None)
    with pytest.raises(UserError) as raised:
        import_octomap()
    message = str(raised.value)
    assert "\n" not in message and "pip install" in message and "[bench]" in message
    assert _octomap(True, "discretised") == (None, OCTOMAP_NOT_INSTALLED)
    assert _octomap(False, "discretised") == (None, NO_OCTOMAP)


@pytest.mark.slow
def test_user_mistakes_are_one_line_errors(tmp_path: Path) -> None:
    for arguments, expected in (
        (["speed", "frontend", str(tmp_path), "--octomap-mode", "all"], "--octomap-mode: expected discretised or rays"),
        (["speed", "frontend", str(tmp_path), "--path", "spin"], "--path applies to sim: sources only"),
        (["speed", "frontend-suite", "--kinds", "walk,orbit"], "--kinds: unknown scan kind 'orbit'"),
    ):
        done = scfusion_process(*arguments)
        assert done.returncode != 0 and expected in done.stderr and "Traceback" not in done.stderr, done.stderr


@pytest.mark.slow
def test_frontend_benchmark_smoke_run(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    sequence = write_room_sequence(tmp_path / "scan", frames=4)
    out = tmp_path / "frontend.json"
    done = scfusion_process("speed", "frontend", str(sequence), "--frames", "4", "--passes", "3", "--json", str(out))
    assert done.returncode == 0, done.stderr
    for text in ("ours: input + mapping", "Open3D TSDF", "OctoMap", "ratio ours / Open3D", "bytes per allocated voxel"):
        assert text in done.stdout
    document = json.loads(out.read_text())
    assert document["frames"] == 4 and document["ours_ms"]["median"] > 0 and document["open3d_ms"]["median"] > 0
    if document["octomap"] is None:
        assert document["octomap_missing"] == OCTOMAP_NOT_INSTALLED
    else:
        assert "OctoMap / ours" in done.stdout and document["octomap"]["frames"] == 4
    # Each alone: three passes per system, the reported median among the pass medians, the ratio's range
    # spanning the ratio of the medians.
    assert document["protocol"] == "alone" and document["passes"] == 3
    for system in ("ours", "open3d"):
        times = document[f"{system}_ms"]
        assert len(times["passes"]) == 3 and times["min"] <= times["median"] <= times["max"]
        assert times["median"] in times["passes"]
    assert document["ratio"] == pytest.approx(document["ours_ms"]["median"] / document["open3d_ms"]["median"])
    assert len(document["pass_ratios"]) == 3 and document["ratio_min"] <= document["ratio_max"]
    turns = scfusion_process("speed", "frontend", str(sequence), "--frames", "4", "--protocol", "turns", "--no-octomap")
    assert turns.returncode == 0 and "ratio ours / Open3D" in turns.stdout, turns.stderr
    refused = scfusion_process("speed", "frontend", str(sequence), "--protocol", "together")
    assert refused.returncode == 2 and "--protocol: unknown protocol 'together'" in refused.stderr
    assert "Traceback" not in refused.stderr
