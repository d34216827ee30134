"""Input that runs but makes no sense (issue 16, item 5): depth that is all zero or implausible for
its units warns once, saying what to change; frames that fuse nothing (all holes, entirely outside
the map extent) are counted as empty, not as integrated; the frame counts always add up.

The sequences are the analytic box room (test_run_command) written in the wrong units, or with
depth zeroed, or with cameras moved far outside the map; the runs go in-process (CliRunner)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from runners import run_cmd
from runners.cli import app
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.depth_units import FRAMES_TO_JUDGE, DepthUnitsCheck, suggested_scale
from scfusion_ti.sensor.scannet import ScanNetReader
from test_run_command import FRAMES, check_timings_schema, write_room_sequence


def room_depth_metres(size: tuple[int, int] = (40, 30), metres: float = 2.5) -> np.ndarray:
    depth = np.full(size[::-1], metres, np.float32)
    depth[::7, ::5] = 0.0  # some holes
    return depth


def judged(depths: list[np.ndarray], scale: float = 1000.0) -> DepthUnitsCheck:
    check = DepthUnitsCheck("/data/scan", scale, "scannet default")
    for depth in depths:
        check.add(depth)
    check.finish()
    return check


def test_plausible_depth_gives_no_warning() -> None:
    assert judged([room_depth_metres()] * 3).warning is None
    assert judged([room_depth_metres(metres=0.3), room_depth_metres(metres=12.0)]).warning is None


def test_all_zero_depth_is_named_with_the_folder() -> None:
    warning = judged([np.zeros((30, 40), np.float32)] * 4).warning
    assert warning is not None and warning.startswith("/data/scan:")
    assert "the first 4 frames" in warning and "0 (a hole) at every pixel" in warning


def test_metres_stored_as_integers_suggest_depth_scale_1() -> None:
    # 2.5 m stored as the integer 2 or 3 and read as millimetres: 2-3 mm.
    raw_metres = np.round(room_depth_metres()) / 1000.0
    warning = judged([raw_metres.astype(np.float32)] * 3).warning
    assert warning is not None and "under 5 cm" in warning and "--depth-scale 1 " in warning
    assert "1000 raw units per metre (scannet default)" in warning


def test_depth_in_tenths_of_millimetres_read_as_millimetres_suggests_10000() -> None:
    # 2.5 m as 25000 units of 0.1 mm, read at 1000 units per metre: 25 m.
    warning = judged([room_depth_metres() * 10.0] * 3).warning
    assert warning is not None and "over 20 m" in warning and "--depth-scale 10000 " in warning


def test_the_verdict_comes_after_the_first_frames_and_is_given_once(caplog: pytest.LogCaptureFixture) -> None:
    check = DepthUnitsCheck("/data/scan", 1000.0, "scannet default")
    with caplog.at_level(logging.WARNING, logger="scfusion"):
        for _ in range(FRAMES_TO_JUDGE - 1):
            check.add(np.zeros((30, 40), np.float32))
        assert check.warning is None and not caplog.records
        for _ in range(3 * FRAMES_TO_JUDGE):
            check.add(np.zeros((30, 40), np.float32))
        check.finish()
    assert check.warning is not None and len(caplog.records) == 1


@pytest.mark.parametrize(("median_raw", "scale"), [(2.0, 1.0), (2500.0, 1000.0), (11000.0, 5000.0), (0.001, None)])
def test_suggested_scale_puts_the_median_nearest_a_room_depth(median_raw: float, scale: float | None) -> None:
    assert suggested_scale(median_raw) == scale


def write_depth_pngs(root: Path, raw_of_metres) -> None:
    """Rewrite every depth PNG of a ScanNet export: raw_of_metres(depth in metres) -> uint16 image."""
    for path in (root / "depth").glob("*.png"):
        metres = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        assert cv2.imwrite(str(path), raw_of_metres(metres).astype(np.uint16))


@pytest.fixture(scope="module")
def decimetre_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The room with depth in decimetres stored where ScanNet's millimetres go (a 2.5 m wall: 25)."""
    root = write_room_sequence(tmp_path_factory.mktemp("dm") / "scan")
    write_depth_pngs(root, lambda metres: np.round(metres * 10.0))
    return root


def test_depth_scale_option_changes_how_raw_depth_is_read(decimetre_sequence: Path) -> None:
    default = next(iter(ScanNetReader(decimetre_sequence)))
    reader = ScanNetReader(decimetre_sequence, ReaderOptions(depth_scale=10.0))
    frame = next(iter(reader))
    assert reader.depth_scale == 10.0 and reader.depth_scale_source == "--depth-scale"
    assert ScanNetReader.depth_scale == 1000.0  # the format's default is untouched
    np.testing.assert_allclose(frame.depth, default.depth * 100.0, rtol=1e-6)  # 1000 / 10


@pytest.mark.parametrize("scale", [0.0, -5.0, float("inf"), float("nan")])
def test_a_bad_depth_scale_is_a_one_line_error(scale: float) -> None:
    with pytest.raises(UserError, match="--depth-scale must be a finite number"):
        ReaderOptions(depth_scale=scale)


