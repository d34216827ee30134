"""The rerun viewer (run/viewer.py, `scfusion run --rerun-save`): what it records (read back with
the rerun CLI's `rrd print`), sub-map points placed in the world frame by hand, a full logging
queue dropping instead of blocking the map owner, and the one-line error without rerun."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.config import load_config
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.run.folder import RunFolderLock, prepare_run_folder
from scfusion_ti.run.session import RunSession, ViewerSettings
from scfusion_ti.sensor.scannet import ScanNetReader
from test_python_api import python_script
from test_run_command import FRAMES, K, write_room_sequence

rerun = pytest.importorskip("rerun", reason="the rerun extra (rerun-sdk) is not installed")
from scfusion_ti.run.viewer import QUEUE_SIZE, RerunViewer, submap_points  # noqa: E402

RERUN_CLI = Path(sys.executable).parent / "rerun"


def rows_per_entity(rrd: Path) -> Counter:
    """Rows logged per entity path, from `rerun rrd print` (one line per chunk)."""
    done = subprocess.run([str(RERUN_CLI), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    rows: Counter = Counter()
    for count, entity in re.findall(r"with (\d+) rows? \([^)]*\) - (/\S+)", done.stdout):
        rows[entity] += int(count)
    return rows


def test_submap_points_are_the_labelled_voxel_centres_in_the_world_frame() -> None:
    labels = np.zeros((4, 4, 4), np.uint8)
    labels[1, 2, 3] = 5
    labels[0, 0, 0] = 2
    world_to_map = world_to_map_for_up("z")  # map y = world z
    points, classes = submap_points((10, 20, 30), labels, np.array([-1.0, 0.0, 2.0]), 0.1, np.linalg.inv(world_to_map))
    # Map centre of box voxel c: origin + (anchor + c + 0.5) * 0.1, then into the world by hand.
    map_centres = np.array([[-1.0 + 1.05, 0.0 + 2.05, 2.0 + 3.05], [-1.0 + 1.15, 0.0 + 2.25, 2.0 + 3.35]])
    world = np.array([np.linalg.solve(world_to_map[:3, :3], centre) for centre in map_centres])
    np.testing.assert_allclose(points, world, atol=1e-5)
    assert classes.tolist() == [2, 5]


def make_viewer(tmp_path: Path) -> RerunViewer:
    return RerunViewer(tmp_path / "view.rrd", False, world_to_map_for_up("z"), np.zeros(3), 0.05, K, (160, 120), "z")


def test_the_viewer_records_frames_latency_and_submaps(tmp_path: Path) -> None:
    viewer = make_viewer(tmp_path)
    for index in range(5):
        viewer.on_frame(index, np.eye(4), np.full((120, 160), 2.0, np.float32), 10.0 + index, True)
    labels = np.zeros((8, 8, 8), np.uint8)
    labels[:2] = 3
    viewer.on_submap((0, 8, 16), labels)
    viewer.on_submap((0, 8, 16), labels)  # completed again: the same entity
    viewer.close()
    rows = rows_per_entity(tmp_path / "view.rrd")
    assert rows["/world/camera/depth"] == 5 and rows["/latency/front_end_ms"] == 5
    assert rows["/world/submaps/0_8_16"] == 2 and viewer.dropped == 0
    assert rows["/world"] >= 2  # the annotation context (class names, colours) and the view's up axis


def test_a_full_queue_drops_messages_instead_of_blocking_the_owner(tmp_path: Path, monkeypatch) -> None:
    viewer = make_viewer(tmp_path)
    entered, release = threading.Event(), threading.Event()

    def stuck(message) -> None:
        entered.set()
        release.wait(30)

    monkeypatch.setattr(viewer, "_log", stuck)
    depth = np.zeros((120, 160), np.float32)
    viewer.on_frame(0, np.eye(4), depth, 1.0, True)
    assert entered.wait(30)  # the logging thread holds the first message
    extra = 7
    for index in range(1, QUEUE_SIZE + extra + 1):
        viewer.on_frame(index, np.eye(4), depth, 1.0, True)  # returns at once, queue full or not
    assert viewer.dropped == extra
    release.set()
    viewer.close()


@pytest.mark.slow
def test_a_run_with_rerun_save_records_every_frame_and_fused_submap(taichi_cpu, tmp_path: Path) -> None:
    from test_run_resume import BoxDependentCompleter

    sequence = write_room_sequence(tmp_path / "scan")
    config = load_config(overrides=["pipeline.sync_completion=true", "map.extent=[12.8, 6.4, 12.8]"])
    folder, _ = prepare_run_folder(tmp_path / "run", overwrite=False)
    with RunFolderLock(folder):
        result = RunSession(ScanNetReader(sequence), config, folder, str(sequence), progress=False,
                             completer=BoxDependentCompleter(),
                             viewer=ViewerSettings(save=tmp_path / "run.rrd")).run()
    rows = rows_per_entity(tmp_path / "run.rrd")
    assert rows["/world/camera/depth"] == FRAMES and rows["/latency/front_end_ms"] == FRAMES
    submaps = sum(count for entity, count in rows.items() if entity.startswith("/world/submaps/"))
    assert submaps == result.timings["completion"]["submaps"] > 0


def test_without_rerun_the_viewer_is_a_one_line_error() -> None:
    script = (
        "import sys\n"
        "sys.modules['rerun'] = None\n"
        "from scfusion_ti.errors import UserError\n"
        "from scfusion_ti.run.session import ViewerSettings\n"
        "try:\n"
        "    ViewerSettings(save='x.rrd').check()\n"
        "except UserError as error:\n"
        "    print(error)\n"
    )
    last = python_script(script).stdout.strip().splitlines()[-1]  # (after Taichi's banner)
    assert "rerun-sdk" in last and "[rerun]" in last
