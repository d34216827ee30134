"""`scfusion bench frontend`: the install hint when Open3D is missing, and a smoke run on a tiny
sequence (the speed targets are the benchmark's business, not a test's)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from scfusion_ti.bench.frontend import import_open3d
from scfusion_ti.errors import UserError
from test_run_command import scfusion_process, write_room_sequence


def test_missing_open3d_is_a_one_line_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(UserError) as raised:
        import_open3d(0)
    message = str(raised.value)
    assert "\n" not in message and "pip install" in message and "[bench]" in message and "libusb" in message


def test_frontend_benchmark_smoke_run(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    sequence = write_room_sequence(tmp_path / "scan", frames=4)
    done = scfusion_process("bench", "frontend", str(sequence), "--frames", "4")
    assert done.returncode == 0, done.stderr
    for text in ("ours: input + mapping", "Open3D TSDF", "ratio ours / Open3D", "bytes per allocated voxel"):
        assert text in done.stdout