def run_in_process(source: Path, out: Path, *more: str, exit_code: int = 0) -> tuple[dict, str]:
    result = CliRunner().invoke(app, ["run", str(source), "--no-completion", "--out", str(out), "--no-progress", *more])
    assert result.exit_code == exit_code, result.output
    if exit_code == run_cmd.RUN_FAILED_EXIT:  # it ran to its end, wrote its outputs and said why it failed
        failed = [line for line in result.output.splitlines() if line.startswith("error: the run failed: ")]
        assert len(failed) == 1 and "no frame was integrated" in failed[0], result.output
    timings = json.loads((out / "timings.json").read_text())
    check_timings_schema(timings)
    return timings, (out / "summary.md").read_text()


@pytest.mark.slow
def test_a_run_on_wrong_units_warns_once_and_the_suggested_scale_fixes_it(
    taichi_cpu, decimetre_sequence: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="scfusion"):
        timings, summary = run_in_process(decimetre_sequence, tmp_path / "wrong", exit_code=run_cmd.RUN_FAILED_EXIT)
    units = [record for record in caplog.records if "probably in other units" in record.getMessage()]
    assert len(units) == 1 and "--depth-scale 10 " in units[0].getMessage()
    assert "**warning**" in summary and "--depth-scale 10 " in summary
    # 1-4 cm depths are below input.depth_min: every frame is all holes, so empty, none integrated.
    assert timings["frames"]["integrated"] == 0 and timings["frames"]["empty"] == FRAMES
    assert "fused nothing: no depth in the input range" in summary

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="scfusion"):
        fixed, summary = run_in_process(decimetre_sequence, tmp_path / "fixed", "--depth-scale", "10")
    assert not [record for record in caplog.records if "units" in record.getMessage()]
    assert "**warning**" not in summary
    assert fixed["frames"]["integrated"] == FRAMES and fixed["frames"]["empty"] == 0


def test_all_zero_depth_runs_with_one_warning_and_every_frame_empty(
    taichi_cpu, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = write_room_sequence(tmp_path / "scan")
    write_depth_pngs(root, np.zeros_like)
    with caplog.at_level(logging.WARNING, logger="scfusion"):
        timings, summary = run_in_process(root, tmp_path / "run", exit_code=run_cmd.RUN_FAILED_EXIT)
    messages = [record.getMessage() for record in caplog.records]
    assert sum("at every pixel" in message for message in messages) == 1
    assert sum("fused nothing" in message for message in messages) == 1  # not one line per frame
    assert timings["frames"] == {
        "received": FRAMES, "integrated": 0, "empty": FRAMES, "dropped": 0, "rejected": 0, "skipped": 0,
        "upstream_dropped": 0,
    }
    with np.load(tmp_path / "run" / "map.npz") as arrays:
        assert not (arrays["state"] == 2).any()


def test_frames_entirely_outside_the_extent_count_as_empty(taichi_cpu, tmp_path: Path) -> None:
    root = write_room_sequence(tmp_path / "scan")
    far = (3, 7)
    for number in far:  # the same view, 1 km away: every ray ends outside the map
        path = root / "pose" / f"{number}.txt"
        pose = np.loadtxt(path)
        pose[:3, 3] += (1000.0, 0.0, 0.0)
        np.savetxt(path, pose)
    from scfusion_ti.mapping import OutOfExtentWarning

    with pytest.warns(OutOfExtentWarning, match="frame 3: the camera sees beyond the map extent"):
        timings, summary = run_in_process(root, tmp_path / "run")
    assert timings["frames"] == {
        "received": FRAMES, "integrated": FRAMES - len(far), "empty": len(far), "dropped": 0, "rejected": 0,
        "skipped": 0, "upstream_dropped": 0,
    }
    assert "fused nothing: entirely outside the map extent" in summary
    assert timings["stages"]["mapping"]["count"] == FRAMES  # processed (and timed) all the same


@pytest.mark.slow
def test_a_source_and_out_with_non_utf8_names_run_and_are_shown_with_escapes(tmp_path: Path) -> None:
    """Linux file names are bytes: b'\\xff' is no UTF-8. The run reads and writes such folders and
    names them with \\x escapes in its summary, marker and terminal lines, under a strict UTF-8 locale."""
    import os
    import subprocess
    import sys

    from test_run_command import REPO_ROOT

    source = write_room_sequence(Path(os.fsdecode(bytes(tmp_path) + b"/scan_\xff")), frames=3)
    out = Path(os.fsdecode(bytes(tmp_path) + b"/out_\xfe"))
    done = subprocess.run(
        [sys.executable, "-m", "runners.cli", "run", source, "--no-completion", "--out", out, "--no-progress"],
        cwd=REPO_ROOT, capture_output=True, timeout=300,
        env={**os.environ, "LC_ALL": "C.UTF-8", "PYTHONIOENCODING": "utf-8:strict", "COLUMNS": "200"},
    )
    stdout, stderr = done.stdout.decode("utf-8"), done.stderr.decode("utf-8")  # valid UTF-8, both
    assert done.returncode == 0, stderr
    assert "Traceback" not in stderr and "out_\\xfe" in stdout
    assert "scan_\\xff" in (out / "summary.md").read_text(encoding="utf-8")
    marker = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert marker["status"] == "complete" and marker["source"].endswith("scan_\\xff")
    assert marker["frames"]["integrated"] == 3
