"""The `scfusion` console script: --version, config dump, inspect, one-line fatal errors, and the old
command names (bench, benchmark) that still work for a release."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti import __version__
from scfusion_ti.config import Config, load_config
from sequence_builders import build_scannet

REPO_ROOT = Path(__file__).resolve().parents[1]
WIDE = {"COLUMNS": "200"}  # rich wraps table cells at the terminal width


def scfusion(*args: str) -> subprocess.CompletedProcess:
    """The real console script's entry point, in a fresh process (main() turns UserError into one line)."""
    return subprocess.run(
        [sys.executable, "-m", "runners.cli", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )


def test_version() -> None:
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"scfusion-ti {__version__}"


def test_config_dump_then_load_gives_the_same_config(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["config", "dump"])
    assert result.exit_code == 0
    (tmp_path / "defaults.yaml").write_text(result.stdout)
    assert load_config(tmp_path / "defaults.yaml") == Config()
    out = tmp_path / "changed.yaml"
    result = CliRunner().invoke(app, ["config", "dump", "--set", "submap.tau_t=60", "--out", str(out)])
    assert result.exit_code == 0
    loaded = load_config(out)
    assert loaded.submap.tau_t == 60 and loaded == load_config(overrides=["submap.tau_t=60"])


def _table_row(output: str, key: str) -> str:
    """The value cell of a summary row, e.g. _table_row(out, 'format') -> 'redwood'."""
    for line in output.splitlines():
        cells = [cell.strip() for cell in line.strip("│┃ \n").split("│")]
        if len(cells) == 2 and cells[0] == key:
            return cells[1]
    raise AssertionError(f"no row '{key}' in:\n{output}")


@pytest.mark.parametrize(("args", "up"), [((), "y"), (("--trajectory", "odometry.log"), "-y")])
def test_inspect_redwood_sample_summary(redwood_sample: Path, args: tuple[str, ...], up: str) -> None:
    result = CliRunner().invoke(app, ["inspect", str(redwood_sample), *args], env=WIDE)
    assert result.exit_code == 0, result.output
    out = result.stdout
    raw = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted((redwood_sample / "depth").glob("*.png"))])
    valid = raw[raw > 0] / 1000.0
    assert _table_row(out, "format") == "redwood (detected)"
    assert _table_row(out, "frames") == "5 listed, 5 selected, 5 usable, 0 skipped"
    assert _table_row(out, "image size") == "640 x 480"
    assert _table_row(out, "intrinsics").startswith("fx 525  fy 525  cx 319.5  cy 239.5  (PrimeSense default")
    assert _table_row(out, "depth range") == f"{valid.min():.3f} to {valid.max():.3f} m (valid pixels)"
    assert _table_row(out, "holes") == f"{100 * np.mean(raw == 0):.1f} % of the pixels read"
    assert _table_row(out, "skipped") == "none"
    assert _table_row(out, "up axis").split()[0] == up
    sign = "1.0" if up == "y" else "-1.0"
    assert f"[  0.0  {sign:>4}   0.0   0.0]" in out and f"[  0.0   0.0  {sign:>4}   0.0]" in out
    assert _table_row(out, "poses").endswith("odometry.log" if args else "trajectory.log")


def test_inspect_counts_skipped_frames_by_reason(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(2, 10, 1), lost=(5, 7))
    result = CliRunner().invoke(app, ["inspect", str(tmp_path), "--every", "1"], env=WIDE)
    assert result.exit_code == 0, result.output
    assert _table_row(result.stdout, "format") == "scannet (detected)"
    assert _table_row(result.stdout, "frames") == "5 listed, 5 selected, 3 usable, 2 skipped"
    assert _table_row(result.stdout, "skipped") == "2 lost tracking (-inf pose)"
    assert _table_row(result.stdout, "floor height") == "0 m (map frame)"
    assert _table_row(result.stdout, "up axis").startswith("z  (scannet default)")


def test_fatal_input_exits_2_with_one_line_and_no_traceback(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    for source, says in [(tmp_path / "missing", "folder not found"), (empty, "unknown sequence layout")]:
        result = scfusion("inspect", str(source))
        assert result.returncode == 2 and result.stdout == ""
        (line,) = result.stderr.splitlines()
        assert line.startswith(f"error: {source}: ") and says in line


def test_no_usable_frame_exits_2_after_one_warning_per_frame(tmp_path: Path) -> None:
    build_scannet(tmp_path, numbers=(), lost=(3, 4))
    result = scfusion("inspect", str(tmp_path))
    lines = result.stderr.splitlines()
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lost = [f"WARNING: skipping {tmp_path / 'pose' / f'{n}.txt'}: pose is infinite (invalid tracking)" for n in (3, 4)]
    assert lines[:2] == lost
    assert lines[2:] == [f"error: {tmp_path}: no usable frame among 2 selected (2 lost tracking (-inf pose))"]


def test_bad_option_value_is_one_line(redwood_sample: Path) -> None:
    result = scfusion("inspect", str(redwood_sample), "--intrinsics", "525,525")
    assert result.returncode == 2
    assert result.stderr.splitlines() == ["error: --intrinsics: expected four numbers fx,fy,cx,cy (got '525,525')"]


def _renamed(old: str, new: str) -> str:
    return f"note: `scfusion {old}` is now `scfusion {new}`; the old name goes in a later release"


def test_the_old_name_bench_still_runs_scfusion_speed_and_says_so() -> None:
    args = ("blocks", "--block", "bogus")  # reaches the command and fails at once, nothing timed
    new, old = scfusion("speed", *args), scfusion("bench", *args)
    assert new.returncode == old.returncode == 2 and new.stderr.startswith("error: ")
    assert old.stderr.splitlines() == [_renamed("bench", "speed"), *new.stderr.splitlines()]
    assert _renamed("bench", "speed") not in new.stderr


def test_the_old_name_benchmark_still_runs_scfusion_accuracy_and_says_so(tmp_path: Path) -> None:
    args = ("--out", str(tmp_path / "out"), "--workers", "0")  # refused before any run
    new, old = scfusion("accuracy", *args), scfusion("benchmark", *args)
    assert new.returncode == old.returncode == 2
    assert new.stderr.splitlines() == ["error: --workers must be at least 1 (got 0)"]
    assert old.stderr.splitlines() == [_renamed("benchmark", "accuracy"), *new.stderr.splitlines()]


def test_the_old_names_are_hidden_from_help() -> None:
    listed = {line.split()[1] for line in CliRunner().invoke(app, ["--help"], env=WIDE).stdout.splitlines()
              if line.startswith("│ ") and not line.startswith("│  ")}  # a command's first line: its name
    assert {"speed", "accuracy"} <= listed and not {"bench", "benchmark"} & listed
