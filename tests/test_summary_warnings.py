"""Every warning about the input reaches summary.md (issue 32, item 8): a truncated .sens ("the
header lists 10 frames, the file ends after 9 complete ones") was only on stderr. The run collects
what the readers warn of while it opens and reads the source (run/input_warnings.py); per-frame
skips stay counted by reason, not listed."""

from __future__ import annotations

import logging
from pathlib import Path

from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.run.input_warnings import MAX_WARNINGS, collect_input_warnings
from scfusion_ti.sensor import base, sens
from scfusion_ti.sensor.scannet import ScanNetReader
from scfusion_ti.sensor.sens_writer import write_sens
from test_run_command import K, write_room_sequence


def test_a_truncated_sens_is_in_the_summary_once(taichi_cpu, tmp_path: Path) -> None:
    frames = list(ScanNetReader(write_room_sequence(tmp_path / "export")))
    sens = tmp_path / "room.sens"
    assert write_sens(sens, frames, K) == 10
    data = sens.read_bytes()
    sens.write_bytes(data[: len(data) - 8 - 60])  # the IMU count and the end of the last frame cut off
    out = tmp_path / "run"
    done = CliRunner().invoke(app, ["run", str(sens), "--no-completion", "--out", str(out), "--no-progress"])
    assert done.exit_code == 0, done.output
    summary = (out / "summary.md").read_text()
    expected = f"- **warning**: {sens}: truncated: the header lists 10 frames, the file ends after 9 complete ones (1 missing)"
    assert [line for line in summary.splitlines() if line.startswith("- **warning**")] == [expected]


def _warn(pathname: str, message: str, *args: object, **extra: object) -> None:
    """A warning on the "scfusion" logger as if logged from `pathname`."""
    logger = logging.getLogger("scfusion")
    record = logger.makeRecord("scfusion", logging.WARNING, pathname, 1, message, args, None, extra=extra or None)
    logger.handle(record)


def test_only_the_inputs_warnings_are_collected_each_once_and_at_most_so_many() -> None:
    reader, elsewhere = base.__file__, str(Path(base.__file__).parents[1] / "run" / "session.py")
    with collect_input_warnings() as collected:
        _warn(reader, "%s: stray lines", "trajectory.log")
        _warn(reader, "%s: stray lines", "trajectory.log")  # once
        _warn(reader, "skipping %s: %s", "depth/3.png", "unreadable", **base.IN_SUMMARY)  # counted apart
        _warn(elsewhere, "not the input's: the run's own")
        _warn(str(Path(sens.__file__)), "truncated")
        for number in range(MAX_WARNINGS + 5):
            _warn(reader, "line %d ignored", number)
    _warn(reader, "after the block")
    assert collected.messages[:2] == ["trajectory.log: stray lines", "truncated"]
    assert len(collected.messages) == MAX_WARNINGS + 1
    assert collected.messages[-1] == "... and 7 more warnings (see the log)"
    assert not any("skipping" in text or "the run's own" in text or "after" in text for text in collected.messages)
